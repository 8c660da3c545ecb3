"""KernelSync's view of the wire, without CAN: virtual buses stand in for the wire, so the
order of frames is scripted exactly. A "kernel" bus sends the SYNCs, the controller's hot
port (receiving its own frames back, as the hot socket does with CAN_RAW_RECV_OWN_MSGS)
sends the setpoints, a third bus another master's, a fourth the plant's answers; KernelSync
must latch what the wire order says, flag setpoints that reached the wire after the next
SYNC, give the loop exactly the frames between its SYNC and the next, and refuse SYNCs it
cannot account for. (The broadcast manager itself needs SocketCAN: test_can_vcan_rt.py.)"""
from __future__ import annotations

import time

import can
import pytest

from can_bridge.wire import codec
from can_bridge.wire.bus import open_bus, parse_spec
from can_bridge.master.kernel_sync import STREAM_IDS, KernelSync, epoch_offset
from can_bridge.wire.ports import make_port
from can_bridge.wire.record import MissReason, RunRecord
from can_bridge.master.sync_loop import Abort

T = 0.05


class _NoTask:
    def stop(self):
        pass


class Hook:
    """A frame tap that records (id, direction)."""

    def __init__(self):
        self.seen = []

    def raw(self, direction, fid, data, t=None):
        self.seen.append((fid, direction))


@pytest.fixture
def wire(virtual_bus, monkeypatch):
    """(KernelSync started for 10 steps, record, counters, send SYNC j, another master's
    bus, the tap, the plant's bus)."""
    channel = virtual_bus.split(":", 1)[1]
    kernel = can.Bus(interface="virtual", channel=channel)
    other = can.Bus(interface="virtual", channel=channel)
    plant = can.Bus(interface="virtual", channel=channel)
    hook = Hook()
    hot = open_bus(f"{virtual_bus},receive_own_messages=true", codec.ENCODER_IDS + STREAM_IDS)
    port = make_port(hot, hook)
    ks = KernelSync(parse_spec(virtual_bus), T, 0.0, 1 << 16, timeout=0.2)
    rec = RunRecord.allocate(10, T, "realtime", "encoders", "alpha-beta")
    cnt = {"rx_bad_id": 0, "rx_error_frames": 0}

    def sync(j):
        kernel.send(can.Message(arbitration_id=codec.SYNC_ID, data=codec.encode_sync(codec.sync_counter(j)),
                                is_extended_id=False))

    import can_bridge.master.kernel_sync as kernel_sync
    monkeypatch.setattr(kernel_sync, "BcmTask", lambda *a, **k: _NoTask())   # the script sends SYNC
    ks.start(10, rec, cnt, port, busy=True)
    ks.go()
    try:
        yield ks, rec, cnt, sync, other, hook, plant
    finally:
        ks.close()
        for b in (kernel, other, plant, hot):
            b.shutdown()


def setpoints(*permille):
    return [(codec.DRIVE_RPDO_IDS[k], codec.encode_rpdo(0x0F, p)) for k, p in enumerate(permille)]


def answer(plant, j):
    frames = [(codec.ENCODER_IDS[k], codec.encode_encoder(codec.ssi_word(100 * j + k), codec.sync_counter(j)))
              for k in range(3)]
    for fid, data in frames:
        plant.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    return frames


def test_a_step_is_timed_from_its_sync_on_the_wire(wire):
    ks, rec, _, sync, _, hook, _ = wire
    w_sent = time.time()
    sync(0)
    t, w = ks.wait(0)
    assert t == w and abs(w - w_sent) < 0.01   # the frame's own time: the loop runs on it
    assert ks.deadline == t + T
    assert hook.seen == [(codec.SYNC_ID, "tx")]   # the kernel's SYNC is logged as ours


def test_drives_latch_what_preceded_the_sync_on_the_wire(wire):
    ks, rec, _, sync, _, hook, _ = wire
    sync(0)
    ks.wait(0)
    ks.send_many(setpoints(10, 20, 30))      # step 0, on time
    sync(1)
    ks.wait(1)
    assert ks.latched == [10, 20, 30] and not rec.miss[0]
    sync(2)                                  # step 1's setpoints reach the wire after SYNC 2
    ks.send_many(setpoints(11, 21, 31))
    ks.wait(2)
    assert ks.latched == [10, 20, 30]        # the drives still hold step 0's
    assert rec.miss[1] and rec.miss_reason[1] == MissReason.SEND_LATE
    sync(3)
    ks.wait(3)
    assert ks.latched == [11, 21, 31] and not rec.miss[2]
    # each setpoint logged once, as sent (its echo is not logged again)
    assert sum(1 for fid, d in hook.seen if fid in codec.DRIVE_RPDO_IDS) == 6


