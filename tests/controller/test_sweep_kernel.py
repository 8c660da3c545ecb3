"""The compiled sweep (controller.sweep_kernel, numba) against its Python reference
(controller.hiloc._sweep_python) on the arm and on synthetic cases that take every branch
(the box clamping, Hessians that are not positive definite, the eigenvalue floor, mu), and
its exact box QP against daqp."""
from __future__ import annotations

import numpy as np
import pytest

from controller import hiloc, sweep_kernel
from controller.boxqp import solve_box_qp
from controller.problem import ArmDiscreteModel, ArmReachProblem
from plants.arm import ArmModel
from plants.params import NOMINAL, X0

pytestmark = pytest.mark.skipif(not sweep_kernel.HAVE_NUMBA, reason="numba is not installed")
NAMES = ("P", "p", "H", "Qx", "Qxx", "qu", "qux", "quu", "dv0", "dv1")


def close(a, b, tol=1e-10):
    for name, x, y in zip(NAMES, a, b):
        x, y = np.asarray(x, float), np.asarray(y, float)
        scale = max(np.linalg.norm(y), 1e-300)
        assert np.linalg.norm(x - y) <= tol * scale, (name, np.linalg.norm(x - y) / scale)


def synthetic(seed, N=300, n=4, m=3, indefinite=0.3, box=0.05):
    rng = np.random.default_rng(seed)
    L = np.empty((N, n + m, n + m))
    for k in range(N):
        M = rng.standard_normal((n + m, n + m))
        S = M @ M.T / (n + m) + 0.1 * np.eye(n + m)
        if rng.uniform() < indefinite:     # a stage Hessian whose Quu is not PD
            S[n:, n:] -= 1.5 * np.eye(m)
        L[k] = S
    lg = rng.standard_normal((N, n + m))
    A = np.eye(n) + 0.05 * rng.standard_normal((N, n, n))
    B = 0.1 * rng.standard_normal((N, n, m))
    AB = np.ascontiguousarray(np.concatenate([A, B], axis=2))
    ABt = np.ascontiguousarray(AB.transpose(0, 2, 1))
    lo = -box * rng.uniform(0.5, 2.0, (N, m))
    return L, lg, AB, ABt, np.eye(n), np.zeros(n), lo, -lo


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("mu, rel", [(0.0, 0.0), (0.0, 0.1), (0.3, 0.1), (1e-3, 0.0)])
def test_synthetic_cases_take_every_branch_and_agree(seed, mu, rel):
    args = synthetic(seed) + (mu, rel)
    ref = hiloc._sweep_python(*args)
    got = sweep_kernel.sweep(*args)
    close(got[:10], ref[:10])
    # the branches were taken: steps whose full step left the box, Hessians made PD
    lb = args[6]
    H, qu = ref[2], ref[5]
    full = -np.linalg.solve(H, qu[..., None])[..., 0]
    assert np.mean(np.any((full < lb) | (full > -lb), axis=1)) > 0.3
    assert np.mean(np.linalg.eigvalsh(0.5 * (args[0][:, 4:, 4:] + args[0][:, 4:, 4:].transpose(0, 2, 1))).min(1) < 0) > 0.1


@pytest.mark.parametrize("mu, h_floor", [(0.0, 0.0), (0.3, 0.1)])
def test_the_arm_sweep_agrees_along_a_trajectory(mu, h_floor):
    problem = ArmReachProblem.paper()
    model = ArmDiscreteModel(ArmModel(NOMINAL), problem.dt)
    rng = np.random.default_rng(1)
    t = np.arange(problem.N) * problem.dt
    U = 0.15 * np.sin(2 * np.pi * rng.uniform(0.3, 1.5, 3) * t[:, None] + rng.uniform(0, 6, 3))
    X = model.rollout(np.array(X0), U)
    sw = hiloc.RiccatiSweep(problem, model, X, U, h_floor=h_floor)
    sw.compiled = False
    a, la = sw.sweep(mu)
    ea = sw.expected.copy()
    sw.compiled = True
    b, lb = sw.sweep(mu)
    for x, y in ((b.H, a.H), (b.P, a.P), (b.p, a.p), (lb.qux, la.qux), (lb.qu, la.qu), (lb.qx, la.qx),
                 (lb.qxx, la.qxx), (sw.expected, ea)):
        assert np.linalg.norm(x - y) <= 1e-10 * np.linalg.norm(y)


@pytest.mark.parametrize("m", [1, 2, 3, 5])
def test_the_exact_box_qp_is_daqps_solution(m):
    rng = np.random.default_rng(m)
    sweep_kernel.sweep(*synthetic(0, N=2, m=m), 0.0, 0.0)     # compiled (and its QP with it)
    for _ in range(200):
        M = rng.standard_normal((m, m))
        H = M @ M.T + 0.05 * np.eye(m)
        f = rng.standard_normal(m)
        lo = -rng.uniform(0.05, 1.0, m)
        hi = rng.uniform(0.05, 1.0, m)
        z = sweep_kernel._box_qp(H, f, lo, hi)
        np.testing.assert_allclose(z, solve_box_qp(H, f, lo, hi), atol=1e-8)
