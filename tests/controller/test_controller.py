"""The controller against independent truth: exact QP solutions, the directly solved cLQR,
finite-difference gradients, and the invariants of Algorithm 2."""
import numpy as np
import piqp
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

from controller.baselines import FB, FF, LinearMPC, RTIMPC, algorithm1
from controller.boxqp import BoxQP, kkt_residual, make_pd, modified_cholesky, solve_box_qp
from controller.direct import solve_lqr_direct
from controller.hiloc import HILOC, HILOCSettings, OnlineStep, offline_sweep
from controller.problem import ArmReachProblem, ArmDiscreteModel, LinearModel, LQRProblem
from controller.sweep import BackwardScan, Linearization, SweepData
from harness.inprocess import LTIPlant, run_method, simulate_trial
from plants.arm import ArmModel
from plants.lti import LTIFamily
from plants.params import NOMINAL


def piqp_box(H, f, lo, hi):
    """The box QP by an independent solver (interior point) at tight tolerances."""
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = 1e-12
    solver.settings.eps_rel = 1e-12
    solver.settings.eps_duality_gap_abs = 1e-12
    solver.settings.eps_duality_gap_rel = 1e-12
    m = len(f)
    solver.setup(H, f, None, None, None, None, None, lo, hi)
    status = solver.solve()
    assert status == piqp.PIQP_SOLVED, status
    return np.asarray(solver.result.x)


def small_lqr(n=4, s=0.0, seed=0, x_scale=3.0):
    fam = LTIFamily.make(n=n, eig_range=(-0.25, 0.25), seed=seed)
    dt, N = 0.1, 50
    x0 = np.linspace(-x_scale, x_scale, n)
    prob = LQRProblem.make(fam.true, np.eye(n), np.eye(n), x0, -1.0, 1.0, dt, N)
    model = LinearModel.from_system(fam.model(s), dt)
    return fam, prob, model


# ---- box QP -----------------------------------------------------------------

@st.composite
def box_qps(draw):
    m = draw(st.integers(1, 8))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(m, m))
    kind = draw(st.sampled_from(["pd", "indefinite"]))
    H = G @ G.T + 0.1 * np.eye(m) if kind == "pd" else 0.5 * (G + G.T)
    f = rng.normal(size=m) * draw(st.floats(0.1, 10))
    lo = rng.normal(size=m)
    if draw(st.booleans()):  # a box that excludes zero
        lo = np.abs(lo) + 0.1
    hi = lo + rng.uniform(0.0, 2.0, size=m)
    return H, f, lo, hi


@settings(max_examples=200, deadline=None)
@given(box_qps())
def test_box_qp_is_exact_against_piqp(qp):
    H, f, lo, hi = qp
    Hpd = make_pd(H)
    z = BoxQP(len(f)).solve(Hpd, f, lo, hi)
    assert np.all(z >= lo - 1e-12) and np.all(z <= hi + 1e-12)
    assert kkt_residual(Hpd, f, lo, hi, z) < 1e-9
    ref = piqp_box(Hpd, f, lo, hi)
    np.testing.assert_allclose(z, ref, atol=1e-6)
    np.testing.assert_allclose(solve_box_qp(H, f, lo, hi), z, atol=1e-9)


def test_modified_cholesky_keeps_pd_and_fixes_indefinite():
    A = np.array([[4.0, 1.0], [1.0, 3.0]])
    np.testing.assert_array_equal(modified_cholesky(A), A)
    B = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.5], [0.0, 0.5, -2.0]])
    C = modified_cholesky(B)
    assert np.linalg.eigvalsh(C).min() > 0
    E = C - B                              # GMW adds a diagonal correction only
    np.testing.assert_allclose(E - np.diag(np.diag(E)), 0, atol=1e-12)
    assert np.all(np.diag(E) >= -1e-12)


