"""Model learning between trials: the arm's linear-in-parameters regressor, identification
of known parameters from simulated trials (exact data and 12-bit angles), the cLQR's
[Ad Bd] estimate, the parameter file, and HIL-OC with learning on a small cLQR."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controller.direct import solve_lqr_direct
from controller.hiloc import HILOC, HILOCSettings
from controller.learning import ARM_THETA, ArmLearner, LinearLearner, base_to_params, theta_of
from controller.problem import ArmDiscreteModel, ArmReachProblem, LinearModel, LQRProblem
from harness.inprocess import LTIPlant, run_method
from plants.arm import ArmModel
from plants.lti import LTIFamily
from plants.params import NOMINAL, TRUE, X0
from plants.params_file import load_params_file, save_params_file

DT = 1e-3
COUNT = 2 * math.pi / 4096      # one 12-bit encoder count


@pytest.fixture(scope="module")
def arm_trials():
    """Three 3 s trials of the TRUE arm (the FMU's parameters) under multi-sine torques,
    simulated with the controller's own RK4 (exact states)."""
    rng = np.random.default_rng(0)
    t = np.arange(3000) * DT
    plant = ArmDiscreteModel(ArmModel(TRUE), DT)
    out = []
    for _ in range(3):
        f, ph = rng.uniform(0.2, 1.0, (3, 3)), rng.uniform(0, 2 * np.pi, (3, 3))
        a = rng.uniform(0.02, 0.06, (3, 3))
        U = (a * np.sin(2 * np.pi * f * t[:, None, None] + ph)).sum(-1) * np.array([1.0, 1.0, 0.3])
        out.append((plant.rollout(np.array(X0), U), U))
    return out


def nominal_learner(**kw):
    return ArmLearner(ArmReachProblem.paper(), ArmDiscreteModel(ArmModel(NOMINAL), DT), **kw)


def accel_error_ratio(learned: ArmModel, X, U) -> float:
    """RMS acceleration error of the learned model over the nominal model's, against TRUE."""
    ft = ArmModel(TRUE).f(X[:-1], U)[:, 3:]
    fl = learned.f(X[:-1], U)[:, 3:]
    fn = ArmModel(NOMINAL).f(X[:-1], U)[:, 3:]
    return float(np.sqrt(np.mean((fl - ft) ** 2) / np.mean((fn - ft) ** 2)))


# ---- the regressor ---------------------------------------------------------------------------

@pytest.mark.parametrize("params", [TRUE, NOMINAL])
def test_regressor_is_the_inverse_of_the_forward_dynamics(params):
    m = ArmModel(params)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(200, 6)) * np.array([1, 1, 1, 3, 3, 3])
    u = rng.uniform(-0.2, 0.2, (200, 3))
    qdd = m.f(x, u)[:, 3:]
    np.testing.assert_allclose(m.regressor(x, qdd) @ m.base_parameters(), u, atol=1e-13)
    np.testing.assert_allclose(m.f(x, m.inverse_dynamics(x, qdd))[:, 3:], qdd, atol=1e-10)


def test_the_parameter_table_reproduces_identified_base_parameters():
    """TRUE's dynamics written as overrides of NOMINAL (masses kept): the same dynamics."""
    params, clamped = base_to_params(theta_of(ArmModel(TRUE)), NOMINAL, TRUE.v_c)
    assert not clamped
    np.testing.assert_allclose(theta_of(ArmModel(params)), theta_of(ArmModel(TRUE)), rtol=1e-12, atol=1e-15)
    assert params.m2 == NOMINAL.m2 and params.J_rotor1 > 0      # rotor inertia found where it is


# ---- identification from simulated trials ---------------------------------------------------

def test_identification_recovers_the_parameters_from_exact_trials(arm_trials):
    learner = nominal_learner()
    for X, U in arm_trials:
        learner.update(X, U)
    th = theta_of(ArmModel(TRUE))
    # exact up to the central differences' O(dt^2) (measured 1.2e-3 at most, on sy2)
    err = np.abs(learner.theta - th) / np.maximum(np.abs(th), 1e-3)
    assert err.max() < 5e-3, dict(zip(ARM_THETA, err))
    assert learner.v_c == pytest.approx(TRUE.v_c)
    assert accel_error_ratio(learner.model.model, *arm_trials[0]) < 1e-3
    r = learner.report()
    assert r["trials"] == 3 and r["updated"] and max(r["residual_rms"]) < 1e-4
    assert set(r["base"]) == set(ARM_THETA) == set(r["base_std"]) and "params" in r


