"""controller.replan (the model's optimum with its feedback) and HIL-OC's `replan` trials,
against independent truths on the cLQR: the direct (condensed) optimum and the Riccati
recursion written out here."""
import numpy as np
import pytest

from controller.direct import solve_lqr_direct
from controller.hiloc import HILOC, HILOCSettings, OnlineStep
from controller.problem import LQRProblem, LinearModel
from controller.replan import model_optimum
from harness.inprocess import LTIPlant, simulate_trial
from plants.lti import LTIFamily


def lqr(n=4, s=0.0, seed=0, bound=1.0):
    fam = LTIFamily.make(n=n, eig_range=(-0.25, 0.25), seed=seed)
    dt, N = 0.1, 50
    prob = LQRProblem.make(fam.true, np.eye(n), np.eye(n), np.linspace(-3, 3, n), -bound, bound, dt, N)
    return fam, prob, LinearModel.from_system(fam.model(s), dt)


def riccati_gains(prob, Ad, Bd):
    """K_k of u_k = K_k x_k, the unconstrained LQ optimum (no terminal cost), by hand."""
    P = np.zeros((prob.n, prob.n))
    K = np.empty((prob.N, prob.m, prob.n))
    for k in range(prob.N - 1, -1, -1):
        Quu = prob.Rd + Bd.T @ P @ Bd
        Qux = prob.Sd + Bd.T @ P @ Ad
        K[k] = -np.linalg.solve(Quu, Qux)
        P = prob.Qd + Ad.T @ P @ Ad + Qux.T @ K[k]
    return K


def test_model_optimum_is_the_direct_optimum_with_the_box_active():
    fam, prob, model = lqr()
    Ad, Bd = fam.true.discretize(prob.dt)
    U_opt, I_opt, _ = solve_lqr_direct(prob, Ad, Bd)
    assert np.any(np.isclose(np.abs(U_opt), 1.0))
    plan = model_optimum(prob, model, np.zeros((prob.N, prob.m)), max_iter=50, rel_tol=1e-12)
    assert abs(plan.cost - I_opt) <= 1e-8 * I_opt, (plan.cost, I_opt, plan.reason)
    np.testing.assert_allclose(plan.U, U_opt, atol=1e-5)
    np.testing.assert_allclose(plan.X, model.rollout(prob.x0, plan.U), atol=1e-12)
    assert plan.costs[0] > plan.costs[-1] == plan.cost


def test_the_plans_policy_is_the_lqr_feedback_without_feedforward():
    fam, prob, model = lqr(bound=100.0)   # the box never binds: the gains are the LQ ones
    Ad, Bd = fam.true.discretize(prob.dt)
    plan = model_optimum(prob, model, np.zeros((prob.N, prob.m)), max_iter=10, rel_tol=1e-10, mu0=1e-13)
    K = riccati_gains(prob, Ad, Bd)
    # the unconstrained optimum itself is u_k = K_k x_k along its own states
    np.testing.assert_allclose(plan.U, np.einsum("kij,kj->ki", K, plan.X[:-1]), atol=1e-7)
    pol = plan.policy(prob)
    rng = np.random.default_rng(1)
    for j in (0, 7, prob.N - 1):
        np.testing.assert_allclose(pol(j, plan.X[j]), plan.U[j], atol=1e-12)   # no feedforward
        e = rng.normal(size=prob.n)
        np.testing.assert_allclose(pol(j, plan.X[j] + e), plan.U[j] + K[j] @ e, rtol=1e-9, atol=1e-9)


def _trial(h, plant, prob):
    X, U = simulate_trial(plant, h.next_policy(), prob)
    return X, U, h.finish_trial(X, U)


def test_replanned_trial_is_the_models_optimum_run_on_the_plant():
    """Exact model, no learning: trial 1 of `replan` is the plant's optimum (the direct
    solution, up to rel_tol), whatever the u = 0 trial before it; then HIL-OC's trials."""
    fam, prob, model = lqr()
    Ad, Bd = fam.true.discretize(prob.dt)
    _, I_opt, _ = solve_lqr_direct(prob, Ad, Bd)
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    h = HILOC(prob, model, settings=HILOCSettings(alpha_policy="trust", learning="off", replan=1, max_trials=3), planner=model_optimum)
    _trial(h, plant, prob)
    pol = h.next_policy()
    assert h.reference is h._plan.X and h.trial == 1
    X, U = simulate_trial(plant, pol, prob)
    out = h.finish_trial(X, U)
    # the plant runs the model's prediction exactly, at the optimum up to DDP's stopping test
    assert out.accepted and abs(out.cost - h._plan.cost) <= 1e-9 * I_opt
    assert 0 <= out.cost - I_opt <= 1e-4 * I_opt
    assert isinstance(h.next_policy(), OnlineStep) and h.reference is h.X_ref   # HIL-OC again


def test_replan_uses_the_model_learned_from_trial_0_and_a_worse_trial_is_rejected():
    fam, prob, model = lqr(n=3, s=0.4, seed=2)
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    s = HILOCSettings(alpha_policy="trust", learning="on", replan=1, max_trials=4)
    h = HILOC(prob, model, settings=s, planner=model_optimum)
    X0, U0, first = _trial(h, plant, prob)
    assert h.model is not model        # learned from trial 0
    pol = h.next_policy()
    want = model_optimum(prob, h.model, U0, max_iter=s.replan_iter, feedback_mu=s.replan_mu).policy(prob)
    rng = np.random.default_rng(0)
    for j in (0, 20, prob.N - 1):
        x = rng.normal(size=prob.n)
        np.testing.assert_allclose(pol(j, x), want(j, x), rtol=1e-12, atol=1e-12)
    # a worse trial than the reference: rejected, the reference and the step policy stay
    alpha, mu = h.alpha, h.mu
    Ubad = np.full_like(U0, prob.hi)
    out = h.finish_trial(plant_rollout(plant, prob, Ubad), Ubad)
    assert not out.accepted and out.cost > first.cost
    assert h.U_ref is not None and np.array_equal(h.U_ref, U0) and (h.alpha, h.mu) == (alpha, mu)
    assert isinstance(h.next_policy(), OnlineStep) and h.reference is h.X_ref


def plant_rollout(plant, prob, U):
    return simulate_trial(plant, lambda j, x: U[j], prob)[0]


@pytest.mark.parametrize("learning", ["off", "on"])
def test_a_resumed_session_plans_what_the_original_did(learning):
    """A replay (finish_trial only, as Session.resume does) then next_policy: the same plan."""
    fam, prob, model = lqr(n=3, s=0.4, seed=3)
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    s = HILOCSettings(alpha_policy="trust", learning=learning, replan=2, max_trials=5)
    h = HILOC(prob, model, settings=s, planner=model_optimum)
    trials = [_trial(h, plant, prob)[:2] for _ in range(2)]
    h.next_policy()
    again = HILOC(prob, model, settings=s, planner=model_optimum)
    for X, U in trials:
        again.finish_trial(X, U)
    again.next_policy()
    assert again.trial == h.trial == 2
    np.testing.assert_array_equal(again._plan.U, h._plan.U)
    np.testing.assert_array_equal(again._plan.sweep.K, h._plan.sweep.K)


def test_replan_without_a_planner_is_a_clear_error():
    _, prob, model = lqr()
    with pytest.raises(ValueError, match=r"replan: expected a planner \(controller\.replan\.model_optimum\)"):
        HILOC(prob, model, settings=HILOCSettings(alpha_policy="trust", learning="off", replan=1))
