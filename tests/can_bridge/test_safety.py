"""Safety on the rig's path, each fault injected: no hang, drives that fall safe when their
master dies (an independent CANopen master, the canopen library, configures and then
abandons them), no torque the controller did not command, no second device on a node id,
no orphaned plant process."""
from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from can_bridge.device.cia402 import State
from can_bridge.device.plant_node import PlantNode
from can_bridge.master.cia402_master import DriveError
from can_bridge.master.controller_node import ControllerNode
from can_bridge.wire import codec, od
from plants.params import X0
from support import wait_for

ROOT = Path(__file__).resolve().parents[2]


def zero_policy(j, x):
    return np.zeros(3)


def plain_bus(virtual_bus: str) -> can.BusABC:
    """python-can's own virtual bus on the test's channel: a third node on the bus."""
    return can.Bus(interface="virtual", channel=virtual_bus.split(":", 1)[1])


# ---- no hang ---------------------------------------------------------------------------------

def test_a_dead_plant_with_stale_frames_on_the_bus_aborts_within_the_step_deadline(wire, virtual_bus):
    """The plant stops answering mid-trial while another node keeps sending an old encoder
    frame every 30 ms: the step's deadline counts only the frames it needs, so the run
    aborts (it used to wait for ever: every stale frame restarted the timeout)."""
    plant, ctl, _ = wire
    stop = threading.Event()
    stale = codec.encode_encoder(codec.ssi_word(100), 200)   # a SYNC counter no step has now

    def babble():
        bus = plain_bus(virtual_bus)
        try:
            while not stop.wait(0.03):
                bus.send(can.Message(arbitration_id=codec.ENCODER_IDS[0], data=stale,
                                     is_extended_id=False))
        finally:
            bus.shutdown()

    def policy(j, x):
        if j == 50:
            plant.stop()          # the hot loop ends: no more answers
        return np.zeros(3)

    t = threading.Thread(target=babble, daemon=True)
    t.start()
    box = {}
    runner = threading.Thread(target=lambda: box.update(rec=ctl.run(policy, 2000, x0_hint=X0)))
    try:
        runner.start()
        runner.join(20.0)
        assert not runner.is_alive(), "the controller hangs"
    finally:
        stop.set()
        t.join()
    rec = box["rec"]
    assert rec.aborted and "no complete answer within 0.1 s" in rec.abort_reason
    assert rec.frames_rx["stale"] >= 1 or rec.measured[:51].all()
    assert not ctl.enabled
    # the safe state reached the drives over SDO (the service path still runs)
    assert all(d.sm.state == State.SWITCH_ON_DISABLED for d in plant.drives)


def test_a_step_deadline_is_validated():
    for bad in (float("nan"), float("inf"), -1.0, 0.0):
        with pytest.raises(Exception, match="measure_timeout"):
            ControllerNode("virtual:unused", measure_timeout=bad)


# ---- drives fall safe when their master dies ---------------------------------------------------

class IndependentMaster:
    """The canopen library as master of drive 1: configures the watchdogs, starts the node,
    walks CiA 402 to Operation enabled, produces a heartbeat and SYNC on demand."""

    def __init__(self, virtual_bus: str):
        self.net = canopen.Network(plain_bus(virtual_bus))
        self.net.connect()
        self.drive = self.net.add_node(canopen.RemoteNode(1, canopen.ObjectDictionary()))
        self.emcy = []
        self.drive.emcy.add_callback(lambda e: self.emcy.append(e.code))

    def configure(self, cycle_us: int, consumer_ms: int) -> None:
        sdo = self.drive.sdo
        sdo.download(od.COMMUNICATION_CYCLE, 0, struct.pack("<I", cycle_us))
        sdo.download(od.CONSUMER_HEARTBEAT, 1, struct.pack("<I", codec.MASTER_NODE << 16 | consumer_ms))
        assert struct.unpack("<I", sdo.upload(od.CONSUMER_HEARTBEAT, 1))[0] == \
            codec.MASTER_NODE << 16 | consumer_ms
        sdo.download(od.MODES_OF_OPERATION, 0, struct.pack("<b", 10))
        self.drive.nmt.state = "OPERATIONAL"
        for cw in (0x06, 0x07, 0x0F):
            sdo.download(od.CONTROLWORD, 0, struct.pack("<H", cw))
        assert struct.unpack("<H", sdo.upload(od.STATUSWORD, 0))[0] & 0x6F == 0x27

    def heartbeat(self, period: float):
        return self.net.send_periodic(codec.MASTER_HEARTBEAT_ID,
                                      codec.encode_heartbeat(codec.NMT_OPERATIONAL), period)

    def state(self) -> int:
        return struct.unpack("<H", self.drive.sdo.upload(od.STATUSWORD, 0))[0]

    def close(self):
        self.net.disconnect()


