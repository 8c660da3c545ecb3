"""Real SocketCAN: the plant node and the controller node in two OS processes on vcan0.

Run inside the UML guest (this kernel has no CAN):
    ../shared/uml-vcan/run-in-uml-vcan.sh .venv/bin/python -m pytest --color=no -m vcan tests/
Skipped elsewhere (see conftest.py). Timing figures are printed, never asserted.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from can_bridge.wire import codec
from controller.pd import PDStep, settled
from plants.params import X0
from support import when_still

pytestmark = pytest.mark.vcan
T = 1e-3


@pytest.fixture(scope="module")
def vcan_plant():
    """`hil plant` in its own process on vcan0, tolerant of UML's scheduling hiccups in
    real time (a drive faults only after 1000 SYNCs without a setpoint or 1000 cycles
    without SYNC): these tests are about the wire, not the host's punctuality."""
    from can_bridge.rig import PlantProcess, start_plant_process, stop_plant_process

    spec = "socketcan:vcan0"
    proc = start_plant_process(PlantProcess(bus=spec, period=T, rpdo_timeout=1000,
                                            sync_loss_cycles=1000))
    try:
        yield spec, proc
    finally:
        assert stop_plant_process(proc) == 0


@pytest.fixture
def ctl(vcan_plant, device_state):
    from can_bridge.master.controller_node import ControllerNode

    spec, proc = vcan_plant
    # lockstep waits up to 10 s for an answer: the guest pauses for 0.3 s now and then
    with ControllerNode(spec, max_missed=10**6, measure_timeout=10.0) as c:
        c.connect(timeout=60.0)
        device_state(c)
        c.reset_plant(X0)
        yield c
    assert proc.poll() is None, "the plant process died"


def rpdos_received(c, rx0, expected, timeout=10.0):
    """The plant's RPDO count since rx0, once it reaches `expected` or the timeout passes:
    the plant may still be draining the last frames (the shutdown setpoints) when asked."""
    deadline = time.monotonic() + timeout
    while bench(c, 0x2008) - rx0 < expected and time.monotonic() < deadline:
        time.sleep(0.05)
    return bench(c, 0x2008) - rx0


def bench(c, index, fmt="<I"):
    return c.sdo_read(codec.BENCH_NODE, index, fmt=fmt)


def test_lockstep_two_processes_matches_the_virtual_bus(ctl, virtual_bus):
    from can_bridge.master.controller_node import ControllerNode
    from can_bridge.device.plant_node import PlantNode

    n = 4000
    policy = PDStep(T, t_step=0.5)
    rx0 = when_still(lambda: bench(ctl, 0x2008))   # the last run's shutdown frames drained
    rec = ctl.run(policy, n, x0_hint=X0)
    assert rec.ok, rec.abort_reason
    assert rec.frames_tx["sync"] == n + 1 and rec.frames_tx["rpdo"] == 3 * n + 3   # + the opening frames
    assert rec.frames_rx["encoder"] == rec.frames_rx["tpdo"] == 3 * (n + 1)
    assert sum(rec.frames_rx[k] for k in ("stale", "bad_id", "bad_length", "error_frames",
                                          "invalid_readings", "lost_readings")) == 0
    # the plant process saw every SYNC and every setpoint, and nothing it does not consume
    assert bench(ctl, 0x2005) == n          # FMU steps since the reset (SYNCs - 1)
    assert rpdos_received(ctl, rx0, 3 * n + 6) == 3 * n + 6   # + the disable
    assert bench(ctl, 0x2006) == 0
    assert bench(ctl, 0x2009) == 0          # kernel filters: no foreign frame reached it
    assert settled(rec.x[:, :3], policy.q1, period=T) is not None
    steps = np.diff(rec.t_sync)
    print(f"\nvcan lockstep: {1 / np.median(steps):.0f} steps/s (median), "
          f"answer latency p50 {np.nanmedian(rec.t_meas - rec.t_sync) * 1e6:.0f} us")
    # the same run in one process on the virtual bus: bit-identical
    plant = PlantNode(virtual_bus, x0=X0).start()
    try:
        with ControllerNode(virtual_bus) as c2:
            c2.connect()
            c2.reset_plant(X0)
            ref = c2.run(policy, n, x0_hint=X0)
    finally:
        plant.close()
    assert np.array_equal(rec.x, ref.x) and np.array_equal(rec.u, ref.u)


def test_realtime_two_processes(ctl):
    n = 2000
    rx0 = when_still(lambda: bench(ctl, 0x2008))   # the last run's shutdown frames drained
    rec = ctl.run(PDStep(T, t_step=0.5), n, x0_hint=X0, timing="realtime")
    assert not rec.aborted, rec.abort_reason
    # in real time the plant may lag a few SYNCs behind (its SDO server answers from
    # another socket than its SYNCs queue on): every SYNC stepped once it has caught up
    assert rec.frames_tx["sync"] == n + 1 and when_still(lambda: bench(ctl, 0x2005)) == n
    # every setpoint sent arrived (late ones included); misses are counted, not lost
    expected = rec.frames_tx["rpdo"] + 3
    assert rpdos_received(ctl, rx0, expected) == expected
    assert rec.frames_rx["bad_id"] == rec.frames_rx["bad_length"] == 0
    pe = np.abs(rec.period_error) * 1e6
    print(f"\nvcan real time 1 kHz, {n} steps: {int(rec.miss.sum())} deadline misses; SYNC period "
          f"error p50 {np.percentile(pe, 50):.0f} us, p99 {np.percentile(pe, 99):.0f} us, "
          f"max {pe.max():.0f} us; plant: {bench(ctl, 0x2006) // 3} SYNCs without a fresh setpoint")


def test_ground_truth_and_ideal_sensing_across_processes(vcan_plant):
    from can_bridge.master.controller_node import ControllerNode
    from can_bridge.device.truth import TruthTap

    spec, _ = vcan_plant
    listener = TruthTap()
    with ControllerNode(spec, sensing="ideal", on_frame=listener) as c:
        c.connect(timeout=60.0)
        c.reset_plant(X0)
        listener.take()
        rec = c.run(PDStep(T, t_step=0.1), 300, x0_hint=X0)
        c.configure_bench(truth_stream=False)
    gt = listener.take()
    assert rec.ok and rec.frames_rx["truth"] == 3 * 301
    assert gt["x"].shape == (301, 6)
    assert np.array_equal(gt["counter"], [codec.sync_counter(j) for j in range(301)])
    np.testing.assert_allclose(gt["x"][0], X0, atol=1e-7)
    assert np.array_equal(gt["x"], rec.x)     # what ideal sensing used is the truth stream
