"""The step policies' decisions on scripted outcomes, the predicted change against the
measured one, the early stop, and convergence of the trust-region HIL-OC on a small cLQR."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.direct import solve_lqr_direct
from controller.hiloc import HILOC, HILOCSettings, OnlineStep, RiccatiSweep, paper_local_model
from controller.problem import LinearModel, LQRProblem
from controller.step_policy import (SHRINK_MIN, SHRINK_STOPPED, TAU0, PaperPolicy, Report,
                                    StopRule, TrustPolicy, parabola_minimiser)
from controller.sweep import Linearization
from harness.inprocess import LTIPlant, run_method, simulate_trial
from plants.lti import LTIFamily


def report(change, predicted=None, slope=None, stopped=False, reference=10.0):
    predicted = change if predicted is None else predicted
    slope = 2 * predicted if slope is None else slope     # a Newton step: quadratic = -slope/2
    return Report(reference + change, reference, predicted, slope, stopped)


# ---- scripted decisions ----------------------------------------------------------------------

def test_paper_policy_halves_on_rejection_and_stops_at_its_floor():
    s = HILOCSettings(alpha0=0.25, alpha_min=1 / 32)
    p = PaperPolicy(s)
    seq = [p.decide(report(c)) for c in (-1.0, +1.0, -0.5, +2.0, +1.0, +1.0)]
    assert [d.accepted for d in seq] == [True, False, True, False, False, False]
    assert [d.alpha for d in seq] == [0.25, 0.125, 0.125, 0.0625, 0.03125, 0.015625]
    assert all(d.drop_coupling for d in seq if not d.accepted)
    assert [bool(d.finish) for d in seq] == [False] * 5 + [True]
    assert all(d.mu == 0 for d in seq)


def test_paper_policy_regrowth_options():
    s = HILOCSettings(alpha0=0.125, alpha_next=0.5, alpha_grow=2.0, alpha_patience=2)
    p = PaperPolicy(s)
    # the first accepted trial jumps to alpha_next, then growth every second accepted one
    assert [p.decide(report(-1.0)).alpha for _ in range(5)] == [0.5, 0.5, 1.0, 1.0, 1.0]


def newton(alpha, rho=1.0, G=-1.0):
    """The report of a step alpha along a Newton direction d (slope G = g'd, d'Hd = -G)
    whose measured change is rho times the predicted one."""
    slope = alpha * G
    predicted = alpha * G * (1 - alpha / 2)
    return report(rho * predicted, predicted=predicted, slope=slope)


def test_trust_policy_grows_after_good_trials_and_recovers_from_a_fall():
    s = HILOCSettings(alpha_policy="trust", alpha_min=1e-6)
    p = TrustPolicy(s)
    assert p.alpha == 1.0 and p.tau == TAU0
    # a rejected trial: alpha goes to the parabola's minimiser, here t = 1/4
    d = p.decide(report(+1.0, predicted=-0.5, slope=-1.0))
    assert not d.accepted and d.drop_coupling and d.alpha == pytest.approx(0.25)
    # a trial stopped early: its change is unknown, a fixed cut
    d = p.decide(report(+5.0, stopped=True))
    assert not d.accepted and d.alpha == pytest.approx(0.25 * SHRINK_STOPPED)
    # trials where the model holds (ratio 1): alpha doubles back to alpha_max (a fall is
    # not permanent), and a full Newton step that held keeps it there
    alphas = [p.decide(newton(p.alpha)).alpha for _ in range(6)]
    assert alphas == [0.125, 0.25, 0.5, 1.0, 1.0, 1.0]


def test_trust_policy_keeps_alpha_on_a_fair_ratio_and_shrinks_on_a_poor_one():
    p = TrustPolicy(HILOCSettings(alpha_policy="trust"))
    p.alpha = 0.5
    # accepted, ratio 0.5: neither grows nor shrinks (the parabola's t = 1)
    assert p.decide(report(-0.5, predicted=-1.0, slope=-1.0)).alpha == 0.5
    # accepted, ratio 0.05: the model held poorly, shrink (t = 0.53 clipped to 0.5)
    d = p.decide(report(-0.05, predicted=-1.0, slope=-1.05))
    assert d.accepted and d.alpha == pytest.approx(0.25)
    # accepted but no predicted decrease (ratio NaN): shrink too
    assert p.decide(report(-0.1, predicted=+0.1, slope=+0.1)).alpha == pytest.approx(0.125)
    # a rejection far past the minimum: at most SHRINK_MIN
    assert p.decide(report(+100.0, predicted=-1.0, slope=-1.0)).alpha == pytest.approx(0.125 * SHRINK_MIN)


def test_trust_policy_levenberg_marquardt_term():
    s = HILOCSettings(alpha_policy="trust", mu0=1.0)
    p = TrustPolicy(s)
    p.tau = 1.0                      # the model has held on capped steps
    mus = [p.decide(newton(1.0)).mu for _ in range(3)]     # full steps that held: toward Newton
    assert mus == [0.25, 0.0625, 0.015625]
    assert p.decide(report(+1.0, predicted=-1.0, slope=-2.0)).mu == pytest.approx(0.03125)
    # with mu0 = 0 (the cLQR) it stays 0
    q = TrustPolicy(HILOCSettings(alpha_policy="trust"))
    assert {q.decide(report(c)).mu for c in (-1.0, 1.0, -1.0)} == {0.0}


def test_trust_policy_caps_the_expected_decrease_until_the_model_held():
    p = TrustPolicy(HILOCSettings(alpha_policy="trust"))
    # a full step expected to remove 80 % of a cost of 10: alpha e1 + alpha^2 e2 = -tau 10
    e1, e2 = -16.0, 8.0
    a = p.cap((e1, e2), 10.0)
    assert a < 1 and a * e1 + a * a * e2 == pytest.approx(-TAU0 * 10.0)
    p.decide(report(-2.5, predicted=-2.5))        # held on the capped step: the cap relaxes
    assert p.tau > TAU0
    # a small expected decrease is not capped
    p.alpha = 1.0
    assert p.cap((-0.2, 0.1), 10.0) == 1.0


def test_parabola_minimiser():
    assert parabola_minimiser(report(+1.0, slope=-1.0)) == pytest.approx(0.25)
    assert parabola_minimiser(report(-1.0, slope=-2.0)) == pytest.approx(1.0)   # exact Newton step
    assert parabola_minimiser(report(-3.0, slope=-2.0)) is None                 # no curvature seen
    assert math.isnan(report(+1.0, stopped=True).ratio)


# ---- the prediction against the measured change ------------------------------------------------

def small_lqr(n=4, s=0.0, seed=3, box=1.0):
    fam = LTIFamily.make(n=n, seed=seed)
    model_sys = fam.model(s)
    x0 = np.linspace(-1.0, 1.0, n)
    prob = LQRProblem.make(model_sys, np.eye(n), np.eye(n), x0, -box, box, 0.1, 30)
    return fam, prob, LinearModel.from_system(model_sys, prob.dt)


@pytest.mark.parametrize("sweep", ["paper", "riccati"])
def test_predicted_change_is_the_measured_change_with_an_exact_linear_model(sweep):
    """Linear plant, quadratic cost, exact model: the value-function identity makes the
    prediction from the measured dx and the applied du exact, for any update (rho = 1)."""
    fam, prob, model = small_lqr(s=0.0, box=100.0)
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    rng = np.random.default_rng(0)
    U0 = 0.3 * rng.standard_normal((prob.N, prob.m))
    X0, U0 = simulate_trial(plant, lambda j, x: U0[j], prob)
    if sweep == "paper":
        lin = Linearization(prob, model, X0, U0)
        sw = lin.decoupled(0.2 * rng.standard_normal(U0.shape), coupling=1.0)
        local = paper_local_model(lin, sw)
    else:
        sw, local = RiccatiSweep(prob, model, X0, U0).sweep(mu=0.1)
    for alpha, feedback in ((0.3, None), (1.0, 1.0)):
        X1, U1 = simulate_trial(plant, OnlineStep(prob, sw, X0, U0, alpha, feedback=feedback), prob)
        slope, predicted = local.predict(X1 - X0, U1 - U0)
        measured = prob.cost(X1, U1) - prob.cost(X0, U0)
        assert predicted == pytest.approx(measured, rel=1e-9, abs=1e-12)
        assert slope != pytest.approx(predicted)


def test_riccati_sweep_reaches_an_unconstrained_optimum_in_one_trial():
    """Exact model, box never active: the Riccati QP is the exact minimiser of the local
    problem, so the first QP trial is the optimum (the paper's sweep needs many)."""
    fam, prob, model = small_lqr(s=0.0, box=100.0)
    _, I_opt, _ = solve_lqr_direct(prob, *fam.true.discretize(prob.dt))
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    costs = {}
    for policy in ("trust", "paper"):
        h = HILOC(prob, model, settings=HILOCSettings(alpha_policy=policy, max_trials=2, learning="off"))
        h.step_policy.tau = 1.0           # no cap on the first step
        costs[policy] = [o.cost for _, _, o in run_method(h, plant, prob)]
    assert costs["trust"][1] == pytest.approx(I_opt, rel=1e-9)
    assert costs["paper"][1] > I_opt * (1 + 1e-3)


# ---- early stop ------------------------------------------------------------------------------

def test_stop_rule_sums_the_running_cost_in_chunks():
    fam, prob, model = small_lqr()
    rng = np.random.default_rng(1)
    X = rng.standard_normal((prob.N + 1, prob.n))
    U = rng.uniform(-1, 1, (prob.N, prob.m))
    running = np.cumsum(prob.stage_cost(X[:-1], U))
    limit = running[17]                          # exceeded at step 18
    rule = StopRule(prob, limit, every=5)
    first = next(j for j in range(prob.N) if rule.record(j, X[j], U[j]))
    assert first == 19                          # the end of the chunk holding step 18
    assert rule.running == pytest.approx(running[19])
    # a step the runner never recorded (a missed deadline) costs nothing
    gap = StopRule(prob, np.inf, every=5)
    for j in (0, 1, 3, 4):
        gap.record(j, X[j], U[j])
    assert gap.running == pytest.approx(prob.stage_cost(X[[0, 1, 3, 4]], U[[0, 1, 3, 4]]).sum())


def test_a_trial_stopped_early_is_rejected_and_shrinks_the_step():
    fam, prob, model = small_lqr(n=3, s=0.5, seed=2)
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    h = HILOC(prob, model, settings=HILOCSettings(alpha_policy="trust", stop_margin=0.01, learning="off"))
    h.finish_trial(*simulate_trial(plant, h.next_policy(), prob))
    policy = h.next_policy()
    policy.rule.limit = 0.5 * h.cost_ref         # force a stop half-way through the cost
    alpha = h.alpha
    X = np.empty((prob.N + 1, prob.n))
    U = np.empty((prob.N, prob.m))
    x = plant.reset()
    for j in range(prob.N):                      # a runner that honours policy.stop
        X[j], U[j] = x, policy(j, x)
        x = plant.step(U[j])
        if policy.stop:
            X[j + 1] = x
            break
    k = policy.stopped_at + 1
    assert 0 < k < prob.N
    ref = h.U_ref
    out = h.finish_trial(X[:k + 1], U[:k])
    assert not out.accepted and out.stopped_at == k - 1
    assert out.cost == pytest.approx(prob.stage_cost(X[:k], U[:k]).sum())
    assert h.U_ref is ref and h.alpha == pytest.approx(alpha * SHRINK_STOPPED)
    with pytest.raises(ValueError, match="measured trial"):
        h.finish_trial(X[:k], U[:k])            # states and controls that do not match


# ---- convergence within a trial budget --------------------------------------------------------

@pytest.mark.parametrize("s, budget", [(0.2, 8), (0.5, 16)])   # measured: 6 and 13
def test_trust_region_hiloc_converges_on_a_small_clqr(s, budget):
    fam = LTIFamily.make(n=6, seed=4)
    x0 = np.linspace(-1.0, 1.0, 6)
    truth = LQRProblem.make(fam.true, np.eye(6), np.eye(6), x0, -1.0, 1.0, 0.1, 50)
    _, I_opt, _ = solve_lqr_direct(truth, *fam.true.discretize(0.1))
    msys = fam.model(s)
    prob = LQRProblem.make(msys, np.eye(6), np.eye(6), x0, -1.0, 1.0, 0.1, 50)
    model = LinearModel.from_system(msys, 0.1)
    plant = LTIPlant(fam.true, 0.1, x0)

    def trials_to(settings, tol):
        trials = run_method(HILOC(prob, model, settings=settings), plant, prob)
        ref = math.inf
        for X, U, o in trials:
            ref = truth.cost(X, U) if o.accepted else ref
            if ref <= I_opt * (1 + tol):
                return o.trial + 1
        return None

    trust = trials_to(HILOCSettings(alpha_policy="trust", learning="off", max_trials=25), 5e-3)
    paper = trials_to(HILOCSettings(max_trials=25), 5e-3)
    assert trust is not None and trust <= budget, trust
    assert paper is None or paper > trust         # measured: 10 at s = 0.2, none at 0.5