def test_identification_from_12_bit_angles_within_tolerance(arm_trials):
    """Quantised angles (one count = 1.5e-3 rad), velocities not used: the inertial base
    parameters within 5 % (measured 2 %), the model's acceleration error 15 % of the
    nominal model's at most (measured 7 %)."""
    learner = nominal_learner()
    for X, U in arm_trials:
        Xq = X.copy()
        Xq[:, :3] = np.round(X[:, :3] / COUNT) * COUNT
        Xq[:, 3:] = 0.0                       # a velocity estimate the learner must ignore
        learner.update(Xq, U)
    th = theta_of(ArmModel(TRUE))
    inertial = np.abs(learner.theta[:5] - th[:5]) / np.abs(th[:5])
    assert inertial.max() < 0.05, inertial
    assert accel_error_ratio(learner.model.model, *arm_trials[0]) < 0.15


def test_without_excitation_the_learner_keeps_the_prior():
    learner = nominal_learner()
    X = np.tile(np.array(X0), (1001, 1))
    learner.update(X, np.zeros((1000, 3)))       # the u = 0 trial: the arm never moves
    assert learner.model is learner.prior_model and not learner.report()["updated"]
    assert learner.params == NOMINAL


# ---- the cLQR's [Ad Bd] ----------------------------------------------------------------------

def lti(n=5, s=0.4, seed=2):
    fam = LTIFamily.make(n=n, seed=seed)
    msys = fam.model(s)
    prob = LQRProblem.make(msys, np.eye(n), np.eye(n), np.linspace(-1, 1, n), -1.0, 1.0, 0.1, 40)
    return fam, prob, LinearModel.from_system(msys, 0.1)


def test_linear_learner_is_exact_on_exciting_data_and_keeps_the_prior_elsewhere():
    fam, prob, model = lti()
    Ad, Bd = fam.true.discretize(0.1)
    learner = LinearLearner(prob, model)
    # the u = 0 trial: Bd is not excited and stays the model's; the data is reproduced
    plant = LTIPlant(fam.true, 0.1, prob.x0)
    X0_ = np.array([plant.reset()] + [plant.step(np.zeros(5)) for _ in range(40)])
    learner.update(X0_, np.zeros((40, 5)))
    np.testing.assert_allclose(learner.model.Bd, model.Bd, atol=1e-12)
    # (to 1e-7: the free response spans R^5 through a badly conditioned Krylov basis)
    np.testing.assert_allclose(X0_[1:], X0_[:-1] @ learner.model.Ad.T, atol=1e-7)
    # random controls: the estimate is the plant, and so is its continuous-time form
    U = np.random.default_rng(0).uniform(-1, 1, (40, 5))
    X = fam.true.simulate(prob.x0, U, 0.1)
    learner.update(X, U)
    np.testing.assert_allclose(learner.model.Ad, Ad, atol=1e-9)
    np.testing.assert_allclose(learner.model.Bd, Bd, atol=1e-9)
    sysl = learner.system()
    np.testing.assert_allclose(sysl.A, fam.true.A, atol=1e-7)
    np.testing.assert_allclose(sysl.B, fam.true.B, atol=1e-7)
    assert learner.report()["residual_rms"] < 1e-9


def test_hiloc_with_learning_reaches_the_true_optimum_on_a_small_clqr():
    """The learner rebuilds the controller's problem with the learned system (its cost is
    discretised with the model), so HIL-OC's fixed point becomes the true optimum."""
    fam, prob, model = lti(n=6, s=0.5, seed=4)
    truth = LQRProblem.make(fam.true, np.eye(6), np.eye(6), prob.x0, -1.0, 1.0, 0.1, 40)
    _, I_opt, _ = solve_lqr_direct(truth, *fam.true.discretize(0.1))

    def rebuild(system):
        p = LQRProblem.make(system, np.eye(6), np.eye(6), prob.x0, -1.0, 1.0, 0.1, 40)
        return p, LinearModel.from_system(system, 0.1)

    results = {}
    for name, learner in (("learning", LinearLearner(prob, model, rebuild=rebuild)), ("none", None)):
        h = HILOC(prob, model, settings=HILOCSettings(alpha_policy="trust", learning="off", max_trials=8),
                  learner=learner)
        trials = run_method(h, LTIPlant(fam.true, 0.1, prob.x0), prob)
        ref, eps = math.inf, []
        for X, U, o in trials:
            ref = truth.cost(X, U) if o.accepted else ref
            eps.append((ref - I_opt) / I_opt)
        results[name] = eps
    assert min(results["learning"][:6]) < 5e-4             # measured: 1e-10 at trial 5
    assert min(results["none"]) > 1e-4                      # Theorem 2's suboptimal fixed point
    assert len(h.model_reports) == 0                        # the last run had no learner


# ---- the parameter file ------------------------------------------------------------------------

