"""Homing (controller.homing) in closed loop, against independent truth.

The plant is ArmModel(TRUE).step at dt = 1 ms (friction, cables and masses the NOMINAL
model the policy uses does not know); the policy sees what the wire gives it: 12-bit
encoder counts, unwrapped, and the alpha-beta velocity estimate (can_bridge.master.estimator at
the wire's default 40 Hz). The loop is the SYNC loop's order: measure, done?, policy,
step. Every claim is checked on the TRUE state, never on what the policy measured.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pytest

from can_bridge.wire.codec import COUNT as WIRE_COUNT, angle_to_counts
from can_bridge.master.estimator import AlphaBeta, Unwrapper
from controller.homing import (COUNT, FEEDFORWARD_SHARE, MIN_DURATION_S, PEAK_ACCEL, PEAK_SPEED,
                               HomingError, HomingMode, HomingPolicy, HomingSettings, MinJerk,
                               ScalarInverseDynamics, homing_failure_message, min_jerk_duration)
from plants.arm import ArmModel
from plants.fields import SettingError
from plants.params import NOMINAL, Q0, TORQUE_LIMIT, TRUE

DT = 1e-3
PLANT = ArmModel(TRUE)
NOMINAL_MODEL = ArmModel(NOMINAL)
LEARNED_MODEL = ArmModel(TRUE)        # a learned model that got everything right
Q0A = np.array(Q0)
DEFAULTS = HomingSettings()
TOL = DEFAULTS.tolerance_counts * COUNT


class Sensors:
    """The wire's measurement: counts mod 4096, unwrapped, alpha-beta velocity (40 Hz)."""

    def __init__(self, q_start):
        self.unwrap = Unwrapper(3)
        self.unwrap.reset(list(q_start))
        self.est = AlphaBeta(DT, 40.0)

    def __call__(self, x):
        out = [self.est.update(i, self.unwrap.update(i, angle_to_counts(float(x[i])))) for i in range(3)]
        return np.array([o[0] for o in out] + [o[1] for o in out])


@dataclass
class Run:
    policy: HomingPolicy
    X: np.ndarray          # true states, one per step (X[k] is the state measured at step k)
    U: np.ndarray          # torques commanded, one per step
    done_at: int | None    # the step at which done() returned True (None: never)
    t_call: np.ndarray     # wall time of each policy() call, s


def home(model, x_true, settings=DEFAULTS, coast=30, stuck_joint=None, u_max=TORQUE_LIMIT):
    """Coast `coast` steps with the drives off (as after a trial: the estimator learns the
    velocity), then home from what is measured, until done() or n_max steps."""
    x = np.array(x_true, float)
    sensors = Sensors(x[:3])
    for _ in range(coast):
        sensors(x)
        x = PLANT.step(x, np.zeros(3), DT)
    held = x[stuck_joint] if stuck_joint is not None else None
    xm = sensors(x)
    policy = HomingPolicy(model, xm, Q0, settings, DT, u_max)
    X, U, t_call, done_at = [], [], [], None
    for j in range(policy.n_max):
        if j:
            xm = sensors(x)
        X.append(x)
        if policy.done(j, xm):
            done_at = j
            break
        t0 = time.perf_counter()
        u = policy(j, xm)
        t_call.append(time.perf_counter() - t0)
        U.append(u)
        x = PLANT.step(x, u, DT)
        if stuck_joint is not None:        # a joint that is held: its angle fixed, at rest
            x[stuck_joint], x[3 + stuck_joint] = held, 0.0
    return Run(policy, np.array(X), np.array(U).reshape(-1, 3), done_at, np.array(t_call))


def x_at(dq, qd=(0.0, 0.0, 0.0)):
    return np.array([*(Q0A + np.asarray(dq, float)), *qd])


STARTS = {
    "joint 3 off by 0.8 rad": x_at([0.0, 0.0, 0.8]),
    "moving": x_at([0.3, -0.4, 0.5], [0.5, -0.8, 1.0]),
    "at q0": x_at([0.0, 0.0, 0.0]),
}


@pytest.fixture(scope="module")
def runs():
    return {name: home(NOMINAL_MODEL, x0) for name, x0 in STARTS.items()}


def true_error_counts(x):
    return np.abs(x[:3] - Q0A) / WIRE_COUNT


# ---- (a) homing from several starts -----------------------------------------------------------

