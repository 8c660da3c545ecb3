"""Plant node and controller node on the in-process virtual bus, with the real FMU."""
from __future__ import annotations

import time

import numpy as np
import pytest

from can_bridge.device.cia402 import State
from can_bridge.device.plant_node import PlantNode
from can_bridge.device.truth import TruthRecorder
from can_bridge.master.controller_node import ControllerNode, DriveError
from can_bridge.wire import codec
from controller.pd import PDStep, settled
from plants.errors import UserError
from plants.params import X0
from plants.params import TORQUE_LIMIT
from support import wait_for

T = 1e-3


def zero_policy(j, x):
    return np.zeros(3)


def test_closed_loop_4s_at_1khz_exact_frames_and_settles(wire):
    plant, ctl, _ = wire
    seen = {"tx": 0, "rx": 0}
    ctl.on_frame = lambda m, d: seen.__setitem__(d, seen[d] + 1)
    truth = TruthRecorder(plant)
    n = 4000
    policy = PDStep(T, t_step=0.5)
    rec = ctl.run(policy, n, x0_hint=X0)
    ctl.on_frame = None
    assert rec.ok, rec.abort_reason
    # the controller's side: 3 opening frames (RPDO1 of each drive before SYNC 0: a drive
    # holds synchronous RPDO data for the next SYNC), n + 1 SYNCs, 3 n setpoints, then 3
    # shutdown frames
    assert rec.frames_tx == {"sync": n + 1, "rpdo": 3 * n + 3, "heartbeat": 0, "held": 0,
                             "total": 4 * n + 1 + 6}
    assert rec.frames_rx["encoder"] == rec.frames_rx["tpdo"] == 3 * (n + 1)
    for k in ("stale", "bad_id", "bad_length", "error_frames", "invalid_readings",
              "lost_readings"):
        assert rec.frames_rx[k] == 0, k
    assert rec.frames_rx["total"] == 6 * (n + 1) + rec.frames_rx["heartbeat"]   # the nodes' 5 Hz
    # the plant's side: every SYNC stepped once (but the first), no setpoint lost (its thread
    # may still be handling the shutdown frames on a loaded host: wait for them, not for time)
    wait_for(lambda: plant.snapshot_stats()["rpdo_per_drive"] == [n + 2] * 3)
    st = plant.snapshot_stats()
    assert st["sync"] == n + 1 and st["steps"] == n and st["k"] == n
    assert st["rpdo_per_drive"] == [n + 2] * 3          # the opening frame, n setpoints, the shutdown
    assert st["missed_setpoints"] == [0, 0, 0]
    assert st["bad_frames"] == st["faults"] == 0
    assert st["states"] == ["READY_TO_SWITCH_ON"] * 3   # shut down at the end
    # hook saw every hot-path frame (and the SDO traffic of enable/disable)
    assert seen["tx"] >= rec.frames_tx["total"] and seen["rx"] >= rec.frames_rx["total"]
    # ground truth: one record per SYNC, the first is x0 itself
    gt = truth.take()
    assert gt["x"].shape == (n + 1, 6) and list(gt["k"][:3]) == [0, 1, 2]
    np.testing.assert_allclose(gt["x"][0], X0)
    assert np.array_equal(gt["counter"], [codec.sync_counter(j) for j in range(n + 1)])
    # the torques the plant applied are the ones sent (ideal timing: u_j acts in j -> j+1)
    np.testing.assert_allclose(gt["tau"][1:], rec.u, atol=1e-12)
    # measurement = 12-bit quantised truth
    assert np.max(np.abs(rec.x[:, :3] - gt["x"][:, :3])) <= codec.COUNT / 2 + 1e-9
    # the PD loop settles on the step
    t_settle = settled(rec.x[:, :3], policy.q1, period=T)
    assert t_settle is not None and t_settle < 3.0
    assert np.all(np.abs(rec.u) <= TORQUE_LIMIT)
    assert np.all(rec.compute[:n] >= 0) and not rec.miss.any()


def test_lockstep_is_deterministic(wire):
    plant, ctl, _ = wire
    policy = PDStep(T, t_step=0.1)
    a = ctl.run(policy, 500, x0_hint=X0)
    ctl.reset_plant(X0)
    b = ctl.run(policy, 500, x0_hint=X0)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)


def test_ideal_sensing_passes_the_fmu_state(wire):
    plant, _, bus = wire
    truth = TruthRecorder(plant)
    with ControllerNode(bus, sensing="ideal") as ctl:
        ctl.connect()
        ctl.reset_plant(X0)
        truth.take()
        rec = ctl.run(PDStep(T, t_step=0.1), 300, x0_hint=X0)
        ctl.configure_bench(truth_stream=False)
    assert rec.ok and rec.frames_rx["truth"] == 3 * 301
    gt = truth.take()["x"]
    np.testing.assert_array_equal(rec.x, gt.astype(np.float32).astype(float))
    assert np.array_equal(rec.truth_x, rec.x)


