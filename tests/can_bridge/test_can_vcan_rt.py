"""Real time over SocketCAN with SYNC from the kernel's broadcast manager (UML guest, vcan0).

Every check is against an independent raw socket that records the wire (kernel timestamps,
read after the fact) or the plant's own counters; timing figures are printed, never
asserted. Run: ../shared/uml-vcan/run-in-uml-vcan.sh .venv/bin/python -m pytest --color=no -m vcan
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from can_bridge.rt_probe import Witness, sync_times
from can_bridge.wire import codec, od
from can_bridge.wire.record import MissReason
from plants.params import X0
from support import when_still

pytestmark = pytest.mark.vcan
T = 1e-3
SPEC = "socketcan:vcan0"


def zero(j, x):
    return np.zeros(3)


def counters(n):
    return [codec.sync_counter(j) for j in range(n)]


def plant(**watchdogs):
    from can_bridge.rig import PlantProcess, start_plant_process
    return start_plant_process(PlantProcess(bus=SPEC, period=T, **watchdogs))


@pytest.fixture(scope="module")
def patient_plant():
    """A plant process whose drives tolerate the guest's hiccups: the tests are about the
    wire, not the host's punctuality."""
    from can_bridge.rig import stop_plant_process
    proc = plant(rpdo_timeout=1000, sync_loss_cycles=1000)
    try:
        yield proc
    finally:
        assert stop_plant_process(proc) == 0


@pytest.fixture
def ctl(patient_plant, device_state):
    from can_bridge.master.controller_node import ControllerNode
    with ControllerNode(SPEC, timing="realtime", max_missed=10**6) as c:
        c.connect(timeout=60.0)
        device_state(c)
        c.reset_plant(X0)
        yield c
    assert patient_plant.poll() is None, "the plant process died"


def bench(c, index, fmt="<I"):
    return c.sdo_read(codec.BENCH_NODE, index, fmt=fmt)


def test_the_kernel_sends_exactly_the_runs_syncs_and_the_loop_uses_their_wire_times(ctl):
    n = 2000
    wit = Witness("vcan0", (codec.SYNC_ID,) + codec.DRIVE_RPDO_IDS)
    rx0 = when_still(lambda: bench(ctl, od.BENCH_SETPOINTS_RECEIVED))   # the last run's frames drained
    rec = ctl.run(zero, n, x0_hint=X0)
    time.sleep(0.1)                 # long enough for a SYNC too many to show
    frames = wit.take()
    wit.close()
    assert not rec.aborted, rec.abort_reason
    assert rec.sync == "kernel"
    ts, cs = sync_times(frames)
    assert np.array_equal(cs, counters(n + 1))            # n + 1, counters 1..240 cycling
    # the loop's SYNC times are those kernel timestamps (one offset between the clocks)
    np.testing.assert_allclose(np.diff(rec.t_sync), np.diff(ts), atol=1e-6)
    assert rec.frames_tx["sync"] == n + 1
    assert rec.frames_tx["total"] == n + 1 + rec.frames_tx["rpdo"] + 3   # + the disable RPDOs
    # every step is judged on its own frames: a step whose answer was in time used it
    print(f"\n{int(np.count_nonzero(rec.measured))} of {n + 1} steps measured in time")
    # the plant stepped once per SYNC (once it has caught up: under load it lags behind)
    assert when_still(lambda: bench(ctl, od.BENCH_STEPS)) == n
    sent = [f for f in frames if f[1] != codec.SYNC_ID]
    assert len(sent) == rec.frames_tx["rpdo"] + 3
    assert when_still(lambda: bench(ctl, od.BENCH_SETPOINTS_RECEIVED)) - rx0 == len(sent)   # every setpoint arrived
    pe = np.abs(np.diff(ts) - T) * 1e6
    print(f"\nkernel SYNC, {n} steps: {int(rec.miss.sum())} misses "
          f"{rec.summary()['miss_reasons']}; SYNC period error p50 {np.percentile(pe, 50):.0f} us, "
          f"p99 {np.percentile(pe, 99):.0f} us, max {pe.max():.0f} us")