def test_warm_started_workspace_reuses_across_sizes_of_problem():
    qp = BoxQP(3)
    rng = np.random.default_rng(1)
    for _ in range(50):
        G = rng.normal(size=(3, 3))
        H = G @ G.T + np.eye(3)
        f, lo = rng.normal(size=3) * 4, -rng.uniform(0, 1, 3)
        z = qp.solve(H, f, lo, lo + 1.5)
        assert kkt_residual(H, f, lo, lo + 1.5, z) < 1e-10


# ---- sweeps -----------------------------------------------------------------

@pytest.mark.parametrize("N,n", [(1, 2), (7, 3), (50, 20), (4001, 6)])
def test_blocked_scan_equals_the_plain_recursion(N, n):
    rng = np.random.default_rng(N)
    A = np.eye(n) + 0.01 * rng.normal(size=(N, n, n))
    C = rng.normal(size=(N, n, n))
    c = rng.normal(size=(N, n))
    YN, yN = np.eye(n), rng.normal(size=n)
    scan = BackwardScan(A)
    Y, y = scan.matrix(C, YN), scan.vector(c, yN)
    Yr, yr = YN, yN
    for k in range(N - 1, -1, -1):
        Yr = C[k] + A[k].T @ Yr @ A[k]
        yr = c[k] + A[k].T @ yr
        np.testing.assert_allclose(Y[k], Yr, rtol=1e-10, atol=1e-11 * np.abs(Yr).max())
        np.testing.assert_allclose(y[k], yr, rtol=1e-10, atol=1e-11 * np.abs(yr).max())


def test_sweep_gradient_is_the_finite_difference_gradient_of_the_arm_cost():
    """With du = 0, h_k = l_u + B'p_{k+1} is dI/du_k of the discretised problem."""
    prob = ArmReachProblem.paper(dt=0.02, T=0.6)
    model = ArmDiscreteModel(ArmModel(NOMINAL), prob.dt)
    rng = np.random.default_rng(3)
    U = rng.uniform(-0.1, 0.1, size=(prob.N, 3))
    X = model.rollout(prob.x0, U)
    sweep = Linearization(prob, model, X, U).decoupled(np.zeros_like(U))

    def cost(U):
        return prob.cost(model.rollout(prob.x0, U), U)

    g = np.zeros_like(U)
    for k in range(prob.N):
        for i in range(3):
            E = np.zeros_like(U)
            E[k, i] = 1e-6
            g[k, i] = (cost(U + E) - cost(U - E)) / 2e-6
    np.testing.assert_allclose(sweep.h, g, rtol=1e-5, atol=1e-9 * np.abs(g).max())


def test_arm_stage_derivatives_against_differences():
    prob = ArmReachProblem.paper(dt=0.01, T=0.5)
    prob_exact = ArmReachProblem(N=prob.N, dt=prob.dt, x0=prob.x0, lo=prob.lo, hi=prob.hi,
                                 Q=prob.Q, R=prob.R, gauss_newton=False)
    rng = np.random.default_rng(5)
    X = prob.x0 + rng.normal(scale=0.3, size=(prob.N, 6))
    U = rng.uniform(-0.2, 0.2, size=(prob.N, 3))
    d = prob_exact.stage_derivs(X, U)
    k, h = 17, 1e-5
    l = lambda x, u: prob_exact.stage_cost(x[None], u[None], k)[0]
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        assert abs((l(X[k] + e, U[k]) - l(X[k] - e, U[k])) / (2 * h) - d.lx[k, i]) < 1e-8
        for j in range(6):
            f = np.zeros(6)
            f[j] = h
            fd = (l(X[k] + e + f, U[k]) - l(X[k] + e - f, U[k]) - l(X[k] - e + f, U[k])
                  + l(X[k] - e - f, U[k])) / (4 * h * h)
            assert abs(fd - d.lxx[k, i, j]) < 1e-4 * max(1.0, abs(d.lxx[k]).max())
    # Gauss-Newton: the same without the kinematic curvature, positive semidefinite
    assert np.linalg.eigvalsh(prob.stage_derivs(X, U).lxx).min() > -1e-12