@pytest.mark.parametrize("timing", ["ideal", "delayed"])
def test_setpoint_timing_against_the_fmu_alone(wire, timing):
    from fmus.runtime import ArmFMU

    plant, ctl, _ = wire
    ctl.configure_bench(setpoint_timing=timing)
    ctl.reset_plant(X0)
    rng = np.random.default_rng(1)
    u = rng.uniform(-0.15, 0.15, size=(50, 3))
    truth = TruthRecorder(plant)
    rec = ctl.run(lambda j, x: u[j], 50, x0_hint=X0)
    gt = truth.take()["x"]
    sent = rec.u
    ref = ArmFMU(step=T)
    try:
        x = [ref.reset(X0)]
        for j in range(50):
            if timing == "ideal":
                tau = sent[j]                              # x_j+1 = F(x_j, u_j)
            else:
                tau = sent[j - 1] if j >= 1 else np.zeros(3)   # x_j+1 = F(x_j, u_j-1)
            x.append(ref.step(tau))
    finally:
        ref.close()
    np.testing.assert_allclose(gt, np.array(x), rtol=0, atol=1e-12)


def test_reset_to_a_given_x0_over_sdo(wire):
    plant, ctl, _ = wire
    x0 = [0.3, -0.2, 0.1, 0.0, 0.0, 0.0]
    ctl.reset_plant(x0)
    truth = TruthRecorder(plant)
    rec = ctl.run(zero_policy, 5, x0_hint=x0)
    np.testing.assert_allclose(truth.take()["x"][0], x0)
    np.testing.assert_allclose(rec.x[0, :3], x0[:3], atol=codec.COUNT / 2)
    assert ctl.sdo_read(codec.BENCH_NODE, 0x2005, fmt="<I") == 5
    assert plant.stats["resets"] >= 2


def test_policy_torque_outside_the_box_is_clamped_never_sent(wire):
    plant, ctl, _ = wire
    truth = TruthRecorder(plant)
    rec = ctl.run(lambda j, x: np.array([5.0, -0.3, 0.1]), 3, x0_hint=X0)
    assert rec.ok
    assert rec.clamped[:, :2].all() and not rec.clamped[:, 2].any()
    np.testing.assert_allclose(rec.u[0], [TORQUE_LIMIT, -TORQUE_LIMIT, 0.1])
    np.testing.assert_allclose(truth.take()["tau"][1], [TORQUE_LIMIT, -TORQUE_LIMIT, 0.1])


def _states(plant):
    return [d.sm.state for d in plant.drives]


@pytest.mark.parametrize("bad", ["raise", "nan", "shape"])
def test_policy_failure_makes_the_drives_safe_and_is_recorded(wire, bad):
    plant, ctl, _ = wire

    def policy(j, x):
        if j < 10:
            return np.zeros(3)
        if bad == "raise":
            raise ValueError("boom")
        return np.array([np.nan, 0, 0]) if bad == "nan" else np.zeros(2)

    rec = ctl.run(policy, 100, x0_hint=X0)
    assert rec.aborted and rec.steps_done == 10
    assert {"raise": "policy raised ValueError: boom", "nan": "non-finite",
            "shape": "expected 3 torques"}[bad] in rec.abort_reason
    if bad == "raise":
        assert isinstance(rec.exception, ValueError)
    assert _states(plant) == [State.SWITCH_ON_DISABLED] * 3
    assert plant.stats["sync"] == 11
    # the next run starts cleanly
    ctl.reset_plant(X0)
    assert ctl.run(zero_policy, 5, x0_hint=X0).ok


def test_ctrl_c_disables_the_drives_and_propagates(wire):
    plant, ctl, _ = wire

    def policy(j, x):
        if j == 3:
            raise KeyboardInterrupt
        return np.full(3, 0.05)

    with pytest.raises(KeyboardInterrupt):
        ctl.run(policy, 100, x0_hint=X0)
    assert _states(plant) == [State.SWITCH_ON_DISABLED] * 3
    assert all(d.applied == 0 and d.latched == 0 for d in plant.drives)