def test_drive_faults_when_the_master_heartbeat_stops(virtual_bus):
    plant = PlantNode(virtual_bus, x0=X0, sync_timeout=30.0).start()
    master = IndependentMaster(virtual_bus)
    try:
        master.configure(cycle_us=0, consumer_ms=40)
        hb = master.heartbeat(0.005)
        time.sleep(0.3)      # heartbeats flowing: no fault
        assert plant.drives[0].sm.state == State.OPERATION_ENABLED
        t0 = time.monotonic()
        hb.stop()            # the master dies
        assert wait_for(lambda: plant.drives[0].sm.state == State.FAULT)
        reaction = time.monotonic() - t0
        assert wait_for(lambda: codec.EMCY_HEARTBEAT in master.emcy)
        assert plant.drives[0].sm.fault_code == codec.EMCY_HEARTBEAT
        assert reaction < 25.0   # the 30 s SYNC fallback cannot have done it
    finally:
        master.close()
        plant.close()


def test_drive_faults_after_a_few_communication_cycles_without_sync(virtual_bus):
    plant = PlantNode(virtual_bus, x0=X0, sync_timeout=30.0).start()
    master = IndependentMaster(virtual_bus)
    try:
        master.configure(cycle_us=2000, consumer_ms=0)      # SYNC monitoring only
        for j in range(5):                                   # SYNCs with setpoints, then none
            master.net.send_message(codec.DRIVE_RPDO_IDS[0], codec.encode_rpdo(0x0F, 0))
            master.net.send_message(codec.SYNC_ID, codec.encode_sync(j + 1))
            time.sleep(0.002)
        assert wait_for(lambda: plant.drives[0].sm.state == State.FAULT)
        assert wait_for(lambda: codec.EMCY_SYNC_TIMEOUT in master.emcy)
    finally:
        master.close()
        plant.close()


