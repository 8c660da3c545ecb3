"""The cLQR solved directly: one box-constrained QP in all N*m controls (condensed).

This is the exact optimum of the discretised problem that the iterative methods are
measured against (I_opt), with its KKT residual.
"""
from __future__ import annotations

import numpy as np

from controller.boxqp import kkt_residual, solve_box_qp


def condense(Ad: np.ndarray, Bd: np.ndarray, N: int):
    """X = Phi x0 + Gamma U for the stacked states x_0..x_N (rows), U = u_0..u_{N-1}."""
    n, m = Bd.shape
    Phi = np.empty((N + 1, n, n))
    Phi[0] = np.eye(n)
    for k in range(N):
        Phi[k + 1] = Ad @ Phi[k]
    Gamma = np.zeros((N + 1, n, N, m))
    for k in range(1, N + 1):
        # x_k = sum_{j<k} Ad^{k-1-j} Bd u_j
        for j in range(k):
            Gamma[k, :, j, :] = Phi[k - 1 - j] @ Bd
    return Phi, Gamma.reshape((N + 1) * n, N * m)


def lqr_qp(problem, Ad: np.ndarray, Bd: np.ndarray):
    """(H, f, const, Phi, Gamma) of the cLQR's cost as 1/2 U'HU + f'U + const."""
    N, n, m = problem.N, problem.n, problem.m
    Phi, G = condense(Ad, Bd, N)
    Gx = G.reshape(N + 1, n, N * m)[:N]           # x_0..x_{N-1}
    x_free = Phi[:N] @ problem.x0                  # (N, n)
    Qd, Sd, Rd = problem.Qd, problem.Sd, problem.Rd
    Gq = np.einsum("ij,kjc->kic", Qd, Gx)
    H = np.einsum("kia,kib->ab", Gx, Gq, optimize=True)
    H += np.kron(np.eye(N), Rd)
    # cross terms u_k' Sd x_k
    SG = np.einsum("ij,kjc->kic", Sd, Gx).reshape(N * m, N * m)   # row block k: Sd Gx_k
    H += SG + SG.T
    f = np.einsum("ki,kic->c", x_free @ Qd, Gx, optimize=True) + (x_free @ Sd.T).reshape(-1)
    const = 0.5 * np.einsum("ki,ij,kj->", x_free, Qd, x_free, optimize=True)
    return 0.5 * (H + H.T), f, const


def solve_lqr_direct(problem, Ad: np.ndarray, Bd: np.ndarray):
    """(U_opt (N, m), I_opt, kkt_residual)."""
    H, f, const = lqr_qp(problem, Ad, Bd)
    lo = np.tile(problem.lo, problem.N)
    hi = np.tile(problem.hi, problem.N)
    z = solve_box_qp(H, f, lo, hi)
    cost = 0.5 * z @ H @ z + f @ z + const
    return z.reshape(problem.N, problem.m), float(cost), kkt_residual(H, f, lo, hi, z)