@pytest.mark.parametrize("fault,reason", [
    ({"cof": True}, "encoder 2 reading invalid (status 0x30)"),
    ({"ocf": False}, "encoder 2 reading invalid (status 0x00)"),
    ({"lin": True}, "encoder 2 reading invalid (status 0x28)"),
    ({"corrupt_parity": True}, "encoder 2 reading invalid (status 0x60)"),
    ({"send": False}, "encoder 2 reading lost"),
    ({"counter": 99}, "encoder 2 reading lost"),
])
def test_bad_encoder_reading_is_never_used(wire, fault, reason):
    plant, ctl, _ = wire

    def hook(k, s):
        if k == 20 and s.joint == 1:
            for name, v in fault.items():
                setattr(s, name, v)
        return s

    plant.encoders.hook = hook
    rec = ctl.run(lambda j, x: np.full(3, 0.01), 100, x0_hint=X0)
    assert rec.aborted and rec.abort_reason.startswith(f"SYNC 20: {reason}"), rec.abort_reason
    assert np.isnan(rec.x[20]).all() and rec.measured[19] and not rec.measured[20]
    assert rec.steps_done == 20
    assert _states(plant) == [State.SWITCH_ON_DISABLED] * 3
    if "counter" in fault:
        assert rec.frames_rx["stale"] == 1


def test_tolerated_lost_reading_is_predicted_over(wire):
    plant, _, bus = wire
    plant.encoders.hook = lambda k, s: None if (k == 20 and s.joint == 0) else s
    with ControllerNode(bus, max_bad_readings=1) as ctl:
        ctl.connect()
        ctl.reset_plant(X0)
        rec = ctl.run(lambda j, x: np.full(3, 0.01), 50, x0_hint=X0)
    assert rec.ok and rec.frames_rx["lost_readings"] == 1
    assert np.isnan(rec.q_meas[20, 0]) and np.isfinite(rec.x[20]).all()


def test_frames_with_bad_length_are_counted_and_ignored(wire):
    plant, ctl, _ = wire
    real = plant.port.send_many

    def send_many(frames):   # the plant also emits a malformed encoder frame each SYNC
        real([(codec.ENCODER_IDS[0], b"\x01\x02\x03")] + list(frames))

    plant.port.send_many = send_many
    rec = ctl.run(zero_policy, 20, x0_hint=X0)
    assert rec.ok and rec.frames_rx["bad_length"] == 21
    assert rec.frames_rx["encoder"] == 63


def test_plant_counts_bad_rpdo_and_never_uses_it(wire, virtual_bus):
    from can_bridge.wire.bus import open_bus
    from can_bridge.wire.ports import make_port

    plant, ctl, _ = wire
    rogue = open_bus(virtual_bus)
    try:
        make_port(rogue).send(codec.DRIVE_RPDO_IDS[0], b"\x0f\x00")
        assert wait_for(lambda: plant.stats["bad_frames"] == 1)
    finally:
        rogue.shutdown()
    assert plant.stats["rpdo"] == 0


def test_rpdo_timeout_faults_with_emcy(wire, virtual_bus):
    from can_bridge.wire.bus import open_bus
    from can_bridge.wire.ports import make_port

    plant, ctl, _ = wire
    ctl.enable()
    rogue = open_bus(virtual_bus)
    try:
        port = make_port(rogue)
        port.send(codec.DRIVE_RPDO_IDS[0], codec.encode_rpdo(0x0F, 0))   # arms the watchdog
        for j in range(12):                                              # then SYNC only
            port.send(codec.SYNC_ID, codec.encode_sync(codec.sync_counter(j)))
        assert wait_for(lambda: plant.drives[0].sm.state == State.FAULT)
        assert wait_for(lambda: any(e[1] == codec.EMCY_RPDO_TIMEOUT for e in ctl.emcy))
    finally:
        rogue.shutdown()
    assert plant.drives[0].sm.fault_code == codec.EMCY_RPDO_TIMEOUT
    assert plant.drives[0].missed == 10
    assert [d.sm.state for d in plant.drives[1:]] == [State.OPERATION_ENABLED] * 2
    # a run with a faulted drive: fault reset on enable, then it works again
    ctl.reset_plant(X0)
    assert ctl.run(zero_policy, 5, x0_hint=X0).ok


def test_sync_timeout_faults_with_emcy(virtual_bus):
    plant = PlantNode(virtual_bus, x0=X0, sync_timeout=0.1).start()
    try:
        with ControllerNode(virtual_bus) as ctl:
            ctl.connect()
            rec = ctl.run(zero_policy, 3, x0_hint=X0)     # SYNCs seen, then disabled: no fault
            assert rec.ok
            time.sleep(0.3)
            assert plant.stats["faults"] == 0
            # a pause longer than the timeout between trials is no fault either
            assert ctl.run(zero_policy, 3, x0_hint=X0).ok and plant.stats["faults"] == 0
            time.sleep(0.3)
            assert plant.stats["faults"] == 0
            ctl.enable()
            ctl.port.send(codec.SYNC_ID, codec.encode_sync(1))   # arms the SYNC watchdog
            assert wait_for(lambda: all(d.sm.state == State.FAULT for d in plant.drives))
            assert wait_for(lambda: sum(e[1] == codec.EMCY_SYNC_TIMEOUT for e in ctl.emcy) == 3)
    finally:
        plant.close()