def test_policy_overrun_setpoints_reach_the_wire_after_the_next_sync(ctl):
    """A policy that sleeps 3 periods misses (POLICY_LATE); its setpoints go on the wire only
    after the next SYNC (seen by an independent socket), and the drives applying them a
    cycle late is no rogue torque. The sleep is at the first call at or after steps 100
    and 400: a step the guest made late has no policy call (injected delay, not luck)."""
    todo, late_at = [100, 400], []

    def policy(j, x):    # step j commands j per mille: each setpoint is recognisable
        if todo and j >= todo[0]:
            todo.pop(0)
            late_at.append(j)
            time.sleep(3 * T)
        return np.full(3, j * codec.TORQUE_UNIT)

    n = 600
    wit = Witness("vcan0", (codec.SYNC_ID, codec.DRIVE_RPDO_IDS[0]))
    rec = ctl.run(policy, n, x0_hint=X0)
    frames = wit.take()
    wit.close()
    assert not rec.aborted, rec.abort_reason
    syncs = [i for i, (_, fid, _) in enumerate(frames) if fid == codec.SYNC_ID]
    assert len(syncs) == n + 1 and len(late_at) == 2
    for j in late_at:
        assert rec.miss_reason[j] == MissReason.POLICY_LATE
        mine = codec.encode_rpdo(0x0F, j)
        at = [i for i, (_, fid, d) in enumerate(frames) if fid == codec.DRIVE_RPDO_IDS[0] and d == mine]
        assert at and at[0] > syncs[j + 1]    # (again later: held while steps miss)


def test_the_kernels_sync_stops_when_a_run_aborts_or_raises(ctl):
    for exc in (ValueError("boom"), KeyboardInterrupt()):
        def policy(j, x):     # at the first call from step 200 on (a late step has none)
            if j >= 200:
                raise exc
            return np.zeros(3)

        wit = Witness("vcan0")
        if isinstance(exc, KeyboardInterrupt):
            with pytest.raises(KeyboardInterrupt):
                ctl.run(policy, 5000, x0_hint=X0)
            rec = None
        else:
            rec = ctl.run(policy, 5000, x0_hint=X0)
        t_back = time.time()
        time.sleep(0.1)
        ts, cs = sync_times(wit.take())
        wit.close()
        assert len(ts) > 200 and ts.max() < t_back     # none after the run returned
        assert np.array_equal(cs, counters(len(ts)))
        if rec is not None:
            assert rec.aborted and "policy raised ValueError" in rec.abort_reason
            # every SYNC the kernel sent is accounted for, the ones after the abort too
            assert rec.frames_tx["total"] - rec.frames_tx["rpdo"] - 3 == len(ts)
        ctl.enable()       # the drives were left safe (disabled): ready for the next run
        ctl.disable()


def test_another_masters_setpoints_are_a_rogue_torque_not_ours(ctl):
    """A third node sends its own RPDO1 to drive 1 all along: the drive applies it now and
    then, the controller never takes it for its own (it is no echo of ours), so the torque
    check aborts the run."""
    import threading

    import can

    stop = threading.Event()

    def rogue():
        bus = can.Bus(interface="socketcan", channel="vcan0")
        try:
            while not stop.wait(0.0002):
                bus.send(can.Message(arbitration_id=codec.DRIVE_RPDO_IDS[0],
                                     data=codec.encode_rpdo(0x0F, 1500), is_extended_id=False))
        finally:
            bus.shutdown()

    t = threading.Thread(target=rogue, daemon=True)
    t.start()
    try:
        rec = ctl.run(zero, 20000, x0_hint=X0)
    finally:
        stop.set()
        t.join()
    assert rec.aborted and "drive 1 applies 1500 per mille" in rec.abort_reason
    assert any("RPDO 0x201 = 0f00dc05 on the bus that this controller did not send" in e
               for e in rec.errors)
    assert rec.frames_rx["bad_id"] > 0
