"""Linear plants for the paper's Section V benchmark, eq. (23)-(25).

True plant x' = A x + B u with A = V^T diag(lambda) V (V random orthogonal from a seed,
eigenvalues uniformly spaced in a range); the inexact model is (A + s I, (1 - s) B).
Discretisation under zero-order hold is exact, for the dynamics and for the cost
1/2 int (x'Qx + u'Ru) dt over each period (Van Loan's block exponential).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm


def random_orthogonal(n: int, seed: int) -> np.ndarray:
    """Haar-distributed orthogonal matrix (QR of a Gaussian with the sign fix)."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.standard_normal((n, n)))
    return q * np.sign(np.diag(r))


@dataclass(frozen=True)
class LTISystem:
    """Continuous-time x' = A x + B u."""

    A: np.ndarray
    B: np.ndarray

    def __post_init__(self):
        A, B = np.asarray(self.A, float), np.asarray(self.B, float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A: expected a square matrix, got shape {A.shape}")
        if B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"B: expected shape ({A.shape[0]}, m), got {B.shape}")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    def discretize(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH: x_{k+1} = Ad x_k + Bd u_k."""
        n, m = self.n, self.m
        blk = np.zeros((n + m, n + m))
        blk[:n, :n] = self.A
        blk[:n, n:] = self.B
        E = expm(blk * dt)
        return E[:n, :n], E[:n, n:]

    def discretize_cost(self, Q: np.ndarray, R: np.ndarray, dt: float):
        """Exact ZOH cost of one period: 1/2 z' W z with z = (x_k, u_k).

        Returns (Qd, Sd, Rd) so that the period's cost is
        1/2 x'Qd x + u'Sd x + 1/2 u'Rd u.
        """
        n, m = self.n, self.m
        F = np.zeros((n + m, n + m))
        F[:n, :n] = self.A
        F[:n, n:] = self.B
        W = np.zeros((n + m, n + m))
        W[:n, :n] = Q
        W[n:, n:] = R
        # Van Loan: expm([[-F', W], [0, F]] dt) = [[., G12], [0, G22]], int e^{F't} W e^{Ft} = G22' G12
        big = np.zeros((2 * (n + m), 2 * (n + m)))
        big[: n + m, : n + m] = -F.T
        big[: n + m, n + m:] = W
        big[n + m:, n + m:] = F
        E = expm(big * dt)
        Wd = E[n + m:, n + m:].T @ E[: n + m, n + m:]
        Wd = 0.5 * (Wd + Wd.T)
        return Wd[:n, :n], Wd[n:, :n], Wd[n:, n:]

    def simulate(self, x0: np.ndarray, U: np.ndarray, dt: float) -> np.ndarray:
        """States x_0..x_N under ZOH controls U (N, m), exact."""
        Ad, Bd = self.discretize(dt)
        X = np.empty((len(U) + 1, self.n))
        X[0] = x0
        for k, u in enumerate(U):
            X[k + 1] = Ad @ X[k] + Bd @ u
        return X


@dataclass(frozen=True)
class LTIFamily:
    """The Section V family: a true system and its inexact models indexed by s."""

    true: LTISystem

    @classmethod
    def make(cls, n: int = 20, m: int | None = None, eig_range: tuple[float, float] = (-0.25, 0.25),
             seed: int = 0, B: np.ndarray | None = None) -> "LTIFamily":
        m = n if m is None else m
        lo, hi = eig_range
        if not lo <= hi:
            raise ValueError(f"eig_range: expected lo <= hi, got {eig_range}")
        V = random_orthogonal(n, seed)
        lam = np.linspace(lo, hi, n)
        A = V.T @ np.diag(lam) @ V
        A = 0.5 * (A + A.T)  # symmetric by construction; remove round-off asymmetry
        if B is None:
            if m != n:
                raise ValueError(f"B: default is the identity, which needs m = n; got n={n}, m={m}")
            B = np.eye(n)
        return cls(LTISystem(A, np.asarray(B, float)))

    def model(self, s: float) -> LTISystem:
        """The inexact model (24)-(25): A + s I, (1 - s) B."""
        return LTISystem(self.true.A + s * np.eye(self.true.n), (1.0 - s) * self.true.B)
