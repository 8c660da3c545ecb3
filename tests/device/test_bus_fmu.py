"""The arm as an FMI-LS-BUS network FMU (issue 26): it builds and validates, frames go in and
out through its FMI interface as bus operations, and a session over FmuNode is the session
over PlantNode, bit for bit."""
from __future__ import annotations

import struct
import zipfile
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from can_bridge.device import bus_fmu, lsbus
from can_bridge.device.bus_fmi import BusFMU
from can_bridge.wire import codec
from plants.errors import UserError

HOT = (codec.SYNC_ID,) + codec.DRIVE_TPDO_IDS + codec.ENCODER_IDS + codec.DRIVE_RPDO_IDS


@pytest.fixture(scope="module")
def fmu_path():
    return bus_fmu.ensure_bus_fmu()


@pytest.fixture
def fmu(fmu_path):
    f = BusFMU(fmu_path)
    yield f
    f.close()


def sdo_upload(node: int, index: int, sub: int = 0) -> bytes:
    return lsbus.transmit(codec.SDO_RX_BASE + node, bytes([0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0]))


# ---- build and validation ------------------------------------------------------------------

def test_the_bus_fmu_builds_and_validates_with_its_terminal_and_manifest(fmu_path, tmp_path):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu_path)) == []
    md = read_model_description(str(fmu_path), validate=True, validate_variable_names=True,
                                validate_model_structure=True)
    assert md.coSimulation.modelIdentifier == "arm_bus" and md.coSimulation.hasEventMode
    v = {x.name: x for x in md.modelVariables}
    rx, tx = v["ArmCAN.Rx_Data"], v["ArmCAN.Tx_Data"]
    assert (rx.type, rx.causality, tx.type, tx.causality) == ("Binary", "input", "Binary", "output")
    with zipfile.ZipFile(fmu_path) as zf:   # FMPy does not read mimeType
        root = ET.fromstring(zf.read("modelDescription.xml"))
    mimes = {b.get("name"): b.get("mimeType") for b in root.iter("Binary")}
    assert set(mimes.values()) == {'application/org.fmi-standard.fmi-ls-bus.can; version="1.0.0"'}
    assert [c.valueReference for c in rx.clocks] == [v["ArmCAN.Rx_Clock"].valueReference]
    assert [c.valueReference for c in tx.clocks] == [v["ArmCAN.Tx_Clock"].valueReference]
    assert v["ArmCAN.Rx_Clock"].causality == "input" and v["ArmCAN.Tx_Clock"].causality == "output"
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(tmp_path)
        names = set(zf.namelist())
    assert {bus_fmu.TERMINALS, bus_fmu.MANIFEST, "sources/od_tables.h", "sources/arm_params.h"} <= names
    assert bus_fmu.check_extras(tmp_path) == []
    # the checks can fail: a wrong MIME type in the model description is caught
    md_file = tmp_path / "modelDescription.xml"
    md_file.write_text(md_file.read_text().replace('version=&quot;1.0.0&quot;', 'version=&quot;0.9&quot;', 1))
    assert any("mimeType" in p for p in bus_fmu.check_extras(tmp_path))


def test_the_parameters_are_the_first_fmus_with_the_same_defaults(fmu_path):
    from fmpy import read_model_description
    import fmus.build as fb

    md = read_model_description(str(fmu_path))
    got = {x.name: (x.valueReference, float(x.start)) for x in md.modelVariables
           if x.causality == "parameter" and x.type == "Float64"}
    for p in fb.variables():
        if p["causality"] == "parameter":
            assert got[p["name"]] == (p["valueReference"], p["start"]), p["name"]


# ---- frames through the FMI interface --------------------------------------------------------

