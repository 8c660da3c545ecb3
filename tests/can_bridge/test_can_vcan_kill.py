"""A controller killed with SIGKILL mid-run leaves no SYNC on the bus (the kernel deletes the
broadcast manager's task with the dead process's socket) and the drives fall safe (UML
guest, vcan0). Its own module: its plant must be the only one on the bus."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from can_bridge.wire import codec, od
from can_bridge.device.cia402 import State
from can_bridge.rt_probe import Witness, sync_times

pytestmark = pytest.mark.vcan
SPEC = "socketcan:vcan0"
ROOT = Path(__file__).resolve().parents[2]


CHILD = r"""
import sys
import numpy as np
from can_bridge.master.controller_node import ControllerNode
c = ControllerNode(sys.argv[1], timing="realtime", max_missed=10**6)
c.connect(timeout=60.0)
print("connected", flush=True)
c.run(lambda j, x: np.zeros(3), 10**6)
"""


def test_a_controller_killed_with_sigkill_leaves_no_sync_and_the_drives_fall_safe():
    """The kernel deletes the SYNC task with the dead process's socket: no SYNC after it
    is gone, and the drives fault on SYNC loss (8 cycles)."""
    from can_bridge.master.controller_node import ControllerNode
    from can_bridge.rig import stop_plant_process

    from can_bridge.rig import PlantProcess, start_plant_process
    proc = start_plant_process(PlantProcess(bus=SPEC, rpdo_timeout=10**5))
    child = None
    try:
        wit = Witness("vcan0")
        child = subprocess.Popen([sys.executable, "-c", CHILD, SPEC], cwd=ROOT,
                                 stdout=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "connected"
        seen = []
        end = time.monotonic() + 60.0
        while len(seen) < 300 and time.monotonic() < end:   # its run is under way
            time.sleep(0.05)
            seen += wit.take()
        assert len(seen) >= 300
        child.send_signal(signal.SIGKILL)
        child.wait()
        t_dead = time.time()       # its sockets are closed by now
        time.sleep(0.3)
        ts, _ = sync_times(seen + wit.take())
        wit.close()
        assert ts.max() < t_dead
        with ControllerNode(SPEC) as c:
            c.connect(timeout=30.0)
            assert c.drive_states() == [State.FAULT] * 3
            for n in codec.DRIVE_NODES:
                assert c.sdo_read(n, od.ERROR_HISTORY, 1, fmt="<I") & 0xFFFF == codec.EMCY_SYNC_TIMEOUT
    finally:
        if child is not None and child.poll() is None:
            child.kill()
        stop_plant_process(proc)
