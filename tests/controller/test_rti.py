"""RTI-MPC, Algorithm 1 and the definition of "unstable" against independent truth: the
exact receding-horizon optimum (controller.direct's condensed QP from the same state),
Algorithm 1's optimum of the nonlinear arm model, constructed trajectories."""
import numpy as np
import pytest

from controller.baselines import algorithm1
from controller.direct import solve_lqr_direct
from controller.metrics import DIVERGENCE_FACTOR, diverged, growth
from controller.problem import LQRProblem, LinearModel
from controller.rti import RTIMPC, RTIPolicy
from harness.inprocess import LTIPlant, run_method, simulate_trial
from plants.lti import LTIFamily


def lqr(n=4, seed=0, box=1.0, N=30):
    fam = LTIFamily.make(n=n, eig_range=(-0.25, 0.25), seed=seed)
    prob = LQRProblem.make(fam.true, np.eye(n), np.eye(n), np.linspace(-3, 3, n), -box, box, 0.1, N)
    return fam, prob, LinearModel.from_system(fam.true, 0.1)


def receding_optimum(prob, model, x, steps):
    """u_0 of the cLQR over `steps` steps from x, by the dense exact QP."""
    sub = LQRProblem(N=steps, dt=prob.dt, x0=x, lo=prob.lo, hi=prob.hi, Qd=prob.Qd, Sd=prob.Sd, Rd=prob.Rd)
    U, _, kkt = solve_lqr_direct(sub, model.Ad, model.Bd)
    assert kkt < 1e-9
    return U[0]


# ---- RTI on a linear plant with the exact model ------------------------------------------

@pytest.mark.parametrize("horizon", [1, 7, 0])
def test_rti_with_the_exact_model_is_the_receding_horizon_optimum(horizon):
    fam, prob, model = lqr()
    policy = RTIPolicy(prob, model, np.zeros((prob.N, prob.m)), every=1, horizon=horizon)
    X, U = simulate_trial(LTIPlant(fam.true, prob.dt, prob.x0), policy, prob)
    if horizon != 1:   # one step ahead is too myopic to saturate
        assert np.any(np.isclose(np.abs(U), 1.0)), "the box should be active"
    for j in range(prob.N):
        steps = min(horizon or prob.N, prob.N - j)
        np.testing.assert_allclose(U[j], receding_optimum(prob, model, X[j], steps), atol=1e-9)
    if horizon == 0:   # the rest of the task every time: the optimum of the whole problem
        _, I_opt, _ = solve_lqr_direct(prob, model.Ad, model.Bd)
        assert abs(prob.cost(X, U) - I_opt) <= 1e-9 * I_opt
    assert len(policy.phase_times["feedback"]) == policy.reopts == prob.N
    assert np.all(policy.phase_times["preparation"] > 0) and np.all(policy.phase_times["feedback"] > 0)


def test_feedback_law_between_reoptimisations_is_the_tail_optimum():
    """The plant differs from the model; between re-optimisations (every 10 steps) the QP's
    feedback law is the exact optimum of the rest of the task from the measured state (no
    bound active, so no active set can change); the plan alone is not."""
    fam, prob, model = lqr(box=100.0)
    plant = LTIPlant(fam.model(0.2), prob.dt, prob.x0)     # a plant the model does not match
    for between in ("feedback", "plan"):
        policy = RTIPolicy(prob, model, np.zeros((prob.N, prob.m)), every=10, between=between)
        X, U = simulate_trial(plant, policy, prob)
        err = max(np.abs(U[j] - receding_optimum(prob, model, X[j], prob.N - j)).max() for j in range(prob.N))
        if between == "feedback":
            assert err < 1e-9
        else:
            assert err > 1e-3
        assert policy.reopts == 3


def test_shifted_warm_start():
    """The guess of the next instant is the last solution shifted; a fixed horizon's new
    steps are the initial guess simulated by the model; on the exact model the measured
    state is the predicted one, so the feedback QP keeps the prepared active set."""
    fam, prob, model = lqr(box=0.3)
    U0 = 0.1 * np.ones((prob.N, prob.m))
    H, every = 8, 3
    policy = RTIPolicy(prob, model, U0, every=every, horizon=H)
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    x = plant.reset()
    for j in range(every):
        x = plant.step(policy(j, x))
    j0, Xs, Us = policy.plan
    assert j0 == 0 and Us.shape == (H, prob.m)
    X, U, solver = policy.prepare(every)
    np.testing.assert_array_equal(U[:H - every], Us[every:])
    np.testing.assert_array_equal(X[:H - every + 1], Xs[every:])
    np.testing.assert_array_equal(U[H - every:], U0[H:H + every])
    np.testing.assert_allclose(X[H - every:], model.rollout(Xs[-1], U0[H:H + every]), atol=1e-12)
    np.testing.assert_allclose(x, X[0], atol=1e-12)    # the plant followed the plan
    policy(every, x)
    assert policy.qp_methods[-1] == "parametric" and policy.qp_iterations[-1] == 0