def test_power_on_then_nmt_start_then_sync_answers_as_can_transmit_operations(fmu):
    # the bus simulation is configured first (CAN_BAUDRATE, 1 Mbit/s), then the nodes boot
    assert lsbus.operations(fmu.boot)[0] == (lsbus.CONFIGURATION, struct.pack("<IIBI", 0x40, 13, 1, 1000000))
    boot = lsbus.frames(fmu.boot)
    # every node: its boot-up message, then its heartbeat in pre-operational (as canopen's nodes)
    assert boot == [(codec.HEARTBEAT_BASE + n, d) for n in codec.ALL_NODES for d in (b"\x00", b"\x7f")]
    assert lsbus.frames(fmu.event(lsbus.transmit(codec.SYNC_ID, b"\x01"))) == []   # pre-operational
    fmu.event(lsbus.transmit(codec.NMT_ID, bytes([codec.NMT_START, 0])))
    ops = lsbus.operations(fmu.event(lsbus.transmit(codec.SYNC_ID, b"\x02")))
    assert {op for op, _ in ops} == {lsbus.CAN_TRANSMIT}
    ids = [i for i, _ in lsbus.frames(b"".join(raw for _, raw in ops))]
    assert ids == list(codec.DRIVE_TPDO_IDS + codec.ENCODER_IDS)   # arbitration order
    assert fmu.sync_info() == (1, 2)


def test_an_sdo_request_is_answered_in_the_same_event(fmu):
    fmu.event(b"")
    tx = lsbus.frames(fmu.event(sdo_upload(1, 0x1000)))
    assert [i for i, _ in tx] == [codec.SDO_TX_BASE + 1]
    assert tx[0][1][0] & 0xE0 == 0x40                             # an upload response


def test_heartbeats_come_from_do_step_at_the_fmus_own_time(fmu):
    fmu.event(lsbus.transmit(codec.NMT_ID, bytes([codec.NMT_START, 0])))
    assert fmu.next_event == pytest.approx(0.2)                    # 0x1017 = 200 ms
    assert fmu.step_to(0.1) == b""
    hb = lsbus.frames(fmu.step_to(0.25))
    assert sorted(i for i, _ in hb) == sorted(codec.HEARTBEAT_BASE + n for n in codec.ALL_NODES)
    assert {d for _, d in hb} == {bytes([codec.NMT_OPERATIONAL])}


def test_a_corrupt_operation_gets_a_format_error_and_the_rest_of_the_stream_is_refused(fmu):
    bad = struct.pack("<II", 0x99, 8)
    ops = lsbus.operations(fmu.event(bad + sdo_upload(1, 0x1000)))
    assert [op for op, _ in ops] == [lsbus.FORMAT_ERROR, lsbus.CAN_TRANSMIT]   # unknown op: skipped
    ops = lsbus.operations(fmu.event(struct.pack("<II", lsbus.CAN_TRANSMIT, 48)))
    assert [op for op, _ in ops] == [lsbus.FORMAT_ERROR]           # a Length that does not fit


def test_bus_off_by_request_or_by_bus_errors_reports_status_and_stops_transmitting(fmu):
    fmu.event(lsbus.transmit(codec.NMT_ID, bytes([codec.NMT_START, 0])))
    fmu.set_can_fault(1)
    assert lsbus.operations(fmu.event(b"")) == [(lsbus.STATUS, struct.pack("<IIB", lsbus.STATUS, 9, 2))]
    fmu.set_can_fault(2)
    ops = lsbus.operations(fmu.event(lsbus.transmit(codec.SYNC_ID, b"\x01")))
    assert ops == [(lsbus.STATUS, struct.pack("<IIB", lsbus.STATUS, 9, 3))]   # and no answer
    assert fmu.get_int("dropped_frames") == 0    # a bus-off controller does not even receive
    fmu.set_can_fault(0)
    assert lsbus.operations(fmu.event(b""))[0][1][-1] == lsbus.ERROR_ACTIVE
    # the standard's way: Bus Error operations as sender count TEC up by 8
    states = []
    for _ in range(32):
        states += [raw[-1] for op, raw in lsbus.operations(fmu.event(lsbus.bus_error(0x181, 1, True, True)))
                   if op == lsbus.STATUS]
    assert states == [lsbus.ERROR_PASSIVE, lsbus.BUS_OFF] and fmu.get_int("tec") == 256
    assert lsbus.frames(fmu.event(sdo_upload(1, 0x1000))) == []


# ---- the harness over it ------------------------------------------------------------------------

