"""[wire]: every timeout of the wire a rig engineer tunes, checked where it is read (one-line
error naming the field), and carried to the nodes that use it (the controller, the stand-in
drives' watchdogs)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from can_bridge.master.controller_node import ControllerNode
from can_bridge.rig import open_rig, rig_for
from can_bridge.wire.settings import RxPath, Scheduling, SyncSource, WireSettings
from harness.config import Config
from plants.errors import UserError
from plants.fields import SettingError
from plants.params import X0

ROOT = Path(__file__).resolve().parents[2]


def test_the_defaults_are_the_wires_former_constants():
    w = WireSettings()
    assert (w.sdo_timeout, w.connect_timeout, w.enable_timeout, w.max_missed, w.spin) == (0.5, 0.0, 1.0, 20, 2e-4)
    assert (w.rpdo_timeout, w.sync_loss_cycles, w.sync_timeout) == (10, 8, 1.0)
    assert (w.sync, w.sync_trim, w.rx, w.rcvbuf, w.sched) == (SyncSource.AUTO, 0.0, RxPath.INLINE,
                                                               1 << 20, Scheduling.DEFAULT)


@pytest.mark.parametrize("field, value, says", [
    ("sdo_timeout", 0, "sdo_timeout: expected a positive number, got 0"),
    ("connect_timeout", -1, "connect_timeout: expected a number >= 0, got -1"),
    ("enable_timeout", float("inf"), "enable_timeout: expected a finite number, got inf"),
    ("max_missed", 2.5, "max_missed: expected an integer, got 2.5"),
    ("rpdo_timeout", 0, "rpdo_timeout: expected a positive number, got 0"),
    ("sync_loss_cycles", True, "sync_loss_cycles: expected a number, got True"),
    ("sync_timeout", "1s", "sync_timeout: expected a number, got '1s'"),
    ("sync_trim", -1e-5, "sync_trim: expected a number >= 0, got -1e-05"),
    ("spin", -1, "spin: expected a number >= 0"),
    ("rcvbuf", 0, "rcvbuf: expected a positive number, got 0"),
    ("sync", "bcm", "sync: expected one of auto, kernel, loop, got 'bcm'"),
    ("rx", "poll", "rx: expected one of inline, got 'poll'"),
    ("sched", "rr", "sched: expected one of default, batch, fifo, auto, got 'rr'"),
])
def test_a_bad_value_is_refused_naming_the_field(field, value, says):
    with pytest.raises(SettingError) as e:
        WireSettings(**{field: value})
    assert says in str(e.value)
    with pytest.raises(UserError) as e:        # from a configuration: section and field
        Config().with_overrides(wire={field: value})
    assert f"config wire.{says}" in str(e.value) and "\n" not in str(e.value)


def test_the_command_line_says_it_in_one_line():
    r = subprocess.run([sys.executable, "-m", "harness.cli", "run", "--set", "wire.sync_timeout=0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip() == "hil: error: config wire.sync_timeout: expected a positive number, got 0"


@pytest.mark.parametrize("kw, says", [
    ({"sync_trim": 1e-3}, "sync_trim 0.001: expected seconds >= 0 and less than the period 0.001"),
    ({"spin": 2e-3}, "spin 0.002: expected seconds >= 0 and less than the period 0.001"),
    ({"sync": "kernel"}, "sync = kernel: virtual:"),
    ({"enable_timeout": 0.0}, "enable_timeout 0.0: expected a positive finite number of seconds"),
    ({"max_missed": 0}, "max_missed 0: expected an integer >= 1"),
])
def test_the_controller_refuses_what_its_period_or_bus_cannot_do(virtual_bus, kw, says):
    with pytest.raises(UserError) as e:
        ControllerNode(virtual_bus, **kw)
    assert says in str(e.value)


def test_the_wire_reaches_the_controller_and_the_stand_in_drives(virtual_bus):
    wire = {"sdo_timeout": 0.7, "enable_timeout": 0.3, "max_missed": 7, "rpdo_timeout": 3,
            "sync_loss_cycles": 5, "sync_timeout": 2.5, "spin": 1e-4, "rcvbuf": 1 << 18,
            "connect_timeout": 4.0}
    with open_rig(rig_for(virtual_bus, wire=wire)) as rig:
        c, p = rig.ctl, rig.plant
        assert (c.sdo_timeout, c.enable_timeout, c.max_missed, c.rpdo_timeout, c.spin, c.rcvbuf) == \
            (0.7, 0.3, 7, 3, 1e-4, 1 << 18)
        assert (p.rpdo_timeout, p.sync_loss_cycles, p.sync_timeout) == (3, 5, 2.5)
    # a rig's own override of the stand-in's RPDO watchdog (benches) leaves the controller's
    with open_rig(rig_for(virtual_bus, wire={"rpdo_timeout": 3}, rpdo_timeout=500)) as rig:
        assert rig.plant.rpdo_timeout == 500 and rig.ctl.rpdo_timeout == 3


def test_the_wires_rpdo_timeout_faults_a_drive_whose_setpoints_stop(virtual_bus):
    """rpdo_timeout = 3 (lockstep: no deadline a loaded host could miss first): setpoints lost
    on the wire from step 50 on (SYNC still comes) fault
    the drives after 3 SYNCs (EMCY 0x8250), which the run reports, saying the controller
    sent them: the drive's watchdog guards the wire and a dead master. (A controller that
    merely misses deadlines keeps feeding its last setpoints: bounded by max_missed.)"""
    from can_bridge.faults import parse_faults
    spec = rig_for(virtual_bus, wire={"rpdo_timeout": 3, "timing": "lockstep"},
                   faults=parse_faults(["drop:rpdo,trials=0,steps=50-"]))
    with open_rig(spec) as rig:
        rig.ctl.reset_plant(X0)
        rec = rig.ctl.run(lambda j, x: np.zeros(3), 300, x0_hint=X0)
    assert rec.aborted and "EMCY 0x8250" in rec.abort_reason, rec.abort_reason
    assert "the controller sent a setpoint in every one of the" in rec.abort_reason
    assert 52 <= rec.steps_done <= 56
