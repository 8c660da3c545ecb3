"""The per-step box-constrained QP:  min 1/2 z'Hz + f'z  s.t.  lo <= z <= hi.

daqp (a dual active-set solver, like the paper's qpOASES) solves these exactly once the
active set is found; `BoxQP` keeps one daqp workspace and updates it in place, so a
solve reuses the previous active set (warm start) and allocates only the result.
Non positive definite Hessians are replaced by a modified Cholesky factorisation
(Gill, Murray and Wright), as the paper does; a PD Hessian is used unchanged.
"""
from __future__ import annotations

import daqp
import numpy as np


class QPError(RuntimeError):
    """The QP solver failed (the caller must treat this as a fault)."""


def modified_cholesky(A: np.ndarray) -> np.ndarray:
    """A + E = L D L' with E >= 0 diagonal, small where A is nearly PD (GMW81).

    Returns the positive definite L D L'. A itself is returned when it is PD.
    """
    A = np.asarray(A, float)
    A = 0.5 * (A + A.T)
    try:
        np.linalg.cholesky(A)
        return A
    except np.linalg.LinAlgError:
        pass
    m = A.shape[0]
    eps = np.finfo(float).eps
    gamma = np.abs(np.diag(A)).max()
    xi = np.abs(A - np.diag(np.diag(A))).max() if m > 1 else 0.0
    beta2 = max(gamma, xi / np.sqrt(m * m - 1) if m > 1 else 0.0, eps)
    delta = eps * max(gamma + xi, 1.0)
    L = np.eye(m)
    d = np.zeros(m)
    C = np.zeros((m, m))
    for j in range(m):
        C[j, j] = A[j, j] - np.dot(d[:j] * L[j, :j], L[j, :j])
        for i in range(j + 1, m):
            C[i, j] = A[i, j] - np.dot(d[:j] * L[i, :j], L[j, :j])
        theta = np.abs(C[j + 1:, j]).max() if j < m - 1 else 0.0
        d[j] = max(abs(C[j, j]), theta**2 / beta2, delta)
        L[j + 1:, j] = C[j + 1:, j] / d[j]
    return (L * d) @ L.T


def make_pd(H: np.ndarray) -> np.ndarray:
    """Batched: each (.., m, m) Hessian PD-ified by `modified_cholesky` where needed."""
    H = np.array(H, float)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    if H.ndim == 2:
        return modified_cholesky(H)
    try:
        np.linalg.cholesky(H)  # the common case: all PD, one cheap batched test
        return H
    except np.linalg.LinAlgError:
        pass
    bad = np.linalg.eigvalsh(H).min(axis=-1) <= 0
    for k in np.flatnonzero(bad.reshape(-1)):
        idx = np.unravel_index(k, bad.shape)
        H[idx] = modified_cholesky(H[idx])
    return H


def kkt_residual(H: np.ndarray, f: np.ndarray, lo: np.ndarray, hi: np.ndarray, z: np.ndarray) -> float:
    """Infinity norm of the projected-gradient residual z - clip(z - (Hz + f), lo, hi).

    Zero exactly at the solution of the box QP; also measures primal infeasibility.
    """
    g = H @ z + f
    return float(np.abs(z - np.clip(z - g, lo, hi)).max(initial=0.0))


class BoxQP:
    """A reusable daqp workspace for box QPs of one size m."""

    def __init__(self, m: int, tol: float = 1e-10):
        self.m = m
        self._model = daqp.Model()
        self._A = np.zeros((0, m))
        flag, _ = self._model.setup(np.eye(m), np.zeros(m), self._A, np.ones(m), -np.ones(m))
        if flag < 0:
            raise QPError(f"daqp setup failed with exit flag {flag}")
        self._model.settings = {"primal_tol": tol, "dual_tol": tol}

    def solve(self, H: np.ndarray, f: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The minimiser z; H must be symmetric positive definite (see make_pd)."""
        model = self._model
        if model.update(H=H, f=f, bupper=hi, blower=lo) < 0:
            raise QPError("daqp update failed (H not positive definite?)")
        z, _, flag, _ = model.solve()
        if flag < 1:
            raise QPError(f"daqp failed with exit flag {flag}")
        # daqp meets bounds to its tolerance; the box is hard (np.clip's wrapper costs 2 us)
        return np.minimum(np.maximum(z, lo, out=z), hi, out=z)


def solve_box_qp(H: np.ndarray, f: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 tol: float = 1e-10) -> np.ndarray:
    """One-shot exact box QP (dense, any size), H made PD if needed."""
    H = make_pd(H)
    m = len(f)
    z, _, flag, _ = daqp.solve(H, np.asarray(f, float), np.zeros((0, m)),
                               np.asarray(hi, float), np.asarray(lo, float),
                               primal_tol=tol, dual_tol=tol)
    if flag < 1:
        raise QPError(f"daqp failed with exit flag {flag}")
    return z
