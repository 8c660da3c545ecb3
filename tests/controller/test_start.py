"""HIL-OC's first trial (controller.start) on the Section V cLQR, checked against the truth
the controller never sees: the true [Ad Bd] after one excited trial, and the directly
solved optimum I_opt for the trials it takes (the first trial counted as 1)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.baselines import FB, algorithm1
from controller.direct import solve_lqr_direct
from controller.hiloc import HILOC, HILOCSettings, OpenLoop
from controller.learning import LinearLearner
from controller.start import Excited, add_inside_box, excitation
from harness.bench.lqr import LQRSetup, lqr_point
from harness.inprocess import LTIPlant, run_method, simulate_trial


def case(seed: int, s: float, n: int = 20):
    setup = LQRSetup(n=n, seed=seed)
    fam, truth = setup.build()
    prob, model = setup.controller(fam.model(s))
    _, I_opt, _ = solve_lqr_direct(truth, *fam.true.discretize(prob.dt))
    return setup, fam, truth, prob, model, I_opt


def trials_to(truth, trials, I_opt, tol):
    """Trials run until the reference (last accepted trial) is within tol of I_opt, the
    first trial counted as 1; None if never."""
    ref = math.inf
    for i, (X, U, o) in enumerate(trials):
        ref = truth.cost(X, U) if o.accepted else ref
        if ref <= I_opt * (1 + tol):
            return i + 1
    return None


def test_the_excitation_keeps_its_size_inside_the_box():
    lo, hi = np.array([-1.0, -2.0, 0.0]), np.array([1.0, 2.0, 4.0])
    rng = np.random.default_rng(0)
    base = rng.uniform(lo, hi, size=(500, 3))
    e = 0.3 * 0.5 * (hi - lo) * rng.choice([-1.0, 1.0], size=(500, 3))
    u = add_inside_box(base, e, lo, hi)
    assert np.all(u >= lo) and np.all(u <= hi)
    np.testing.assert_allclose(np.abs(u - base), np.abs(e), atol=1e-15)
    # a base at a bound: the excitation points inward
    u = add_inside_box(np.array([1.0, -2.0, 0.0]), np.array([0.2, 0.2, -0.2]), lo, hi)
    np.testing.assert_allclose(u, [0.8, -1.8, 0.2])
    with pytest.raises(ValueError, match="amplitude"):
        excitation(type("P", (), {"N": 2, "m": 1, "lo": -1, "hi": 1})(), 1.5)


@pytest.mark.parametrize("seed,s", [(3, 0.5), (7, 0.2)])
def test_one_excited_trial_identifies_the_true_ad_bd(seed, s):
    """n = m = 20, N = 50: one trial holds 50 rows for the 40 unknowns of each row of
    [Ad Bd], once the controls are not a function of the states. FB's closed loop alone
    does not excite them (its controls are affine in the states: [X U] is rank deficient,
    the estimate keeps part of the prior); with +-0.25 of the box added, the least-squares
    estimate is the true system."""
    setup, fam, truth, prob, model, _ = case(seed, s)
    Ad, Bd = fam.true.discretize(prob.dt)
    true_theta = np.hstack([Ad, Bd])
    sol = algorithm1(prob, model)
    errors = {}
    for amp in (0.0, 0.25):
        policy = FB(prob, sol).next_policy()
        if amp:
            policy = Excited(policy, prob, excitation(prob, amp, seed=0))
        X, U = simulate_trial(LTIPlant(fam.true, prob.dt, prob.x0), policy, prob)
        assert np.all(U >= prob.lo) and np.all(U <= prob.hi)
        learner = LinearLearner(prob, model)
        learner.update(X, U)
        errors[amp] = np.abs(learner.theta - true_theta).max()
    assert errors[0.25] < 1e-7                  # measured: 2e-10
    assert errors[0.0] > 1e-4                   # measured: 1e-2 to 4e-2
    # the continuous-time system the learner rebuilds the problem with, too
    learner.rebuild = setup.controller
    sysl = learner.system()
    np.testing.assert_allclose(sysl.A, fam.true.A, atol=1e-6)
    np.testing.assert_allclose(sysl.B, fam.true.B, atol=1e-6)


@pytest.mark.parametrize("seed", [3, 8])
def test_learning_from_an_excited_first_trial_is_within_0_05_pct_in_two_trials(seed):
    """s = 0.5, n = 20: the excited closed-loop trial identifies the system; the next trial,
    HIL-OC's sweep along it with the learned model and no cap below the whole cost, is
    within 0.05 % of the true optimum (target: 3 trials)."""
    setup, fam, truth, prob, model, I_opt = case(seed, 0.5)
    sol = algorithm1(prob, model)
    E = excitation(prob, 0.25, seed=0)
    h = HILOC(prob, model, first=lambda: Excited(FB(prob, sol).next_policy(), prob, E),
              settings=HILOCSettings(alpha_policy="trust", learning="off", max_trials=3, tau0=1.0),
              learner=LinearLearner(prob, model, rebuild=setup.controller))
    trials = run_method(h, LTIPlant(fam.true, prob.dt, prob.x0), prob)
    assert trials_to(truth, trials, I_opt, 5e-4) <= 2
    # at the true optimum, not near it: measured |eps| <= 2e-9 on seeds 0, 3, 8; FB's
    # closed loop without the excitation leaves [Ad Bd] partly unidentified: 1e-5 - 4e-5
    X, U, o = trials[1]
    assert o.accepted and abs(truth.cost(X, U) - I_opt) / I_opt < 1e-7


@pytest.mark.parametrize("seed", [2, 9])
def test_hiloc_alone_from_the_models_closed_loop_is_within_0_5_pct_in_ten_trials(seed):
    """s = 0.5, no learning: the first trial at Algorithm 1's closed loop on the model
    (about 90 % above I_opt instead of 600-850 % at u = 0), first cap tau0 = 1. The
    previous start (u = 0, tau0 = 0.25) needs 12-14 trials on seeds 0-5."""
    setup, fam, truth, prob, model, I_opt = case(seed, 0.5)
    sol = algorithm1(prob, model)
    settings = HILOCSettings(alpha_policy="trust", learning="off", max_trials=10)
    h = HILOC(prob, model, first=FB(prob, sol).next_policy, settings=replace(settings, tau0=1.0))
    trials = run_method(h, LTIPlant(fam.true, prob.dt, prob.x0), prob)
    t = trials_to(truth, trials, I_opt, 5e-3)
    # target 10; measured 5-6 on seeds 0-10 (7-10 with the policy's own first cap 0.25)
    assert t is not None and t <= 7
    old = HILOC(prob, model, settings=settings)
    assert trials_to(truth, run_method(old, LTIPlant(fam.true, prob.dt, prob.x0), prob), I_opt, 5e-3) is None


def test_without_a_first_policy_it_is_hiloc_unchanged():
    """first None, tau0 None: bit-identical trials to HILOC, for the paper's rule and the
    trust policy; the first policy's measured trial becomes the reference."""
    _, fam, _, prob, model, _ = case(4, 0.3, n=8)
    for settings in (HILOCSettings(max_trials=6), HILOCSettings(alpha_policy="trust", learning="off", max_trials=6)):
        a = run_method(HILOC(prob, model, settings=settings), LTIPlant(fam.true, prob.dt, prob.x0), prob)
        b = run_method(HILOC(prob, model, settings=settings, first=None), LTIPlant(fam.true, prob.dt, prob.x0), prob)
        assert len(a) == len(b)
        for (Xa, Ua, oa), (Xb, Ub, ob) in zip(a, b):
            np.testing.assert_array_equal(Xa, Xb)
            np.testing.assert_array_equal(Ua, Ub)
            assert oa == ob
    U0 = np.full((prob.N, prob.m), 0.3)
    h = HILOC(prob, model, first=lambda: OpenLoop(U0), settings=HILOCSettings(max_trials=2))
    run_method(h, LTIPlant(fam.true, prob.dt, prob.x0), prob)
    np.testing.assert_array_equal(h.outcomes[0].cost, prob.cost(fam.true.simulate(prob.x0, U0, prob.dt), U0))
    with pytest.raises(ValueError, match="trust policy"):
        HILOC(prob, model, settings=HILOCSettings(tau0=1.0))


def test_bench_point_reports_the_trials_of_both_starts():
    """The bench's wiring on a small case (n = 8, s = 0.5): with the model's closed loop
    first, + learning is within 0.05 % by trial 2; u = 0 first with the old cap needs more."""
    rows = {}
    for start, tau0, excite in (("model", 1.0, 0.25), ("zero", 0.25, 0.0)):
        setup = LQRSetup(n=8, seed=5, max_trials=12, hessians=("ddp",), start=start, tau0=tau0, excite=excite,
                         mpc_horizons=())
        fam, truth = setup.build()
        _, I_opt, _ = solve_lqr_direct(truth, *fam.true.discretize(setup.dt))
        rows[start] = lqr_point((setup, 0.5, I_opt))["methods"]
    assert rows["model"]["HIL-OC + learning"]["trials_to_0_05pct"] <= 2
    assert rows["zero"]["HIL-OC + learning"]["trials_to_0_05pct"] > 3
    assert rows["model"]["HIL-OC"]["trials_to_0_5pct"] < rows["zero"]["HIL-OC"]["trials_to_0_5pct"]
    # the paper's column does not depend on the start of the others
    assert rows["model"]["HIL-OC (paper)"]["costs"] == rows["zero"]["HIL-OC (paper)"]["costs"]