def test_a_sync_between_two_setpoints_splits_the_latch(wire):
    ks, rec, _, sync, _, _, _ = wire
    sync(0)
    ks.wait(0)
    frames = setpoints(5, 6, 7)
    ks.send_many(frames[:1])
    sync(1)
    ks.send_many(frames[1:])
    ks.wait(1)
    assert ks.latched == [5, 0, 0] and rec.miss_reason[0] == MissReason.SEND_LATE


def test_a_steps_frames_are_those_between_its_sync_and_the_next(wire):
    """The plant answers SYNC 0, SYNC 1 comes, the plant answers it: the loop gets answer 0
    in order, then nothing (its step is over), and answer 1 only after wait(1)."""
    ks, _, _, sync, _, _, plant = wire
    sync(0)
    ks.wait(0)
    a0 = answer(plant, 0)
    sync(1)
    a1 = answer(plant, 1)
    assert [ks.recv(0.1)[:2] for _ in range(3)] == a0
    assert ks.recv(0.1) is None and ks.recv(0.0) is None
    ks.wait(1)
    assert [ks.recv(0.1)[:2] for _ in range(3)] == a1


def test_a_late_answer_read_while_waiting_reaches_the_loop_before_the_next_steps(wire):
    ks, _, _, sync, _, _, plant = wire
    sync(0)
    ks.wait(0)
    late = answer(plant, 0)       # after the loop gave up on step 0: before SYNC 1
    sync(1)
    ks.wait(1)
    assert [ks.recv(0.1)[:2] for _ in range(3)] == late   # the loop counts them stale
    assert ks.recv(0.01) is None


def test_another_masters_setpoint_is_never_taken_for_ours(wire):
    ks, rec, cnt, sync, other, _, _ = wire
    sync(0)
    ks.wait(0)
    other.send(can.Message(arbitration_id=codec.DRIVE_RPDO_IDS[1], data=codec.encode_rpdo(0x0F, 1999),
                           is_extended_id=False))
    ks.send_many(setpoints(1, 2, 3))
    sync(1)
    ks.wait(1)
    assert ks.latched == [1, 2, 3] and not rec.miss[0]
    assert cnt["rx_bad_id"] == 1
    assert "RPDO 0x202 = 0f00cf07 on the bus that this controller did not send" in rec.errors[0]


def test_a_sync_the_controller_cannot_account_for_aborts(wire):
    ks, _, _, sync, _, _, _ = wire
    sync(0)
    ks.wait(0)
    sync(2)            # SYNC 1 never seen: another producer, or a lost frame
    with pytest.raises(Abort, match="SYNC 1: a SYNC with counter 03 on the bus, expected 02"):
        ks.wait(1)


def test_no_sync_aborts_after_the_timeout(wire):
    ks, _, _, sync, _, _, _ = wire
    sync(0)
    ks.wait(0)
    with pytest.raises(Abort, match=r"SYNC 1: not on the bus within 0.2 s of the previous one"):
        ks.wait(1)


def test_frames_after_the_limit_do_not_keep_the_wait_alive(wire):
    ks, _, _, sync, other, _, _ = wire
    sync(0)
    ks.wait(0)
    time.sleep(0.25)   # now only another master's RPDO, and after the limit
    other.send(can.Message(arbitration_id=codec.DRIVE_RPDO_IDS[0], data=codec.encode_rpdo(0x0F, 1),
                           is_extended_id=False))
    with pytest.raises(Abort, match="not on the bus within"):
        ks.wait(1)


def test_epoch_offset_maps_the_epoch_onto_perf_counter():
    off = epoch_offset()
    assert abs(time.time() - off - time.perf_counter()) < 0.01


def test_the_syncs_after_an_abort_are_counted_and_logged_at_stop(wire):
    ks, _, _, sync, _, hook, _ = wire
    sync(0)
    ks.wait(0)
    sync(1)
    sync(2)            # the loop aborted at step 0: these came before the task stopped
    time.sleep(0.01)
    assert ks.stop() == []
    assert ks.sent == 3 and [d for fid, d in hook.seen if fid == codec.SYNC_ID] == ["tx"] * 3
