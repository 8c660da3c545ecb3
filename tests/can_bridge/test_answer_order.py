"""A step's answer in any order, and aborts that say whose lateness it was (sync_loop).

On a real bus the devices answering one SYNC lose arbitration to lower identifiers, so the
drives' TPDOs come before the encoders' frames; a device written by someone else may answer
in any order. What is judged: the same measurements from every order (bit for bit), a frame
sent before the SYNC never taken for its answer, and injected delays (never the host's
punctuality) named as the controller's or the device's."""
from __future__ import annotations

import time

import numpy as np
import pytest

from can_bridge.device.plant_node import PlantNode
from can_bridge.master.controller_node import ControllerNode
from can_bridge.wire import codec
from can_bridge.wire.record import MissReason
from can_bridge.wire.settings import AnswerOrder
from plants.params import X0

N = 300


def ramp(j, x):
    """A policy whose setpoints differ per step and drive (well inside the box)."""
    return np.array([1e-4 * (j % 50), -2e-4 * (j % 30), 3e-4 * (j % 20)])


def rig(bus, order, **ctl):
    plant = PlantNode(bus, x0=X0, answer_order=order).start(in_sender=True)
    c = ControllerNode(bus, **ctl)
    c.connect(timeout=5.0)
    c.reset_plant(X0)
    return plant, c


def frames_seen(plant):
    """The order the plant put its answer on the bus, per SYNC (its port's sends)."""
    seen, send_many = [], plant.port.send_many

    def spy(frames):
        seen.append([fid for fid, _ in frames])
        send_many(frames)
    plant.port.send_many = spy
    return seen


@pytest.fixture(scope="module")
def by_order():
    out = {}
    for k, order in enumerate(AnswerOrder):
        bus = f"virtual:answer-order-{k}-{time.monotonic_ns()}"
        plant, c = rig(bus, order)
        try:
            seen = frames_seen(plant)
            out[order] = (c.run(ramp, N, x0_hint=X0), seen)
        finally:
            c.close()
            plant.close()
    return out


def test_the_stand_in_answers_in_the_order_asked(by_order):
    drives, encoders = list(codec.DRIVE_TPDO_IDS), list(codec.ENCODER_IDS)
    assert by_order[AnswerOrder.ARBITRATION][1][5] == drives + encoders     # by CAN id
    assert by_order[AnswerOrder.ENCODERS_FIRST][1][5] == encoders + drives
    assert by_order[AnswerOrder.INTERLEAVED][1][5] == [encoders[0], drives[0], encoders[1],
                                                       drives[1], encoders[2], drives[2]]


@pytest.mark.parametrize("order", list(AnswerOrder))
def test_every_order_gives_the_same_run_bit_for_bit(by_order, order):
    rec, _ = by_order[order]
    ref, _ = by_order[AnswerOrder.ENCODERS_FIRST]
    assert not rec.aborted, rec.abort_reason
    assert rec.frames_rx["encoder"] == rec.frames_rx["tpdo"] == 3 * (N + 1)
    assert rec.frames_rx["stale"] == rec.frames_rx["duplicate"] == rec.frames_rx["lost_readings"] == 0
    for name in ("x", "enc_raw", "statusword", "torque_actual", "u"):
        np.testing.assert_array_equal(getattr(rec, name), getattr(ref, name), err_msg=name)


def test_a_tpdo_sent_before_the_sync_is_never_taken_for_its_answer(virtual_bus):
    """After each answer the 'device' sends one more TPDO1 of drive 1 with a torque nobody
    commanded: it reaches the bus before the next SYNC, so it is stale there; taken for
    that step's answer it would be a rogue torque (abort)."""
    plant, c = rig(virtual_bus, AnswerOrder.ARBITRATION)
    try:
        send_many = plant.port.send_many

        def answer_then_stray(frames):
            send_many(frames)
            if any(fid == codec.DRIVE_TPDO_IDS[0] for fid, _ in frames):
                send_many([(codec.DRIVE_TPDO_IDS[0], codec.encode_tpdo(0x0237, 1999))])
        plant.port.send_many = answer_then_stray
        rec = c.run(ramp, 100, x0_hint=X0)
    finally:
        c.close()
        plant.close()
    assert not rec.aborted, rec.abort_reason
    assert rec.frames_rx["stale"] == 100       # one before each SYNC but the first
    assert np.all(np.abs(rec.torque_actual[:, 0]) < 0.01)   # never the stray 0.1999 N m