# ---- the algorithms on the cLQR at s = 0 --------------------------------------

def test_s0_algorithm1_and_hiloc_reach_the_direct_optimum():
    fam, prob, model = small_lqr(n=4, s=0.0)
    Ad, Bd = fam.true.discretize(prob.dt)
    U_opt, I_opt, kkt = solve_lqr_direct(prob, Ad, Bd)
    assert kkt < 1e-9
    assert np.any(np.isclose(np.abs(U_opt), 1.0)), "the box should be active at the optimum"
    ref = piqp_box(*_lqr_qp(prob, Ad, Bd))
    np.testing.assert_allclose(U_opt.reshape(-1), ref, atol=1e-6)

    sol = algorithm1(prob, model)
    assert sol.status == "converged"
    assert abs(sol.cost - I_opt) <= 1e-6 * I_opt
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    ff = run_method(FF(prob, sol), plant, prob)[-1][2].cost
    assert abs(ff - I_opt) <= 1e-6 * I_opt

    for settings_ in (HILOCSettings(max_trials=200, eps_I=1e-12),
                      # the arm's robustifications leave the fixed point where it is
                      HILOCSettings(max_trials=200, eps_I=1e-12, h_floor=0.1, coupling=0.0)):
        h = HILOC(prob, model, settings=settings_)
        run_method(h, plant, prob)
        assert abs(h.cost_ref - I_opt) <= 1e-6 * I_opt, (h.cost_ref, I_opt, h.reason, settings_)


def _lqr_qp(prob, Ad, Bd):
    from controller.direct import lqr_qp
    H, f, _ = lqr_qp(prob, Ad, Bd)
    return H, f, np.tile(prob.lo, prob.N), np.tile(prob.hi, prob.N)


def test_baselines_run_and_mpc_with_exact_model_is_near_optimal():
    fam, prob, model = small_lqr(n=4, s=0.0)
    Ad, Bd = fam.true.discretize(prob.dt)
    _, I_opt, _ = solve_lqr_direct(prob, Ad, Bd)
    sol = algorithm1(prob, model)
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    costs = {}
    for method in (FB(prob, sol), RTIMPC(prob, model, sol.U), LinearMPC(prob, Ad, Bd, prob.N)):
        costs[method.name] = run_method(method, plant, prob)[-1][2].cost
    # FB and RTI around the exact optimum stay there; full-horizon MPC is the optimum
    for name, c in costs.items():
        assert abs(c - I_opt) <= 1e-6 * I_opt, (name, c, I_opt)


# ---- invariants of Algorithm 2 ----------------------------------------------------

@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(s=st.floats(0.0, 0.5), seed=st.integers(0, 1000), alpha0=st.sampled_from([1.0, 0.5, 0.25]))
def test_accepted_costs_decrease_and_controls_stay_in_the_box(s, seed, alpha0):
    fam, prob, model = small_lqr(n=3, s=s, seed=seed)
    h = HILOC(prob, model, settings=HILOCSettings(max_trials=15, alpha0=alpha0))
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    accepted = []
    while not h.done:
        policy = h.next_policy()
        X = np.empty((prob.N + 1, prob.n))
        U = np.empty((prob.N, prob.m))
        x = plant.reset()
        for j in range(prob.N):
            X[j] = x
            U[j] = policy(j, x)   # no clamp here: the policy itself must respect the box
            assert np.all(U[j] >= prob.lo - 1e-12) and np.all(U[j] <= prob.hi + 1e-12)
            x = plant.step(U[j])
        X[-1] = x
        out = h.finish_trial(X, U)
        if out.accepted:
            accepted.append(out.cost)
    assert all(b < a for a, b in zip(accepted, accepted[1:]))
    assert h.cost_ref == accepted[-1]


