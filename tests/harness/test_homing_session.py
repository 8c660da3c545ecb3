"""Every trial starts at x0, checked (harness.homing): a stand-in that does not reset, like a
robot, gets the arm homed before every trial; an arm that cannot be moved aborts homing
within its timeout with the drives safe; a start the reset did not give is refused. Judged
on the log (each trial's first measured state, the events, the frames) and the stand-in."""
from __future__ import annotations

import numpy as np
import pytest

from can_bridge.wire import codec
from can_bridge.wire.settings import TimingSetting, WireSettings
from controller.homing import COUNT
from harness.log.analyze import open_log
from harness.config import Config
from harness.session import Session
from plants.errors import UserError
from plants.params import X0

T = 0.5
TRIALS = 4


def quiet(*_):
    pass


def session(tmp_path, name, bus, **sections):
    base = {"task": {"T": T}, "method": {"max_trials": TRIALS},
            "output": {"dir": str(tmp_path), "name": name}, "wire": {"bus": bus}}
    for k, v in sections.items():
        base[k] = {**base.get(k, {}), **v}
    return Session(Config().with_overrides(**base), out=quiet)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same session against a stand-in that resets and one that does not."""
    tmp = tmp_path_factory.mktemp("homing")
    out = {}
    for k, reset in enumerate((True, False)):
        s = session(tmp, f"reset-{reset}", f"virtual:homing-{k}", plant={"reset": reset})
        res = s.run()
        out[reset] = (res, open_log(res.path))
    return out


def test_without_a_reset_every_trial_is_homed_and_starts_at_x0(pair):
    res, log = pair[False]
    assert len(res.outcomes) == TRIALS
    events = [e for _, e in log.topic("/session/event") if e["kind"] == "homing"]
    assert [int(e["text"].split(":")[0].split()[1]) for e in events] == list(range(TRIALS))
    for t in log.trials():
        x0 = t["steps"]["x"][0]
        assert np.all(np.abs(x0[:3] - np.asarray(X0[:3])) <= 3 * COUNT + 1e-12), t["trial"]
        # the homing run's frames are in the log with the trial's, and the summary counts them
        assert t["summary"]["homing"]["frames_tx"]["sync"] >= 1
    # the truth agrees: the FMU was where the encoders said (it was never reset)
    for k, rows in log.truth.items():
        q = np.asarray(rows["q"][rows["j"] == 0][0], float)
        assert np.all(np.abs(q - np.asarray(X0[:3])) <= 3.5 * COUNT), k


def test_homed_starts_cost_what_reset_starts_cost(pair):
    homed = [o.cost for o in pair[False][0].outcomes]
    reset = [o.cost for o in pair[True][0].outcomes]
    np.testing.assert_allclose(homed, reset, rtol=0.05)
    assert [e for _, e in pair[True][1].topic("/session/event") if e["kind"] == "homing"] == []


def test_an_arm_that_cannot_be_moved_aborts_homing_within_its_timeout(tmp_path):
    """Drive 2 makes no torque after trial 1's own steps (a motor that cannot move its
    joint; the joint, displaced by trial 1, stays where friction holds it): the homing
    before trial 2 times out, names joint 2, and leaves the drives disabled."""
    s = session(tmp_path, "held", "virtual:homing-held", plant={"reset": False},
                homing={"timeout_s": 2.0})
    s.config = s.config.with_faults(f"gain:drive2,gain=0,trials=1,steps={int(T * 1000) + 1}-")
    with pytest.raises(UserError) as err:
        s.run()
    msg = str(err.value)
    assert "trial 2: homing: joint 2 still" in msg and "after 2 s" in msg, msg
    log = open_log(tmp_path / "held.mcap")
    assert [t["trial"] for t in log.trials() if t["summary"] and not t["summary"]["aborted"]] == [0, 1]
    # the drives were disabled (controlword 0 "disable voltage" over RPDO1) after the timeout
    disabled = [m for _, m in _frames(log) if m["dir"] == "tx" and m["id"] in codec.DRIVE_RPDO_IDS
                and bytes(m["data"])[:2] == b"\x00\x00"]
    assert len(disabled) >= 3


def _frames(log):
    from harness.log.channels import frame_dicts
    return frame_dicts(log.frames())


def test_a_start_the_reset_did_not_give_is_refused(tmp_path):
    """A bias of 10 counts on encoder 1 at SYNC 0 of trial 1: the start is refused before
    any torque, and the trial is never learning data."""
    s = session(tmp_path, "refused", "virtual:homing-refused")
    s.config = s.config.with_faults("bias:encoder1,counts=10,trials=1,steps=0")
    with pytest.raises(UserError, match=r"trial 1: SYNC 0: the arm is not at x0: joint 1 is "
                                        r"0.0153 rad \(10 counts\) from q0"):
        s.run()
    log = open_log(tmp_path / "refused.mcap")
    t1 = [t for t in log.trials() if t["trial"] == 1][0]
    assert t1["summary"]["aborted"] and not t1["summary"]["accepted"]
    assert t1["summary"]["steps"] == 0          # no setpoint was computed


def test_timing_is_real_time_for_a_device_the_harness_did_not_start():
    assert WireSettings().effective_timing == "lockstep"
    assert WireSettings(start_plant=False).effective_timing == "realtime"
    assert WireSettings(start_plant=False, timing="lockstep").effective_timing == "lockstep"
    assert WireSettings(start_plant=False, timing="lockstep").warning().startswith(
        "timing = lockstep with a device the harness did not start")
    assert WireSettings(start_plant=False).warning() == ""
    assert WireSettings(timing="lockstep").warning() == ""
    assert TimingSetting("auto") is TimingSetting.AUTO


def test_explicit_lockstep_on_a_robot_warns_in_one_line(capsys):
    from harness.cli import main
    rc = main(["run", "--bus", "socketcan:nonexistent0", "--no-plant", "--timing", "lockstep",
               "--trials", "1"])
    err = capsys.readouterr().err
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines[0].startswith("hil: warning: timing = lockstep with a device the harness did not start")
    assert len(lines) == 2 and lines[1].startswith("hil: error:")


@pytest.mark.vcan
def test_homing_over_vcan_with_a_plant_that_does_not_reset(tmp_path, vcan_channel):
    """The stand-in as its own process, refusing resets: every trial homed, started at x0."""
    s = session(tmp_path, "vcan-homing", f"socketcan:{vcan_channel}", plant={"reset": False},
                task={"T": 0.3}, method={"max_trials": 3})
    res = s.run()
    log = open_log(res.path)
    assert len(res.outcomes) == 3
    assert len([e for _, e in log.topic("/session/event") if e["kind"] == "homing"]) == 3
    for t in log.trials():
        x0 = t["steps"]["x"][0]
        assert np.all(np.abs(x0[:3] - np.asarray(X0[:3])) <= 3 * COUNT + 1e-12), t["trial"]


# ---- starts that are not exactly x0 (plant.start_error) -------------------------------------

def _starts(log):
    """Per trial: the FMU's true state at SYNC 0 and the controller's measured one."""
    truth = {m["trial"]: np.r_[m["q"], m["qd"]] for _, m in log.topic("/plant/truth") if m["j"] == 0}
    steps = log.steps
    return {t: (truth[t], steps[t]["x"][0], steps[t]["dx"][0]) for t in sorted(truth)}


@pytest.fixture(scope="module")
def moved(tmp_path_factory):
    """Bench resets that land up to 2 counts and 0.02 rad/s off, as homing leaves a robot."""
    tmp = tmp_path_factory.mktemp("start")
    out = {}
    for name in ("a", "b"):
        s = session(tmp, name, f"virtual:start-{name}", plant={"start_error": 2, "start_velocity": 0.02},
                    wire={"sensing": "encoders"})
        res = s.run()
        out[name] = (res, open_log(res.path))
    return out


def test_a_start_error_moves_every_trials_true_start_within_its_bounds_the_same_for_a_seed(moved):
    (res, log), (_, log_b) = moved["a"], moved["b"]
    starts = _starts(log)
    assert len(starts) == TRIALS
    q0 = np.asarray(X0[:3])
    truths = np.array([t for t, _, _ in starts.values()])
    assert np.all(np.abs(truths[:, :3] - q0) <= 2 * COUNT * (1 + 1e-12))
    assert np.all(np.abs(truths[:, 3:]) <= 0.02)
    assert np.all(np.abs(truths[:, :3] - q0).max(axis=1) > 0.1 * COUNT)      # off x0, every trial
    assert len({tuple(t) for t in truths}) == TRIALS                          # a new draw per reset
    assert np.array_equal(truths, np.array([t for t, _, _ in _starts(log_b).values()]))   # the seed's


def test_each_trial_is_controlled_from_its_measured_start_not_from_x0(moved):
    """The policy's dx at SYNC 0 is the measured start against the reference's measured start
    (the sweep ran along that trajectory): not x0, and not the true state."""
    res, log = moved["a"]
    starts = _starts(log)
    for t, (truth, measured, _) in starts.items():   # the encoders' reading of the true start
        assert np.all(np.abs(measured[:3] - truth[:3]) <= 0.5 * COUNT + 1e-12), t
    ref = 0
    for out in res.outcomes[1:]:
        t = out.trial
        _, measured, dx = starts[t]
        assert np.allclose(dx, measured - starts[ref][1], atol=1e-12), t
        assert not np.allclose(dx, 0.0)
        if out.accepted:
            ref = t


def test_a_start_error_the_start_check_would_refuse_is_a_config_error():
    from harness.config import ConfigError
    with pytest.raises(ConfigError, match=r"^config plant\.start_error: expected at most homing\.tolerance_counts "
                                          r"- 0\.5 = 2\.5 counts .* got 3$"):
        Config().with_overrides(plant={"start_error": 3})
    Config().with_overrides(plant={"start_error": 3}, homing={"tolerance_counts": 4})
    with pytest.raises(ConfigError, match=r"^config plant\.start_velocity: expected at most homing\.velocity_tolerance"):
        Config().with_overrides(plant={"start_velocity": 1.0})