@pytest.mark.parametrize("name", list(STARTS))
def test_homes_from_several_starts_and_reports_done(runs, name):
    r = runs[name]
    p = r.policy
    assert r.done_at is not None, homing_failure_message(p)
    assert r.done_at < p.n_max
    assert p.settled and p.status().settled
    x_end = r.X[-1]
    # the truth: within tolerance of q0 and at rest ...
    assert np.all(np.abs(x_end[:3] - Q0A) <= TOL), true_error_counts(x_end)
    assert np.all(np.abs(x_end[3:]) <= DEFAULTS.velocity_tolerance), x_end[3:]
    # ... and it has been, for settle_s (the true state of every one of those steps)
    tail = r.X[-p.n_settle:]
    assert np.all(np.abs(tail[:, :3] - Q0A) <= TOL + 0.5 * WIRE_COUNT)
    assert r.done_at * DT >= p.T + DEFAULTS.settle_s - 1e-9
    print(f"\nhoming {name!r}: planned {p.T:.3f} s, done after {r.done_at * DT:.3f} s, "
          f"true error {np.round(true_error_counts(x_end), 2)} counts, max |u| {p.max_abs_u:.3f} N m")


def test_a_start_at_q0_only_settles(runs):
    r = runs["at q0"]
    assert r.policy.T == 0.0
    assert r.done_at == r.policy.n_settle       # the first settle_s of steps, nothing more
    assert np.abs(r.U).max() < 0.01 * TORQUE_LIMIT


def test_status_and_log_event(runs):
    st = runs["joint 3 off by 0.8 rad"].policy.status()
    d = st.as_dict()
    assert d["settled"] is True and d["reference_done"] is True
    assert st.max_error_counts <= DEFAULTS.tolerance_counts
    assert 0 < st.max_abs_u <= TORQUE_LIMIT
    assert st.steps == runs["joint 3 off by 0.8 rad"].U.shape[0]
    assert "settled" in homing_failure_message(runs["joint 3 off by 0.8 rad"].policy)


# ---- (b) the torque box -------------------------------------------------------------------------

def test_torques_never_leave_the_box(runs):
    for name, r in runs.items():
        assert np.all(np.isfinite(r.U))
        assert np.abs(r.U).max() <= TORQUE_LIMIT, name


def test_a_small_box_saturates_keeps_the_direction_and_still_homes():
    u_max = 0.06
    r = home(NOMINAL_MODEL, STARTS["moving"], u_max=u_max)
    assert np.abs(r.U).max() <= u_max
    assert r.policy.saturated_steps > 0
    assert r.done_at is not None, homing_failure_message(r.policy)
    assert np.all(np.abs(r.X[-1, :3] - Q0A) <= TOL)


def test_saturation_scales_the_commanded_acceleration():
    s = HomingSettings(coulomb_min=(0.0, 0.0, 0.0))       # no bias torques: u = s M a
    x0 = x_at([0.2, -0.1, 0.3])
    p = HomingPolicy(NOMINAL_MODEL, x0, Q0, s, DT)
    x = x0.copy()
    x[:3] += [0.3, -0.2, 0.1]                              # far from the reference, at rest
    u = p(0, x)
    a = np.asarray(s.kp) * (x0[:3] - x[:3])                # the reference is still at x0
    u_free = NOMINAL_MODEL.mass_matrix(x[:3]) @ a
    assert np.abs(u_free).max() > TORQUE_LIMIT
    assert np.isclose(np.abs(u).max(), TORQUE_LIMIT)
    np.testing.assert_allclose(u, u_free * (TORQUE_LIMIT / np.abs(u_free).max()), rtol=1e-9)
    assert p.saturated_steps == 1


# ---- (c) the reference ----------------------------------------------------------------------------