@pytest.mark.parametrize("reset_coupling", [False, True])
def test_rejected_trial_keeps_reference_halves_alpha_reuses_sweep(reset_coupling):
    fam, prob, model = small_lqr(n=3, s=0.4, seed=2)
    h = HILOC(prob, model, settings=HILOCSettings(max_trials=30, reset_coupling=reset_coupling))
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    seen_reject = False
    while not h.done:
        ref, alpha = h.U_ref, h.alpha
        h.next_policy()
        sweep = h.sweep
        X, U = simulate_trial(plant, h._policy, prob)
        out = h.finish_trial(X, U)
        if ref is not None and not out.accepted and not h.done:
            seen_reject = True
            assert h.U_ref is ref and h.alpha == alpha / 2
            h.next_policy()
            if reset_coupling:   # same linearisation, h is now the plain model gradient
                assert h.sweep.H is sweep.H and h.sweep.K is sweep.K
                np.testing.assert_allclose(h.sweep.h, h.lin.decoupled(0 * U).h)
            else:
                assert h.sweep is sweep
    assert seen_reject


# ---- bad input -----------------------------------------------------------------

def test_bad_input_is_a_clear_value_error():
    fam, prob, model = small_lqr(n=3)
    with pytest.raises(ValueError, match="R: expected a positive definite"):
        LQRProblem.make(fam.true, np.eye(3), -np.eye(3), prob.x0, -1, 1, 0.1, 10)
    with pytest.raises(ValueError, match="lo <= hi"):
        LQRProblem.make(fam.true, np.eye(3), np.eye(3), prob.x0, 1, -1, 0.1, 10)
    with pytest.raises(ValueError, match="Qd \\(3,3\\)|LQR weights"):
        LQRProblem(N=10, dt=0.1, x0=np.zeros(3), lo=-np.ones(3), hi=np.ones(3),
                   Qd=np.eye(2), Sd=np.zeros((3, 3)), Rd=np.eye(3))
    h = HILOC(prob, model)
    h.next_policy()
    X = np.zeros((prob.N + 1, 3))
    U = np.zeros((prob.N, 3))
    with pytest.raises(ValueError, match="expected states of shape \\(51, 3\\)"):
        h.finish_trial(X[:-1], U)
    with pytest.raises(ValueError, match="expected controls of shape"):
        h.finish_trial(X, U[:, :2])
    bad = X.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        h.finish_trial(bad, U)
    h.finish_trial(X, U)
    policy = h.next_policy()
    with pytest.raises(ValueError, match="measured state at step 0"):
        policy(0, np.array([np.inf, 0.0, 0.0]))
    with pytest.raises(ValueError, match="time step"):
        policy(prob.N, np.zeros(3))
    with pytest.raises(ValueError, match="previous update"):
        offline_sweep(prob, model, X, U, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="alpha"):
        OnlineStep(prob, h.sweep, X, U, 1.5)
    with pytest.raises(ValueError, match="hessian"):
        Linearization(prob, model, X, U, hessian="newton")
    with pytest.raises(ValueError, match="U0: expected a feasible"):
        HILOC(prob, model, U0=np.full((prob.N, 3), 2.0))
    with pytest.raises(ValueError, match="alpha0"):
        HILOCSettings(alpha0=0.0)


def test_in_process_runner_drives_the_arm_fmu():
    """The runner applies a controller to the FMU directly (no wire): HIL-OC lowers the
    cost on the plant with the inexact model, and its controls stay in the box."""
    from fmus.runtime import ArmFMU
    from harness.config import Config

    cfg = Config().with_overrides(task={"T": 0.5}, method={"max_trials": 4})
    prob, model = cfg.make_problem(), cfg.make_model()
    with ArmFMU(step=prob.dt) as fmu:
        h = HILOC(prob, model, settings=cfg.hiloc_settings())
        trials = run_method(h, fmu, prob)
    costs = [o.cost for _, _, o in trials]
    assert h.cost_ref < costs[0]
    assert all(np.all(np.abs(U) <= 0.2) for _, U, _ in trials)