def test_what_the_fmu_cannot_honour_is_refused_naming_the_setting():
    from can_bridge.device.fmu_node import FmuNode
    from can_bridge.rig import PlantProcess
    from can_bridge.wire.settings import PlantSettings

    with pytest.raises(UserError, match=r"^plant\.encoder_noise = 0\.01: "):
        FmuNode("virtual:refuse", encoder_noise=0.01)
    with pytest.raises(UserError, match=r"^plant\.start_error = 2\.0: "):
        PlantProcess("virtual:refuse", plant=PlantSettings(device="fmu", start_error=2.0)).node()
    with pytest.raises(UserError, match=r"^fmu: device = fmu"):
        PlantSettings(device="fmu", fmu=__file__)


def test_a_session_over_the_network_fmu_is_the_session_over_plant_node_bit_for_bit(tmp_path):
    """Same arithmetic (model.c's RK4 under both; the devices' logic frame for frame), so the
    same costs, the same setpoints and answers on the wire, the same ground truth."""
    from harness.config import Config
    from harness.log.analyze import open_log
    from harness.session import Session

    def run(device):
        cfg = Config().with_overrides(task={"T": 0.5}, method={"max_trials": 3}, plant={"device": device},
                                      output={"dir": str(tmp_path), "name": device})
        log = open_log(Session(cfg, out=lambda *_: None).run().path)
        hot = [(f["id"][m], f["data"][m]) for f in log.iter_frames() for m in [np.isin(f["id"], HOT)]]
        trials = log.trials()
        return ([(t["summary"]["cost"], t["summary"]["cost_true"]) for t in trials], hot,
                [t["X"] for t in trials])

    costs_py, hot_py, x_py = run("python")
    costs_fmu, hot_fmu, x_fmu = run("fmu")
    assert len(costs_py) == 3 and costs_fmu == costs_py
    assert sum(len(i) for i, _ in hot_py) > 3 * 500 * 10
    assert len(hot_fmu) == len(hot_py)
    for (ia, da), (ib, db) in zip(hot_py, hot_fmu):
        assert np.array_equal(ia, ib) and np.array_equal(da, db)
    for a, b in zip(x_py, x_fmu):
        assert np.array_equal(a, b)


def test_fmu_node_in_its_own_thread_answers_sync_and_its_timers_send_heartbeats(virtual_bus):
    import time
    from can_bridge.device.fmu_node import FmuNode
    from can_bridge.wire import bus as canbus
    from can_bridge.wire.ports import make_port

    peer = canbus.open_bus(virtual_bus, codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS + codec.HEARTBEAT_IDS)
    node = FmuNode(virtual_bus, heartbeat_ms=20).start()      # a receive loop, not in-sender
    try:
        port = make_port(peer)
        port.send(codec.NMT_ID, bytes([codec.NMT_START, 0]))
        port.send(codec.SYNC_ID, b"\x01")
        got, t_end = [], time.monotonic() + 30.0   # ends once they came: a bound for a stalled host
        while time.monotonic() < t_end and len([i for i, _ in got if i in codec.HEARTBEAT_IDS]) < 3 * 7 + 14:
            r = port.recv(0.05)
            if r is not None:
                got.append(r)
        answers = [i for i, _ in got if i not in codec.HEARTBEAT_IDS]
        assert answers == list(codec.DRIVE_TPDO_IDS + codec.ENCODER_IDS)
        beats = [(i, d) for i, d in got if i in codec.HEARTBEAT_IDS and d == bytes([codec.NMT_OPERATIONAL])]
        assert len(beats) >= 2 * 7      # every node, every 20 ms, from the timer thread
        assert node.snapshot_stats()["sync"] == 1
    finally:
        node.close()
        peer.shutdown()


def test_a_shipped_wire_fault_scenario_gets_its_verdicts_over_the_network_fmu(tmp_path):
    """sync-lost: the fault's window counts trials from the bench resets the FMU answers."""
    import dataclasses
    from harness.testing import SUITE, load_scenario, run_scenario

    sc = load_scenario(SUITE / "sync-lost.toml")
    sc = dataclasses.replace(sc, config=sc.config.with_overrides(plant={"device": "fmu"}))
    r = run_scenario(sc, out_dir=tmp_path)
    assert r.verdicts and r.ok, [v for v in r.verdicts if not v.ok]