def test_the_reference_is_minimum_jerk():
    qs, T = Q0A + [0.2, -0.5, 0.8], 1.3
    h = Q0A - qs
    ref = MinJerk(qs, Q0A, T)
    t = np.linspace(0, T, 2601)
    q, qd, qdd = ref(t)
    tau = (t / T)[:, None]
    np.testing.assert_allclose(q, qs + h * (10 * tau**3 - 15 * tau**4 + 6 * tau**5), atol=1e-12)
    for k, (a, b, c) in enumerate([(qs, 0, 0), (Q0A, 0, 0)]):
        i = 0 if k == 0 else -1
        np.testing.assert_allclose(q[i], a, atol=1e-12)
        np.testing.assert_allclose(qd[i], b, atol=1e-12)
        np.testing.assert_allclose(qdd[i], c, atol=1e-12)
    # peak speed 1.875 h / T at T/2, peak acceleration 10/sqrt(3) h / T^2 at T/2 -+ T sqrt(3)/6
    np.testing.assert_allclose(np.abs(qd).max(0), 1.875 * np.abs(h) / T, rtol=1e-9)
    np.testing.assert_allclose(qd[1300], 1.875 * h / T, rtol=1e-12)
    np.testing.assert_allclose(np.abs(qdd).max(0), 10 / math.sqrt(3) * np.abs(h) / T**2, rtol=1e-5)
    assert PEAK_ACCEL == pytest.approx(10 / math.sqrt(3)) and PEAK_SPEED == 1.875
    # the derivatives are the derivatives
    np.testing.assert_allclose(np.gradient(q, t, axis=0)[1:-1], qd[1:-1], atol=2e-6)
    np.testing.assert_allclose(np.gradient(qd, t, axis=0)[1:-1], qdd[1:-1], atol=2e-5)
    # the per-step path gives the same numbers; the goal, at rest, after T
    for tk in (0.0, 0.37, 0.65, 1.2999):
        for a, b in zip(ref.scalar(tk), ref(tk)):
            np.testing.assert_allclose(a, b, atol=1e-12)
    assert ref.scalar(T + 1.0) == (Q0A.tolist(), [0.0] * 3, [0.0] * 3)


def test_a_start_velocity_is_braked_within_its_own_time():
    qs, v0, T, Tb = Q0A + [0.1, 0.2, -0.3], np.array([0.4, -0.2, 0.9]), 2.0, 0.8
    ref = MinJerk(qs, Q0A, T, v0, brake_s=Tb)
    for t, (q, qd, qdd) in ((0.0, (qs, v0, 0)), (T, (Q0A, 0, 0)), (T + 1, (Q0A, 0, 0))):
        a, b, c = ref(t)
        np.testing.assert_allclose(a, q, atol=1e-12)
        np.testing.assert_allclose(b, qd, atol=1e-12)
        np.testing.assert_allclose(c, qdd, atol=1e-12)
    # twice continuously differentiable where the braking ends; the braking alone stops at
    # q_start + v0 T_b / 2, with a peak deceleration of 1.5 v0 / T_b
    for a, b in zip(ref(Tb - 1e-9), ref(Tb + 1e-9)):
        np.testing.assert_allclose(a, b, atol=1e-7)
    brake = MinJerk(qs, qs + 0.5 * v0 * Tb, Tb, v0, brake_s=Tb)
    np.testing.assert_allclose(brake.h, 0.0, atol=1e-15)
    _, _, qdd = brake(np.linspace(0, Tb, 801))
    np.testing.assert_allclose(np.abs(qdd).max(0), 1.5 * np.abs(v0) / Tb, rtol=1e-9)
    for tk in (0.0, 0.3, 0.79, 1.5):
        for a, b in zip(ref.scalar(tk), ref(tk)):
            np.testing.assert_allclose(a, b, atol=1e-12)
    with pytest.raises(ValueError):
        MinJerk(qs, Q0A, T, v0)                    # a start velocity needs a braking time


def test_the_homing_reference_starts_from_the_measured_state(runs):
    p = runs["moving"].policy
    q, qd, qdd = p.reference(0.0)
    np.testing.assert_allclose(q, p.x_start[:3], atol=1e-12)
    np.testing.assert_allclose(qd, p.x_start[3:], atol=1e-15)
    assert 0 < p.reference.T_b <= p.T
    np.testing.assert_allclose(qdd, 0.0, atol=1e-15)