@pytest.mark.parametrize("scalar", [True, False])      # Python floats (small n m) or numpy
@pytest.mark.parametrize("scale", [0.0, 0.05, 3.0])   # none, some, most bounds active
def test_the_online_step_is_the_exact_qp_solution_active_bounds_or_not(scale, scalar, monkeypatch):
    """OnlineStep answers from the unconstrained step when it is inside the box and from
    the QP otherwise: either way the box QP's exact minimiser (piqp), and the updates it
    hands out are the steps it took."""
    import controller.hiloc as hiloc
    monkeypatch.setattr(hiloc, "SCALAR_MAX", 10 ** 6 if scalar else 0)
    rng = np.random.default_rng(11)
    _, prob, _ = small_lqr()
    N, m, n = prob.N, prob.m, prob.n
    A = rng.standard_normal((N, m, m))
    sweep = SweepData(H=A @ np.swapaxes(A, 1, 2) + np.eye(m), K=rng.standard_normal((N, m, n)),
                      h=rng.standard_normal((N, m)), P=np.zeros((N + 1, n, n)), p=np.zeros((N + 1, n)))
    X = rng.standard_normal((N + 1, n))
    U = 0.5 * rng.uniform(prob.lo, prob.hi, size=(N, m))
    step = OnlineStep(prob, sweep, X, U, 0.7)
    assert step.scalar == scalar
    active = 0
    applied = np.zeros((N, m))
    for j in range(N):
        x = X[j] + scale * rng.standard_normal(n)
        du = applied[j] = step(j, x) - U[j]
        f = 0.7 * (sweep.K[j] @ (x - X[j]) + sweep.h[j])
        ref = piqp_box(sweep.H[j], f, prob.lo - U[j], prob.hi - U[j])
        np.testing.assert_allclose(du, ref, atol=1e-7)
        active += bool(np.any(np.isclose(du, prob.lo - U[j]) | np.isclose(du, prob.hi - U[j])))
    np.testing.assert_allclose(step.updates, applied, atol=1e-14)
    if scale >= 3.0:
        assert active > N // 2
    with pytest.raises(ValueError, match=r"measured state at step 0: expected .*finite values"):
        step(0, np.full(n, np.nan))
    with pytest.raises(ValueError, match="measured state at step 1: expected"):
        step(1, np.zeros(n + 1))


def test_a_session_with_the_python_float_step_sends_the_same_frames_as_with_numpy(tmp_path, monkeypatch):
    """The arm's online step in Python floats (OnlineStep.scalar) rounds
    differently from the numpy one (1e-17): the torques on the wire are per-mille counts, so
    a session sends the same setpoint frames, measures the same states and costs."""
    import controller.hiloc as hiloc
    from harness.config import Config
    from harness.log.analyze import open_log
    from harness.session import Session

    def run(name, scalar_max):
        monkeypatch.setattr(hiloc, "SCALAR_MAX", scalar_max)
        cfg = Config().with_overrides(task={"T": 0.5}, method={"max_trials": 4},
                                      output={"dir": str(tmp_path), "name": name})
        log = open_log(Session(cfg, out=lambda *_: None).run().path)
        hot = [(f["id"][m], f["data"][m]) for f in log.iter_frames()
               for m in [np.isin(f["id"], (0x80, 0x181, 0x182, 0x183, 0x191, 0x192, 0x193, 0x201, 0x202, 0x203))]]
        return [t["summary"]["cost"] for t in log.trials()], hot, log.steps

    costs_np, hot_np, steps_np = run("numpy", 0)
    costs_py, hot_py, steps_py = run("python", hiloc.SCALAR_MAX)
    assert costs_py == costs_np and len(costs_py) == 4
    assert len(hot_py) == len(hot_np) and sum(len(i) for i, _ in hot_py) > 4 * 500 * 10
    for (ia, da), (ib, db) in zip(hot_np, hot_py):
        assert np.array_equal(ia, ib) and np.array_equal(da, db)
    du = max(np.abs(steps_np[t]["du"] - steps_py[t]["du"]).max() for t in steps_np)
    assert du < 1e-14