def test_plant_refuses_watchdog_timeouts_that_are_not_finite():
    from plants.errors import UserError
    for bad in (float("nan"), float("inf"), -1.0, 0.0):
        with pytest.raises(UserError, match="sync_timeout"):
            PlantNode("virtual:unused", sync_timeout=bad)
    r = subprocess.run([sys.executable, "-m", "harness.cli", "plant", "--bus", "virtual",
                        "--sync-timeout", "nan"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "sync_timeout nan: expected a positive finite" in r.stderr


def test_controller_configures_and_verifies_the_watchdogs_before_each_trial(wire):
    plant, ctl, _ = wire
    assert ctl.run(zero_policy, 3, x0_hint=X0).ok
    d = plant.drives[0]
    assert (d.cycle_us, d.hb_node, d.hb_ms) == (0, codec.MASTER_NODE, ctl.heartbeat_timeout_ms)
    ctl.reset_plant(X0)
    assert ctl.run(zero_policy, 3, x0_hint=X0, timing="realtime").ok
    assert d.cycle_us == 1000
    # the controller's heartbeat reaches the plant
    assert plant._last_hb is not None and time.monotonic() - plant._last_hb < 1.0


# ---- no torque the controller did not command ------------------------------------------------

def rogue_drive(plant, from_rpdo: int, permille: int = 30000):
    """Drive 1 of the stand-in applies `permille` from its `from_rpdo`-th setpoint on, as if a
    third node had raised max torque 0x6072 and sent its own target (a deterministic stand-in
    for the race a real rogue wins now and then)."""
    orig = plant._take_rpdos      # RPDO1 is synchronous: it takes effect at the SYNC

    def take():
        orig()
        d = plant.drives[0]
        if d.rpdo_rx >= from_rpdo:
            d.max_torque, d.latched = 30000, permille

    plant._take_rpdos = take


def test_a_rogue_torque_aborts_the_run(wire):
    plant, ctl, _ = wire
    rogue_drive(plant, from_rpdo=30)
    rec = ctl.run(zero_policy, 200, x0_hint=X0)
    assert rec.aborted and "applies 30000 per mille, commanded 0" in rec.abort_reason
    assert "rogue torque" in rec.abort_reason
    assert 29 <= rec.steps_done <= 31          # caught at the SYNC that reported it
    assert all(d.sm.state == State.SWITCH_ON_DISABLED for d in plant.drives)


def test_a_third_node_lowering_max_torque_is_caught_in_the_run_and_before_the_next(wire, virtual_bus):
    """A third node (the canopen library) writes max torque 0x6072 = 500 per mille over SDO
    mid-run; the drive then saturates the controller's 1000: a torque it did not command."""
    plant, ctl, _ = wire
    net = canopen.Network(plain_bus(virtual_bus))
    net.connect()
    drive = net.add_node(canopen.RemoteNode(1, canopen.ObjectDictionary()))

    def policy(j, x):
        if j == 30:
            drive.sdo.download(od.MAX_TORQUE, 0, struct.pack("<H", 500))
        return np.full(3, 0.1)      # 1000 per mille

    try:
        rec = ctl.run(policy, 200, x0_hint=X0)
    finally:
        net.disconnect()
    assert rec.aborted and ("applies 500 per mille" in rec.abort_reason
                            or "limits the torque" in rec.abort_reason), rec.abort_reason
    assert rec.steps_done < 40
    with pytest.raises(DriveError, match="max torque 0x6072 reads 500, expected 2000"):
        ctl.run(zero_policy, 3, x0_hint=X0)


def test_a_session_that_sees_a_rogue_torque_never_uses_the_trial(tmp_path, virtual_bus, monkeypatch):
    from harness.log.analyze import open_log
    from harness.config import Config
    from harness.session import Session
    import harness.session as session_mod
    from plants.errors import UserError

    real, calls = session_mod.run_trial, []

    def run_trial(rig, frames, policy, problem, **kw):      # the rogue strikes in the second trial
        calls.append(1)
        if len(calls) == 2:
            rogue_drive(rig.plant, from_rpdo=20)
        return real(rig, frames, policy, problem, **kw)

    monkeypatch.setattr(session_mod, "run_trial", run_trial)
    cfg = Config().with_overrides(task={"T": 0.2}, method={"max_trials": 3},
                                  output={"dir": str(tmp_path), "name": "rogue"},
                                  wire={"bus": virtual_bus})
    with pytest.raises(UserError, match="rogue torque"):
        Session(cfg, out=lambda *_: None).run()
    log = open_log(tmp_path / "rogue.mcap")
    summaries = [m for _, m in log.topic("/trial/summary")]
    assert [s["accepted"] for s in summaries] == [True, False]
    assert summaries[1]["aborted"] and "rogue torque" in summaries[1]["abort_reason"]
    assert [t["complete"] for t in log.trials()] == [True, False]
    assert any(m["kind"] == "aborted" for _, m in log.topic("/session/event"))


def test_a_second_device_on_a_drive_id_is_refused(virtual_bus):
    a = PlantNode(virtual_bus, x0=X0).start()
    b = PlantNode(virtual_bus, x0=X0).start()
    try:
        with ControllerNode(virtual_bus) as ctl:
            with pytest.raises(DriveError, match="devices answer its SDO requests"):
                ctl.connect()
    finally:
        a.close()
        b.close()


# ---- no orphan --------------------------------------------------------------------------------

PARENT = """
import sys, time
from can_bridge.rig import PlantProcess, start_plant_process
proc = start_plant_process(PlantProcess(bus=sys.argv[1]))
print(proc.pid, flush=True)
time.sleep(60)
"""


def test_the_plant_process_dies_with_its_parent(virtual_bus):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, virtual_bus], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert wait_for(lambda: _alive(child))
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    assert wait_for(lambda: not _alive(child)), "the plant outlived its parent"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False