def test_the_duration_from_distance_and_speed():
    assert min_jerk_duration(0.0, 1.0) == 0.0
    assert min_jerk_duration(0.8, 1.0) == pytest.approx(1.5)
    assert min_jerk_duration(0.01, 1.0) == MIN_DURATION_S
    # the policy: 0.8 rad on joint 3 is limited by the speed: peak speed = speed
    p = HomingPolicy(NOMINAL_MODEL, STARTS["joint 3 off by 0.8 rad"], Q0, DEFAULTS, DT)
    assert p.T == pytest.approx(1.875 * 0.8 / DEFAULTS.speed)
    _, qd, _ = p.reference(np.linspace(0, p.T, 1001))
    assert np.abs(qd).max() == pytest.approx(DEFAULTS.speed, rel=1e-6)
    # a small move: the minimum duration; already there: none
    assert HomingPolicy(NOMINAL_MODEL, x_at([0, 0.02, 0]), Q0, DEFAULTS, DT).T == MIN_DURATION_S
    assert HomingPolicy(NOMINAL_MODEL, x_at([0, 2 * COUNT, 0]), Q0, DEFAULTS, DT).T == 0.0
    # a heavy joint-1 move of the stretched arm: stretched until the feedforward fits
    p1 = HomingPolicy(NOMINAL_MODEL, x_at([1.2, 0, 0]), Q0, DEFAULTS, DT)
    assert p1.T > 1.875 * 1.2 / DEFAULTS.speed
    q, qd, qdd = p1.reference(np.linspace(0, p1.T, 501))
    u_ff = NOMINAL_MODEL.inverse_dynamics(np.concatenate([q, qd], -1), qdd)
    assert np.abs(u_ff).max() <= FEEDFORWARD_SHARE * TORQUE_LIMIT


def test_a_move_longer_than_the_timeout_is_refused():
    with pytest.raises(HomingError, match="timeout_s"):
        HomingPolicy(NOMINAL_MODEL, x_at([3.0, 0, 0]), Q0, HomingSettings(timeout_s=3.0), DT)


def test_scalar_inverse_dynamics_is_the_models():
    rng = np.random.default_rng(1)
    for model in (NOMINAL_MODEL, LEARNED_MODEL):
        fast = ScalarInverseDynamics(model)
        for _ in range(20):
            x = np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3)])
            qdd = rng.uniform(-10, 10, 3)
            m, b = fast(x[:3].tolist(), x[3:].tolist(), qdd.tolist())
            np.testing.assert_allclose(np.add(m, b), model.inverse_dynamics(x, qdd),
                                       rtol=1e-10, atol=1e-13)
            np.testing.assert_allclose(m, model.mass_matrix(x[:3]) @ qdd, rtol=1e-10, atol=1e-13)


def test_the_policy_follows_the_reference(runs):
    r = runs["joint 3 off by 0.8 rad"]
    p = r.policy
    assert p.saturated_steps == 0       # so the reference clock ran at the loop's rate
    n = int(p.T / DT)
    q_ref, _, _ = p.reference(np.arange(n) * DT)
    lag = np.abs(r.X[:n, :3] - q_ref).max() / WIRE_COUNT
    assert lag < 30, lag                # counts, on a 0.8 rad (522 count) move


# ---- (d) a stuck joint ----------------------------------------------------------------------------

def test_a_held_joint_never_reports_done_and_is_named():
    r = home(NOMINAL_MODEL, x_at([0.0, 0.5, 0.8]), stuck_joint=1)    # joint 2 held at +0.5 rad
    assert r.done_at is None
    assert len(r.U) == r.policy.n_max == round(DEFAULTS.timeout_s / DT)
    assert not r.policy.settled
    assert np.abs(r.U).max() <= TORQUE_LIMIT
    np.testing.assert_allclose(r.X[:, 1], r.X[0, 1])                  # it was held
    msg = homing_failure_message(r.policy)
    print(f"\n{msg}")
    assert msg.startswith("homing: joint 2 still ")
    assert "from q0 after 10 s" in msg and "stuck or held?" in msg
    counts = float(msg.split("still ")[1].split(" counts")[0])
    assert counts == pytest.approx(0.5 / WIRE_COUNT, abs=1)
    st = r.policy.status()
    assert st.lag_counts[1] > DEFAULTS.tolerance_counts and not st.reference_done
    assert not st.settled and st.steps == r.policy.n_max


# ---- (e) a learned model ---------------------------------------------------------------------------