def test_drive_fault_during_a_run_aborts_it(wire):
    plant, ctl, _ = wire

    def policy(j, x):
        if j == 5:
            plant.inject_fault(2)
        return np.zeros(3)

    rec = ctl.run(policy, 50, x0_hint=X0)
    assert rec.aborted and rec.abort_reason.startswith("SYNC 6: drive 2 in Fault")
    assert any(e[0] == 2 and e[1] == codec.EMCY_INJECTED for e in rec.emcy)


def test_nmt_reset_node_reboots_a_drive(wire):
    plant, ctl, _ = wire
    ctl.enable()
    boot = []
    ctl.nodes[2].nmt.add_heartbeat_callback(lambda st: boot.append(st))
    ctl.network.send_message(codec.NMT_ID, codec.encode_nmt(codec.NMT_RESET_NODE, 2))
    assert wait_for(lambda: 0 in boot)               # boot-up message
    d = plant.drives[1]
    # the boot-up message may reach us before the plant's thread has finished its reset
    assert wait_for(lambda: plant.nmt_state[2] == codec.NMT_PREOP)
    assert d.sm.state == State.SWITCH_ON_DISABLED and d.sm.mode == 0
    with pytest.raises(DriveError):
        ctl.run(zero_policy, 5, x0_hint=X0)        # no mode 10, not operational -> refused
    ctl.connect()                                   # brings it back
    assert ctl.run(zero_policy, 5, x0_hint=X0).ok


def test_mode_other_than_cst_is_refused(wire):
    import struct

    _, ctl, _ = wire
    with pytest.raises(DriveError, match="refused"):
        ctl.sdo_write(1, 0x6060, struct.pack("<b", 8))


def test_connect_without_a_plant_is_a_clear_error(virtual_bus):
    with ControllerNode(virtual_bus) as ctl:
        with pytest.raises(DriveError, match="did not answer within"):
            ctl.connect(timeout=0.3)
        with pytest.raises(UserError, match="connect"):
            ctl.reset_plant()


def test_period_mismatch_is_refused(virtual_bus):
    plant = PlantNode(virtual_bus, period=2e-3).start()
    try:
        with ControllerNode(virtual_bus, period=1e-3) as ctl:
            with pytest.raises(DriveError, match="steps 0.002 s per SYNC"):
                ctl.connect()
    finally:
        plant.close()


def test_realtime_on_the_virtual_bus(wire):
    """Real time runs and counts right; a loaded host may miss deadlines (not judged here:
    tests/can_bridge/test_answer_order.py injects the lateness it judges)."""
    plant, ctl, _ = wire
    ctl.max_missed = 10 ** 6
    plant.rpdo_timeout = plant.sync_loss_cycles = 10 ** 6
    rec = ctl.run(PDStep(T, t_step=0.05), 200, x0_hint=X0, timing="realtime")
    assert not rec.aborted, rec.abort_reason
    assert rec.frames_tx["sync"] == 201
    st = plant.snapshot_stats()
    assert st["sync"] == 201
    assert st["rpdo"] == rec.frames_tx["rpdo"] + 3        # every setpoint sent arrived
    assert np.isfinite(rec.period_error).all()


def test_bad_arguments_are_user_errors(virtual_bus):
    with pytest.raises(UserError):
        ControllerNode(virtual_bus, timing="sometimes")
    with pytest.raises(UserError):
        ControllerNode(virtual_bus, estimator="psychic")
    with pytest.raises(UserError):
        PlantNode(virtual_bus, setpoint_timing="early")


def test_cli_loop_virtual(capsys):
    from harness.cli import main

    assert main(["loop", "--bus", "virtual:cli-test", "--duration", "2.5"]) == 0
    out = capsys.readouterr().out
    assert "settled to 0.02 rad at" in out and "'sync': 2501" in out


def test_cli_errors_are_one_line(capsys):
    from harness.cli import main

    assert main(["loop", "--bus", "flux:0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hil: error: bus spec 'flux:0'") and "\n" not in err
    assert main(["plant", "--bus", "socketcan:nosuchcan9"]) == 2
    assert "cannot open" in capsys.readouterr().err
    assert main(["loop", "--bus", "virtual", "--no-plant"]) == 2
