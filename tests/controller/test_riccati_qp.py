"""The structured box QP against independent truth: the same QP condensed and solved by a
dense exact solver (daqp), KKT residuals from an independent adjoint pass."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from controller.boxqp import kkt_residual as dense_kkt, solve_box_qp
from controller.riccati_qp import LQP, RiccatiBoxQP, forward_affine, kkt_residual


def random_lqp(rng, N, n, m, box=1.0):
    """Time-varying dynamics with gaps, cross terms, a terminal cost; a PSD stage Hessian."""
    A = np.eye(n) + 0.3 * rng.normal(size=(N, n, n))
    B = rng.normal(size=(N, n, m))
    c = 0.1 * rng.normal(size=(N, n))
    G = rng.normal(size=(N, n + m, n + m))
    Hs = G @ np.swapaxes(G, 1, 2) + 0.1 * np.eye(n + m)     # [[Q S'], [S R]] PD
    Q, S, R = Hs[:, :n, :n], Hs[:, n:, :n], Hs[:, n:, n:]
    GN = rng.normal(size=(n, n))
    lb = -rng.uniform(0.05, box, size=(N, m))
    ub = rng.uniform(0.05, box, size=(N, m))
    return LQP(A, B, c, Q, S, R, rng.normal(size=(N, n)), rng.normal(size=(N, m)), GN @ GN.T,
               rng.normal(size=n), lb, ub)


def condensed(lqp, dx0):
    """(H, f) of the objective as 1/2 U'HU + f'U over the stacked controls."""
    N, n, m = lqp.shape
    G = np.zeros((N + 1, n, N * m))
    xf = np.zeros((N + 1, n))
    xf[0] = dx0
    for k in range(N):
        xf[k + 1] = lqp.A[k] @ xf[k] + lqp.c[k]
        G[k + 1] = lqp.A[k] @ G[k]
        G[k + 1, :, k * m:(k + 1) * m] += lqp.B[k]
    H = G[N].T @ lqp.QN @ G[N]
    f = G[N].T @ (lqp.QN @ xf[N] + lqp.qN)
    for k in range(N):
        E = np.zeros((m, N * m))
        E[:, k * m:(k + 1) * m] = np.eye(m)
        SG = E.T @ lqp.S[k] @ G[k]
        H += G[k].T @ lqp.Q[k] @ G[k] + SG + SG.T + E.T @ lqp.R[k] @ E
        f += G[k].T @ (lqp.Q[k] @ xf[k] + lqp.q[k]) + E.T @ (lqp.S[k] @ xf[k] + lqp.r[k])
    return 0.5 * (H + H.T), f


def dense_solution(lqp, dx0):
    H, f = condensed(lqp, dx0)
    lo, hi = lqp.lb.reshape(-1), lqp.ub.reshape(-1)
    z = solve_box_qp(H, f, lo, hi, tol=1e-12)
    assert dense_kkt(H, f, lo, hi, z) < 1e-9
    return z.reshape(lqp.lb.shape)


@st.composite
def instances(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    N, n, m = draw(st.integers(1, 12)), draw(st.integers(1, 4)), draw(st.integers(1, 3))
    lqp = random_lqp(rng, N, n, m, box=draw(st.sampled_from([0.2, 1.0, 100.0])))
    return lqp, draw(st.sampled_from([0.5, 3.0])) * rng.normal(size=n), rng


@settings(max_examples=120, deadline=None)
@given(instances())
def test_solution_is_the_dense_qp_optimum(inst):
    lqp, dx0, _ = inst
    sol = RiccatiBoxQP(lqp).solve(dx0)
    assert kkt_residual(lqp, dx0, sol.du) < 1e-9
    np.testing.assert_allclose(sol.du, dense_solution(lqp, dx0), atol=1e-7)
    np.testing.assert_allclose(sol.dx, lqp.rollout(dx0, sol.du), atol=1e-9)
    assert np.all(sol.du >= lqp.lb) and np.all(sol.du <= lqp.ub)
    # the multipliers: zero where free, the right sign at the bounds
    free = ~(sol.lower | sol.upper)
    assert np.all(sol.g[free] == 0) and np.all(sol.g[sol.lower] >= -1e-9) and np.all(sol.g[sol.upper] <= 1e-9)


@settings(max_examples=60, deadline=None)
@given(instances())
def test_projected_newton_globalisation_reaches_the_same_optimum(inst):
    lqp, dx0, _ = inst
    sol = RiccatiBoxQP(lqp, max_pdas=1).solve(dx0)   # PDAS gets one set, then the fallback
    assert kkt_residual(lqp, dx0, sol.du) < 1e-9
    np.testing.assert_allclose(sol.du, dense_solution(lqp, dx0), atol=1e-7)


@settings(max_examples=80, deadline=None)
@given(instances(), st.sampled_from([1e-3, 0.3, 3.0]))
def test_resolve_from_another_state_is_that_states_optimum(inst, scale):
    lqp, dx0, rng = inst
    qp = RiccatiBoxQP(lqp)
    qp.solve(dx0)
    qp.prepare_resolve()
    dx1 = dx0 + scale * rng.normal(size=len(dx0))
    sol = qp.resolve(dx1)
    assert kkt_residual(lqp, dx1, sol.du) < 1e-9
    np.testing.assert_allclose(sol.du, dense_solution(lqp, dx1), atol=1e-7)
    np.testing.assert_allclose(sol.dx, lqp.rollout(dx1, sol.du), atol=1e-8)


def test_resolve_keeps_the_active_set_when_it_stays_optimal_and_warm_start_is_one_set():
    rng = np.random.default_rng(3)
    lqp = random_lqp(rng, 30, 4, 2, box=0.3)
    dx0 = 2.0 * rng.normal(size=4)
    qp = RiccatiBoxQP(lqp)
    sol = qp.solve(dx0)
    assert sol.method == "pdas" and (sol.lower | sol.upper).any()
    again = RiccatiBoxQP(lqp).solve(dx0, sol.lower, sol.upper)
    assert again.iterations == 1                      # warm start from the optimal sets
    np.testing.assert_allclose(again.du, sol.du, atol=1e-12)
    near = qp.resolve(dx0 + 1e-6)
    assert near.method == "parametric" and near.iterations == 0
    assert kkt_residual(lqp, dx0 + 1e-6, near.du) < 1e-9


@pytest.mark.parametrize("N", [1, 2, 7, 49, 50, 101])
def test_blocked_forward_recursion_equals_the_plain_one(N):
    rng = np.random.default_rng(N)
    M = rng.normal(size=(N, 3, 3)) / 2
    D = rng.normal(size=(N, 3, 2))
    X0 = rng.normal(size=(3, 2))
    ref = [X0]
    for k in range(N):
        ref.append(M[k] @ ref[-1] + D[k])
    np.testing.assert_allclose(forward_affine(M, D, X0), np.array(ref), rtol=1e-12, atol=1e-12)


def test_bad_input_is_a_one_line_error():
    rng = np.random.default_rng(0)
    lqp = random_lqp(rng, 5, 2, 1)
    with pytest.raises(ValueError, match=r"lb <= ub, got lb\[2, 0\]"):
        LQP(lqp.A, lqp.B, lqp.c, lqp.Q, lqp.S, lqp.R, lqp.q, lqp.r, lqp.QN, lqp.qN,
            np.where(np.arange(5)[:, None] == 2, 1.0, lqp.lb), lqp.ub)
    with pytest.raises(ValueError, match=r"A: expected shape \(5, 2, 2\)"):
        LQP(lqp.A[:4], lqp.B, lqp.c, lqp.Q, lqp.S, lqp.R, lqp.q, lqp.r, lqp.QN, lqp.qN, lqp.lb, lqp.ub)
    with pytest.raises(ValueError, match="dx0: expected shape"):
        RiccatiBoxQP(lqp).solve(np.zeros(3))
    bad = np.array(lqp.R)
    bad[1] = -np.eye(1)
    lqp_bad = LQP(lqp.A, lqp.B, lqp.c, lqp.Q * 0, lqp.S * 0, bad, lqp.q, lqp.r, lqp.QN * 0, lqp.qN,
                  -np.ones((5, 1)), np.ones((5, 1)))
    from controller.boxqp import QPError
    with pytest.raises(QPError, match="stage 1 is not positive definite"):
        RiccatiBoxQP(lqp_bad).solve(np.zeros(2))