def test_a_learned_model_homes_at_least_as_tightly():
    x0 = x_at([-1.0, 1.2, -1.5])
    out = {}
    for name, model in (("nominal", NOMINAL_MODEL), ("learned", LEARNED_MODEL)):
        r = home(model, x0)
        p = r.policy
        assert r.done_at is not None, homing_failure_message(p)
        n = min(int(p.T / DT), len(r.X))
        q_ref, _, _ = p.reference(np.arange(n) * DT)
        out[name] = (np.abs(r.X[:n, :3] - q_ref).max() / WIRE_COUNT,
                     true_error_counts(r.X[-1]).max(), r.done_at * DT, p.saturated_steps)
        assert np.abs(r.U).max() <= TORQUE_LIMIT
    print(f"\n(tracking lag counts, final error counts, done s, saturated steps): {out}")
    (lag_n, err_n, _, _), (lag_l, err_l, _, _) = out["nominal"], out["learned"]
    assert lag_l <= lag_n
    assert err_l <= DEFAULTS.tolerance_counts and err_n <= DEFAULTS.tolerance_counts
    assert err_l <= err_n + 0.5                # at the encoder's resolution


# ---- (f) settings --------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value, name", [
    ("mode", "jump", "mode"),
    ("tolerance_counts", 0, "tolerance_counts"),
    ("tolerance_counts", 2.5, "tolerance_counts"),
    ("velocity_tolerance", float("nan"), "velocity_tolerance"),
    ("speed", 0.0, "speed"),
    ("kp", [1.0, 2.0], "kp"),
    ("kp", [25.0, -1.0, 256.0], "kp[1]"),
    ("kd", [10.0, 16.0, "x"], "kd[2]"),
    ("kd", [10.0, 2.0, 32.0], "kd[1]"),          # damping ratio 1/8
    ("kd", [10.0, 16.0, 100.0], "kd[2]"),        # past the damping filter
    ("coulomb_min", [-0.001, 0.0, 0.0], "coulomb_min[0]"),
    ("settle_s", -1.0, "settle_s"),
    ("timeout_s", 0.6, "timeout_s"),             # shorter than a move plus settling
    ("timeout_s", True, "timeout_s"),
])
def test_a_bad_setting_names_its_field(field, value, name):
    with pytest.raises(SettingError) as exc:
        HomingSettings(**{field: value})
    assert exc.value.name == name
    assert str(exc.value).startswith(f"{name}: ")


def test_settings_defaults_round_trip_and_the_mode():
    s = HomingSettings()
    assert s.tolerance_counts == 3 and isinstance(s.tolerance_counts, int)
    assert HomingSettings(**s.as_dict()) == s
    assert HomingSettings(mode="home").mode is HomingMode.HOME
    assert HomingSettings().method(bench_reset=True) is HomingMode.RESET
    assert HomingSettings().method(bench_reset=False) is HomingMode.HOME
    assert HomingSettings(mode="home").method(bench_reset=True) is HomingMode.HOME
    assert HomingSettings(mode="reset").method(bench_reset=True) is HomingMode.RESET
    with pytest.raises(SettingError) as exc:
        HomingSettings(mode="reset").method(bench_reset=False)
    assert exc.value.name == "mode"


# ---- odds and ends -------------------------------------------------------------------------------

def test_a_missing_measurement_commands_no_torque():
    p = HomingPolicy(NOMINAL_MODEL, x_at([0.1, 0, 0]), Q0, DEFAULTS, DT)
    x = np.array([math.nan] * 3 + [0.0] * 3)
    np.testing.assert_array_equal(p(0, x), np.zeros(3))
    assert not p.done(0, x)


def test_count_is_the_wires():
    assert COUNT == WIRE_COUNT


def test_per_call_cost(runs):
    r = runs["joint 3 off by 0.8 rad"]
    p = HomingPolicy(NOMINAL_MODEL, STARTS["moving"], Q0, DEFAULTS, DT)
    xs = [x + 1e-4 * k for k, x in enumerate(r.X[:2000])]
    t0 = time.perf_counter()
    for j, x in enumerate(xs):
        p(j, x)
    per_call = (time.perf_counter() - t0) / len(xs)
    q = HomingPolicy(NOMINAL_MODEL, STARTS["at q0"], Q0, DEFAULTS, DT)   # T = 0: every test runs
    t0 = time.perf_counter()
    for j, x in enumerate(xs):
        q.done(j, x)
    per_done = (time.perf_counter() - t0) / len(xs)
    print(f"\npolicy() {per_call * 1e6:.1f} us per call (in the closed loop: median "
          f"{np.median(r.t_call) * 1e6:.1f} us, p99 {np.percentile(r.t_call, 99) * 1e6:.1f} us); "
          f"done() {per_done * 1e6:.1f} us")
