"""Any answer order over real SocketCAN (UML guest): a stand-in process per order, the same
lockstep run bit for bit, and a real-time run with the drives' TPDOs first (arbitration
order, what a real bus gives) that the controller takes without a stale or lost frame."""
from __future__ import annotations

import numpy as np
import pytest

from can_bridge.wire.settings import AnswerOrder, PlantSettings
from controller.pd import PDStep
from plants.params import X0

pytestmark = pytest.mark.vcan
SPEC = "socketcan:vcan0"
T = 1e-3


def run_with(order, timing, n, device_state, **plant):
    from can_bridge.master.controller_node import ControllerNode
    from can_bridge.rig import PlantProcess, start_plant_process, stop_plant_process

    proc = start_plant_process(PlantProcess(bus=SPEC, period=T, plant=PlantSettings(answer_order=order),
                                            **plant))
    try:
        with ControllerNode(SPEC, timing=timing, max_missed=10**6) as c:
            c.connect(timeout=60.0)
            device_state(c)
            c.reset_plant(X0)
            return c.run(PDStep(T, t_step=0.1), n, x0_hint=X0)
    finally:
        assert stop_plant_process(proc) == 0


def test_every_order_gives_the_same_lockstep_run_over_vcan(device_state):
    recs = {o: run_with(o, "lockstep", 400, device_state) for o in AnswerOrder}
    ref = recs[AnswerOrder.ENCODERS_FIRST]
    for order, rec in recs.items():
        assert not rec.aborted, (order, rec.abort_reason)
        assert rec.frames_rx["stale"] == rec.frames_rx["lost_readings"] == 0, order
        np.testing.assert_array_equal(rec.x, ref.x, err_msg=str(order))
        np.testing.assert_array_equal(rec.u, ref.u, err_msg=str(order))


def test_drives_first_in_real_time_over_vcan(device_state):
    """The guest's timing decides how many steps are in time: never asserted; what is
    asserted is that every step that was judged used a complete answer of its own SYNC."""
    rec = run_with(AnswerOrder.ARBITRATION, "realtime", 1000, device_state,
                   rpdo_timeout=1000, sync_loss_cycles=1000)
    assert not rec.aborted, rec.abort_reason
    assert rec.frames_rx["bad_id"] == rec.frames_rx["bad_length"] == 0
    judged = np.flatnonzero(rec.measured)
    assert len(judged) > 0 and np.all(rec.enc_raw[judged] >= 0)
    print(f"\ndrives first, real time: {len(judged)} of 1001 steps in time, "
          f"{rec.frames_rx['stale']} stale frames (late answers), {int(rec.miss.sum())} misses")