def test_rti_stays_at_the_optimum_of_the_exact_nonlinear_model():
    """The arm (T = 0.3 s): started from Algorithm 1's optimum with the model as the
    plant, every Gauss-Newton step is ~0 and the trial is the optimum."""
    from harness.config import Config

    cfg = Config().with_overrides(task={"T": 0.3})
    prob, model = cfg.make_problem(), cfg.make_model()
    sol = algorithm1(prob, model)
    assert sol.converged, sol.reason

    class ModelPlant:
        def reset(self):
            self.x = prob.x0.copy()
            return self.x

        def step(self, u):
            self.x = model.step(self.x, u)
            return self.x

    method = RTIMPC(prob, model, sol.U, every=20)
    X, U, out = run_method(method, ModelPlant(), prob)[-1]
    np.testing.assert_allclose(U, sol.U, atol=1e-6)
    assert abs(out.cost - sol.cost) <= 1e-8 * sol.cost
    times = method.policy.phase_times
    assert len(times["preparation"]) == len(times["feedback"]) == -(-prob.N // 20)


def test_bad_settings_are_one_line_errors():
    _, prob, model = lqr()
    U0 = np.zeros((prob.N, prob.m))
    with pytest.raises(ValueError, match="RTI every"):
        RTIMPC(prob, model, U0, every=0)
    with pytest.raises(ValueError, match="RTI horizon"):
        RTIPolicy(prob, model, U0, horizon=-1)
    with pytest.raises(ValueError, match="RTI between"):
        RTIPolicy(prob, model, U0, between="open")
    with pytest.raises(ValueError, match="RTI initial guess"):
        RTIPolicy(prob, model, U0[:-1])
    policy = RTIPolicy(prob, model, U0)
    with pytest.raises(ValueError, match="measured state"):
        policy(0, np.full(prob.n, np.nan))


# ---- Algorithm 1 --------------------------------------------------------------------------

def test_algorithm1_converges_where_the_papers_step_is_still_far():
    from harness.bench.lqr import LQRSetup

    setup = LQRSetup(n=10, eig_range=(-0.5, 0.5), seed=3)
    fam, _ = setup.build()
    prob, model = setup.controller(fam.model(0.4))
    _, I_model, _ = solve_lqr_direct(prob, model.Ad, model.Bd)   # the model problem's optimum
    sol = algorithm1(prob, model)
    assert sol.converged and sol.residual < 1e-9 and sol.iterations <= 3, sol.reason
    assert abs(sol.cost - I_model) <= 1e-9 * I_model
    paper = algorithm1(prob, model, step="paper", max_iter=30)
    assert not paper.converged and paper.residual > 1e-6
    with pytest.raises(ValueError, match="Algorithm 1 step"):
        algorithm1(prob, model, step="newton")


# ---- the one definition of unstable ----------------------------------------------------------

def test_unstable_is_the_state_norm_growing_beyond_the_factor():
    x0 = np.array([3.0, 4.0])                       # |x0| = 5
    t = np.linspace(0, 1, 11)[:, None]
    assert not diverged(x0 * np.exp(-3 * t))        # decays
    assert not diverged(x0 * (1 + 2 * t))           # ends 3x farther out: not a divergence
    assert diverged(x0 * (1 + 9.5 * t))             # 10.5 |x0|
    assert not diverged(x0 * (1 + 8.9 * t))         # 9.9 |x0|
    bump = x0 * np.concatenate([1 + 20 * t[:6], np.full((5, 1), 0.1)])
    assert diverged(bump)                           # grew, then came back: the maximum counts
    assert growth(bump) == pytest.approx(11.0)
    bad = x0 * np.ones((4, 1))
    bad[2, 1] = np.nan
    assert diverged(bad) and growth(bad) == np.inf
    assert not diverged(np.zeros((5, 2)))           # at rest at the origin
    assert diverged(np.array([[0.0, 0.0], [1e-9, 0.0]]))
    assert DIVERGENCE_FACTOR == 10.0
    with pytest.raises(ValueError, match="trajectory"):
        growth(np.zeros(3))
