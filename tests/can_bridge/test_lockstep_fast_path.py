"""The lockstep fast path: the stand-in answers in the sender's thread (in-sender delivery
on the virtual bus), the bus's routes follow buses joining, leaving and refiltering, the
per-frame shortcuts equal the general codecs, and a lockstep loop that never blocks still
lets the service threads (heartbeats) run."""
from __future__ import annotations

import select
import threading

import numpy as np
import pytest
from hypothesis import given, strategies as st

from can_bridge.wire import codec
from can_bridge.wire.bus import open_bus
from can_bridge.device.cia402 import CW_ENABLE_OPERATION, Drive402, State
from can_bridge.rig import open_rig, rig_for


def test_in_sender_delivery_answers_before_the_send_returns(virtual_bus):
    with open_rig(rig_for(virtual_bus)) as rig:
        assert rig.plant._in_sender          # lockstep on the virtual bus (the default)
        threads = []
        rig.plant.add_step_callback(lambda step: threads.append(threading.current_thread()))
        rig.ctl.reset_plant(rig.spec.x0)
        rec = rig.ctl.run(lambda j, x: np.zeros(3), 50, x0_hint=rig.spec.x0)
        assert not rec.aborted and rec.steps_done == 50
        # every SYNC was handled by the plant in the controller's thread
        assert len(threads) == 51 and set(threads) == {threading.current_thread()}
        # and a SYNC sent by hand is answered when send returns: the answer is queued
        rig.ctl.port.drain()
        rig.ctl.port.send(codec.SYNC_ID, bytes((1,)))
        got = [rig.ctl.port.recv(0.0) for _ in range(6)]
        assert all(g is not None for g in got)
        assert {fid for fid, _ in got} == set(codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS)


def test_realtime_on_the_virtual_bus_answers_in_the_senders_thread_too(virtual_bus):
    """No thread has to wake in time: an idle CPU wakes late (3-4 ms every 512 ms measured
    on this project's VMs), and in-process there is no device latency to model anyway."""
    import threading
    seen = []
    with open_rig(rig_for(virtual_bus, wire={"timing": "realtime"})) as rig:
        assert rig.plant._in_sender
        rig.plant.add_step_callback(lambda step: seen.append(threading.current_thread()))
        rig.ctl.reset_plant(rig.spec.x0)
        rec = rig.ctl.run(lambda j, x: np.zeros(3), 20, x0_hint=rig.spec.x0)
    assert not rec.aborted, rec.abort_reason
    assert seen and set(seen) == {threading.main_thread()}


def test_a_lockstep_loop_that_never_blocks_keeps_the_heartbeats_alive(virtual_bus):
    """The worst case for the interpreter lock: a policy that releases it for a moment at
    every step (as daqp does) resets a waiting thread's switch timer, so without the loop's
    periodic yield the master's 10 ms heartbeat starved past the drives' 100 ms consumer
    time and they faulted (EMCY 0x8130). ~3 s of loop: 30 consumer periods."""
    def policy(j, x):
        select.select([], [], [], 0)       # drops and retakes the interpreter lock
        return np.zeros(3)

    with open_rig(rig_for(virtual_bus)) as rig:
        rig.ctl.reset_plant(rig.spec.x0)
        rec = rig.ctl.run(policy, 40000, x0_hint=rig.spec.x0)
        assert not rec.aborted, rec.abort_reason
        assert rig.plant.snapshot_stats()["faults"] == 0


def test_the_routes_follow_buses_joining_leaving_and_refiltering(virtual_bus):
    a = open_bus(virtual_bus)
    b = open_bus(virtual_bus, filters=[0x181])
    try:
        a.send_raw(0x181, b"\x01")
        assert b.recv_raw(1.0)[:2] == (0x181, b"\x01")
        c = open_bus(virtual_bus, filters=[0x181, 0x182])    # joins after routes were cached
        a.send_raw(0x181, b"\x02")
        a.send_raw(0x182, b"\x03")
        assert b.recv_raw(1.0)[:2] == (0x181, b"\x02") and b.recv_raw(0.0) is None
        assert [c.recv_raw(1.0)[:2] for _ in range(2)] == [(0x181, b"\x02"), (0x182, b"\x03")]
        b.shutdown()                                          # leaves
        a.send_raw(0x181, b"\x04")
        assert c.recv_raw(1.0)[:2] == (0x181, b"\x04")
        c.set_filters([{"can_id": 0x183, "can_mask": 0x7FF}])  # refilters
        a.send_raw(0x181, b"\x05")
        a.send_raw(0x183, b"\x06")
        assert c.recv_raw(1.0)[:2] == (0x183, b"\x06") and c.recv_raw(0.0) is None
        c.shutdown()
    finally:
        a.shutdown()


@given(st.integers(0, 4095), st.integers(0, 255))
def test_the_encoder_shortcuts_equal_the_general_codec(angle, counter):
    data = codec.encoder_frame(angle, counter)
    assert data == codec.encode_encoder(codec.ssi_word(angle), counter)
    e = codec.decode_encoder(data)
    assert codec.encoder_fields(data) == (e.angle, e.status, e.valid, e.counter)


@given(st.integers(0, 2**32 - 1))
def test_encoder_fields_of_any_word_equal_decode_encoder(v):
    data = v.to_bytes(4, "little")
    e = codec.decode_encoder(data)
    assert codec.encoder_fields(data) == (e.angle, e.status, e.valid, e.counter)


@pytest.mark.parametrize("path", [
    [], [0x06], [0x06, 0x07], [0x06, 0x0F], [0x06, 0x0F, 0x8F], [0x06, 0x0F, 0x02],
    [0x06, 0x0F, 0x07], [0x80], [0x06, 0x0F, 0x00]])
def test_holds_means_the_controlword_changes_nothing(path):
    for cw in range(0x100):
        d = Drive402()
        for c in path:
            d.controlword(c)
        before = (d.state, d._bit7)
        holds = d.holds(cw)
        taken = d.controlword(cw)
        if holds:
            assert taken == [] and (d.state, d._bit7) == before
            assert before[0] == State.OPERATION_ENABLED and cw == CW_ENABLE_OPERATION