def test_params_file_round_trip_and_clear_errors(tmp_path):
    path = tmp_path / "arm.json"
    save_params_file(path, {"b1": 0.004, "J_rotor2": 1.8e-5}, trials=3)
    assert load_params_file(path) == {"b1": 0.004, "J_rotor2": 1.8e-5}
    assert json.loads(path.read_text())["trials"] == 3
    with pytest.raises(ValueError, match="unknown arm parameter"):
        save_params_file(path, {"nope": 1.0})
    bad = {"missing.json": None, "text.json": "not json", "fmt.json": json.dumps({"format": "x"}),
           "ver.json": json.dumps({"format": "hil-oc model parameters", "version": 9, "params": {}}),
           "name.json": json.dumps({"format": "hil-oc model parameters", "version": 1, "params": {"zz": 1}}),
           "nan.json": '{"format": "hil-oc model parameters", "version": 1, "params": {"b1": NaN}}'}
    for name, body in bad.items():
        p = tmp_path / name
        if body is not None:
            p.write_text(body)
        with pytest.raises(ValueError, match=f"params file {p}") as exc:
            load_params_file(p)
        assert "\n" not in str(exc.value)


def test_a_learned_arm_model_saves_as_overrides_that_rebuild_it(tmp_path, arm_trials):
    learner = nominal_learner()
    for X, U in arm_trials[:2]:
        learner.update(X, U)
    path = tmp_path / "learned.json"
    learner.save(path)
    rebuilt = ArmModel(NOMINAL.with_values(**load_params_file(path)))
    np.testing.assert_allclose(theta_of(rebuilt), learner.theta, rtol=1e-9, atol=1e-15)


def test_an_estimate_no_sweep_could_use_is_not_taken():
    """A true arm with viscous friction too stiff for one RK4 step of 1 ms (b = 5 N m s/rad,
    simulated at 20 us): the learner identifies it, and keeps its last usable model instead
    of handing the sweep one that blows up, saying why."""
    rng = np.random.default_rng(3)
    stiff = TRUE.with_values(b1=5.0, b2=5.0, b3=5.0)
    t = np.arange(3000) * DT     # slow: at b = 5 the arm must still move (MIN_EXCURSION)
    U = 0.15 * np.sin(2 * np.pi * rng.uniform(0.1, 0.2, 3) * t[:, None])
    X = ArmDiscreteModel(ArmModel(stiff), DT, substeps=50).rollout(np.array(X0), U)
    learner = nominal_learner()
    prior = learner.model
    learner.update(X, U)
    r = learner.report()
    assert learner.model is prior and not r["updated"]
    assert "one RK4 step of 1 ms grows" in r["rejected"]
    assert ArmDiscreteModel(ArmModel(stiff), DT).problem_with_it()   # what it would have been


def test_the_learner_says_how_far_it_trusts_its_estimate(arm_trials, tmp_path):
    """Three 3 s multi-sine trials determine the inertias to a few per cent: identified.
    0.4 s of one of them in 12-bit counts leaves them to the prior: not identified, and the saved
    file says so, so loading it warns (plants.params_file.params_file_warning)."""
    from plants.params_file import params_file_warning
    full = nominal_learner()
    for X, U in arm_trials:
        full.update(X, U)
    short = nominal_learner()
    X, U = arm_trials[0]
    Xq = X[:401].copy()
    Xq[:, :3] = np.round(Xq[:, :3] / COUNT) * COUNT       # 12-bit angles, 0.4 s of them
    short.update(Xq, U[:400])
    assert full.trust()["identified"] and not full.trust()["why"]
    t = short.trust()
    assert not t["identified"] and "known to +-" in t["why"] and "from 1 trials" in t["why"]
    assert max(t["rel_std"][k] for k in ("D11", "D22", "D33", "sx2", "sx3")) > t["limit"]
    for learner, name in ((full, "full.json"), (short, "short.json")):
        learner.save(tmp_path / name)
        load_params_file(tmp_path / name)        # both load
    assert params_file_warning(tmp_path / "full.json") == ""
    assert "the learner did not identify this model" in params_file_warning(tmp_path / "short.json")
    assert not nominal_learner().trust()["identified"]     # no trial yet: nothing to trust


def test_a_trial_that_barely_moves_the_arm_leaves_the_model_alone(arm_trials):
    """A u = 0 trial from where a reset or homing left the arm (2 counts off q0, 0.01 rad/s)
    is settling on the cables and friction, not excitation: it fitted sx2 = -0.11 (true
    +0.11) with a std of 4 %. It is skipped, and said; a trial that moves is still used."""
    plant = ArmDiscreteModel(ArmModel(TRUE), DT)
    x0 = np.array(X0) + np.r_[2 * COUNT, -2 * COUNT, 2 * COUNT, 0.01, -0.01, 0.01]
    U = np.zeros((4000, 3))
    X = plant.rollout(x0, U)
    assert 0 < np.ptp(X[:, :3], axis=0).max() < 20 * COUNT
    learner = nominal_learner()
    learner.update(X, U)
    assert learner.model is learner.prior_model
    assert "no joint moved" in learner.report()["skipped"]
    learner.update(*arm_trials[0])
    assert learner.report()["updated"] and learner.model is not learner.prior_model