def test_a_pause_of_the_controller_after_its_sync_is_no_abort(virtual_bus):
    """The loop stalls 150 ms while the answer is already queued (as a guest pause does):
    it reads what arrived before judging, so the step is complete and nothing aborts; the
    record names the pause."""
    plant, c = rig(virtual_bus, AnswerOrder.ARBITRATION)
    try:
        recv, send_many, syncs, armed = c.port.recv_frame, c.port.send_many, [0], [False]

        def counted(frames):        # the loop's bursts: setpoints + SYNC j
            syncs[0] += 1
            armed[0] = syncs[0] == 41
            send_many(frames)

        def paused(timeout):        # the first receive after SYNC 40 stalls
            if armed[0]:
                armed[0] = False
                time.sleep(0.15)
            return recv(timeout)
        c.port.send_many, c.port.recv_frame = counted, paused
        rec = c.run(ramp, 100, x0_hint=X0)
    finally:
        c.close()
        plant.close()
    assert not rec.aborted, rec.abort_reason
    assert rec.pause_s >= 0.15 and rec.pause_at == 40


def test_a_missing_tpdo_is_named_with_its_device_in_lockstep(virtual_bus):
    plant, c = rig(virtual_bus, AnswerOrder.ARBITRATION, measure_timeout=0.05)
    try:
        send_many = plant.port.send_many
        count = [0]

        def drop_drive2(frames):
            count[0] += 1
            if count[0] == 31:              # the answer to SYNC 30
                frames = [f for f in frames if f[0] != codec.DRIVE_TPDO_IDS[1]]
            send_many(frames)
        plant.port.send_many = drop_drive2
        rec = c.run(ramp, 100, x0_hint=X0)
    finally:
        c.close()
        plant.close()
    assert rec.aborted
    assert rec.abort_reason.startswith("SYNC 30: no complete answer within 0.05 s of SYNC (missing: drive 2)")


def test_realtime_misses_say_whose_they_were(virtual_bus):
    """Real time, the device in the sender's thread: a policy that sleeps 3.5 periods at
    step 50 is late (the controller's), and the two SYNCs it delays leave after their
    deadlines (the controller's again), not 'no answer' (a device's); the sleep is a lower
    bound, so this holds on any host, loaded or not."""
    plant, c = rig(virtual_bus, AnswerOrder.ARBITRATION, timing="realtime", max_missed=1000)
    plant.rpdo_timeout = 1000          # the drives tolerate the gap: only the accounting is judged
    plant.sync_loss_cycles = 10 ** 6   # (and a host that does not run the loop for a while)

    def late(j, x):
        if j == 50:
            time.sleep(3.5e-3)
        return np.zeros(3)
    try:
        rec = c.run(late, 200, x0_hint=X0)
    finally:
        c.close()
        plant.close()
    assert not rec.aborted, rec.abort_reason
    # step 50 is the policy's, and the SYNCs it delays are the controller's; a loaded host may
    # already have held SYNC 50 back itself (SYNC_LATE: the controller's too), and then the
    # loop's own schedule decides what follows
    after = [MissReason(r) for r in rec.miss_reason[51:54]]
    assert not any(r.device for r in after), after
    if rec.miss_reason[50] == MissReason.POLICY_LATE:
        assert MissReason.SYNC_LATE in after, after
    else:
        assert rec.miss_reason[50] == MissReason.SYNC_LATE


def test_a_drive_fault_after_the_controllers_own_misses_says_so(virtual_bus):
    """A policy that stalls 30 ms; the drives fault on the first SYNC that comes without a
    setpoint (RPDO watchdog of one period: judged at the SYNC, in the sender's thread, so no
    host timing decides it); the abort says the controller's lateness caused it, not only
    'drive 1 in Fault'."""
    plant, c = rig(virtual_bus, AnswerOrder.ARBITRATION, timing="realtime", max_missed=1000)
    plant.rpdo_timeout = 1

    def stall(j, x):
        if j == 50:
            time.sleep(0.03)
        return np.zeros(3)
    try:
        rec = c.run(stall, 200, x0_hint=X0)
    finally:
        c.close()
        plant.close()
    assert rec.aborted and "in Fault" in rec.abort_reason
    assert ("the controller missed steps" in rec.abort_reason
            or "the longest SYNC interval of the run was" in rec.abort_reason), rec.abort_reason