def test_bus_off_over_the_network_fmu_is_its_own_can_controller_and_gets_the_same_verdicts(tmp_path):
    """bus-off the standard's way: the FMU's controller goes bus-off (Status BUS_OFF, nothing
    in or out), not frames dropped at the port; the shipped scenario's verdicts hold."""
    import dataclasses
    from harness.log.analyze import open_log
    from harness.testing import SUITE, load_scenario, run_scenario

    sc = load_scenario(SUITE / "bus-off.toml")
    sc = dataclasses.replace(sc, config=sc.config.with_overrides(plant={"device": "fmu"}))
    r = run_scenario(sc, out_dir=tmp_path)
    assert r.verdicts and r.ok, [v for v in r.verdicts if not v.ok]
    injected = [m for _, m in open_log(r.log).topic("/fault/injected")]
    assert [m["trial"] for m in injected] == [1]
    assert "LS-BUS Status BUS_OFF" in injected[0]["detail"]


def test_the_bus_off_fault_sets_the_fmus_can_state_and_clears_it(monkeypatch):
    """What the FMU is told, step by step (its Status operations are tested above)."""
    from can_bridge.device.bus_fmi import BusFMU

    levels = []
    real = BusFMU.set_can_fault
    monkeypatch.setattr(BusFMU, "set_can_fault", lambda self, v: (levels.append(v), real(self, v))[1])
    from can_bridge.rig import PlantProcess
    from can_bridge.wire.settings import PlantSettings

    node = PlantProcess("virtual:busoff", plant=PlantSettings(device="fmu"),
                        faults=({"kind": "bus_off", "target": "plant", "steps": "2-3"},)).node()
    try:
        assert node.port.layer.wire == []        # not at the port
        node.faults.new_trial(None, reset=True)
        for j in range(6):
            node._handle(codec.SYNC_ID, bytes((j + 1,)))
            node.faults.on_sync()
        assert levels == [2, 0]
    finally:
        node.close()


def test_drive_and_encoder_fault_kinds_without_an_fmu_input_are_refused_over_the_network_fmu():
    from can_bridge.rig import PlantProcess
    from can_bridge.wire.settings import PlantSettings

    with pytest.raises(UserError, match=r"^faults = \['gain'\]: "):
        PlantProcess("virtual:refuse", plant=PlantSettings(device="fmu"),
                     faults=({"kind": "gain", "target": "drive3", "gain": 2.0},)).node()


def test_the_arm_parameters_are_tunable_in_event_mode_and_taken_at_the_next_bench_reset(fmu_path):
    """A payload change between trials: set in Event Mode, the physics keep the old arm until
    the bench reset (0x2000 = 1), then move as an FMU instantiated with the new value does."""
    x0 = [0.3, -0.2, 0.1, 1.0, -0.5, 0.8]
    reset = lsbus.transmit(codec.SDO_RX_BASE + codec.BENCH_NODE, bytes([0x2F, 0, 0x20, 0, 1, 0, 0, 0]))

    def started(**kw):
        f = BusFMU(fmu_path, x0=x0, **kw)
        f.event(lsbus.transmit(codec.NMT_ID, bytes([codec.NMT_START, 0])))
        return f

    def free_motion(f, n=40):   # no drive enabled: the arm swings from x0
        out = []
        for k in range(n):
            f.event(lsbus.transmit(codec.SYNC_ID, bytes([k + 1])))
            out.append(f.truth()[0])
        return np.array(out)

    a, b, c = started(), started(), None
    try:
        m = b.get_param("m_ee")
        ref = free_motion(a)
        with pytest.raises(UserError, match="m_ee = -1 must be"):      # checked, nothing taken
            b.event(b"", params={"m_ee": -1.0})
        with pytest.raises(UserError, match="tunable parameter; set it in Initialization Mode or Event Mode"):
            b.set_params({"m_ee": 3 * m})
        b.event(b"", params={"m_ee": 3 * m})
        assert np.array_equal(free_motion(b), ref)                    # the old arm until the reset
        assert [i for i, d in lsbus.frames(b.event(reset)) if d[0] == 0x60] == [codec.SDO_TX_BASE + codec.BENCH_NODE]
        heavy = free_motion(b)
        c = started(params={"m_ee": 3 * m})
        assert np.array_equal(heavy, free_motion(c)) and np.abs(heavy - ref).max() > 1e-3
    finally:
        for f in (a, b, c):
            if f is not None:
                f.close()
