"""The plant-side fault kinds over the network FMU: its fault injection inputs (drive fault,
rogue torque, encoder status and parity) act where PlantNode's hooks act, so the shipped
scenarios get their verdicts and a faulted trial's frames are those over PlantNode."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from can_bridge.device import bus_fmu
from can_bridge.wire import codec
from plants.errors import UserError

HOT = (codec.SYNC_ID,) + codec.DRIVE_TPDO_IDS + codec.ENCODER_IDS + codec.DRIVE_RPDO_IDS + codec.EMCY_IDS


@pytest.fixture(scope="module", autouse=True)
def fmu_path():
    return bus_fmu.ensure_bus_fmu()


def over(name: str, device: str = "fmu", **out):
    from harness.testing import SUITE, load_scenario

    sc = load_scenario(SUITE / f"{name}.toml")
    return dataclasses.replace(sc, config=sc.config.with_overrides(plant={"device": device}, **out))


@pytest.mark.parametrize("name", ["drive-fault", "drive-fault-silent", "encoder-invalid", "encoder-parity",
                                  "rogue-torque"])
def test_a_shipped_plant_side_fault_scenario_gets_its_verdicts_over_the_network_fmu(name, tmp_path):
    from harness.log.analyze import open_log
    from harness.testing import run_scenario

    r = run_scenario(over(name), out_dir=tmp_path)
    assert r.verdicts and r.ok, [v for v in r.verdicts if not v.ok]
    injected = [m for _, m in open_log(r.log).topic("/fault/injected")]
    assert injected and {m["trial"] for m in injected} == {1}


def hot_frames(log_path):
    from harness.log.analyze import open_log

    log = open_log(log_path)
    chunks = [(f["id"][m], f["data"][m]) for f in log.iter_frames() for m in [np.isin(f["id"], HOT)]]
    hot = (np.concatenate([i for i, _ in chunks]), np.concatenate([d for _, d in chunks]))
    injected = [(m["trial"], m["step"], m["action"], m["detail"]) for _, m in log.topic("/fault/injected")]
    return hot, injected


@pytest.mark.parametrize("name", ["drive-fault", "drive-fault-silent", "encoder-invalid", "encoder-parity",
                                  "rogue-torque"])
def test_a_faulted_trial_over_the_network_fmu_is_the_trial_over_plant_node_bit_for_bit(name, tmp_path):
    from harness.testing import run_scenario

    runs = {}
    for device in ("python", "fmu"):
        r = run_scenario(over(name, device), out_dir=tmp_path / device)
        runs[device] = hot_frames(r.log)
    (hot_py, inj_py), (hot_fmu, inj_fmu) = runs["python"], runs["fmu"]
    assert inj_fmu == inj_py
    assert len(hot_py[0]) > 1000      # the log's chunks may differ: the frames may not
    assert np.array_equal(hot_fmu[0], hot_py[0]) and np.array_equal(hot_fmu[1], hot_py[1])


def test_the_fault_inputs_are_fmu_inputs_in_its_model_description(fmu_path):
    from fmpy import read_model_description

    v = {x.name: x for x in read_model_description(str(fmu_path)).modelVariables}
    for name, vr, _ in bus_fmu.FAULT_INPUTS:
        assert (v[name].valueReference, v[name].causality, v[name].variability, v[name].type) == \
            (vr, "input", "discrete", "Int32")
    assert v["drive_error2"].causality == "output"


def test_kinds_the_fmu_has_no_input_for_are_refused_in_one_line():
    from can_bridge.rig import PlantProcess
    from can_bridge.wire.settings import PlantSettings

    for kind, extra in (("bias", {"counts": 3}), ("saturation", {"limit": 0.1})):
        with pytest.raises(UserError, match=rf"^faults = \['{kind}'\]: "):
            PlantProcess("virtual:refuse", plant=PlantSettings(device="fmu"),
                         faults=({"kind": kind, **extra},)).node()


def test_a_payload_change_over_the_network_fmu_is_the_change_over_plant_node(tmp_path):
    """The param kind: the FMU's tunable arm parameters, set with the reset request, give the
    same trials (every hot-path frame, the injection records) and the same verdicts."""
    from harness.testing import run_scenario

    runs = {}
    for device in ("python", "fmu"):
        r = run_scenario(over("payload-change", device), out_dir=tmp_path / device)
        assert r.verdicts and r.ok, (device, [v for v in r.verdicts if not v.ok])
        runs[device] = hot_frames(r.log)
    (hot_py, inj_py), (hot_fmu, inj_fmu) = runs["python"], runs["fmu"]
    assert [t for t, *_ in inj_fmu] == list(range(6, 12)) and inj_fmu == inj_py
    assert np.array_equal(hot_fmu[0], hot_py[0]) and np.array_equal(hot_fmu[1], hot_py[1])


def test_drive_injected_reports_whether_the_fault_input_acted_in_that_sync(fmu_path):
    """The injection record over the FMU comes from drive_injected: the input acts only on a
    drive not in Fault when its SYNC reaches it, which a fault reset in that SYNC changes."""
    from can_bridge.device import lsbus
    from can_bridge.device.bus_fmi import BusFMU
    from can_bridge.device.cia402 import CW_FAULT_RESET

    code, vr = 0x2310, bus_fmu.VR_INJ      # drive 1's EMCY code input
    f = BusFMU(fmu_path)
    try:
        f.event(lsbus.transmit(codec.NMT_ID, bytes([codec.NMT_START, 0])))

        def sync(k, rx=b""):
            f.event(rx + lsbus.transmit(codec.SYNC_ID, bytes([k])), {vr: code})
            return f.get_int("drive_injected"), f.get_int("drive_error1")

        assert sync(1) == (0b001, code)        # acted: the drive was not in Fault
        assert sync(2) == (0, code)            # in Fault already: nothing new
        reset = lsbus.transmit(codec.DRIVE_RPDO_IDS[0], codec.encode_rpdo(CW_FAULT_RESET, 0))
        assert sync(3, reset) == (0b001, code)   # reset in this SYNC, then the input acted again
        f.set_ints({vr: 0})                    # no input: a reset (a rising edge) and no fault
        f.event(lsbus.transmit(codec.DRIVE_RPDO_IDS[0], codec.encode_rpdo(0, 0)) + lsbus.transmit(codec.SYNC_ID, b"\x04"))
        f.event(reset + lsbus.transmit(codec.SYNC_ID, b"\x05"))
        assert (f.get_int("drive_injected"), f.get_int("drive_error1")) == (0, 0)
    finally:
        f.close()
