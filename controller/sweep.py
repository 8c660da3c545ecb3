"""Backward sweeps in discrete time: (12)-(13) and (19)-(20) for zero-order-hold controls.

Derivation (brief; the continuous-time originals are the paper's (8)-(22)).
Around a reference (x_k, u_k), k = 0..N-1, with A_k = dF/dx, B_k = dF/du of the model's
one-period map F and the derivatives of the running costs l_k, the local problem is

    min sum_k [l_x dx + l_u du + 1/2 dx'l_xx dx + du'l_ux dx + 1/2 du'l_uu du] + phi(dx_N)
    s.t. dx_{k+1} = A_k dx_k + B_k du_k,  dx_0 = 0,  lo - u_k <= du_k <= hi - u_k.

Its discrete Hamiltonian H_k = l_k + lam_{k+1}'(A_k dx_k + B_k du_k) gives the costate
lam_k = l_x + l_xx dx_k + l_xu du_k + A_k' lam_{k+1}, lam_N = phi_x + phi_xx dx_N. With
lam_k = P_k dx_k + p_k and dx_{k+1} = A_k dx_k + B_k du_k, matching terms gives the
discrete (12)-(13) / (19)-(20):

    P_k = l_xx,k + A_k' P_{k+1} A_k,                                   P_N = phi_xx
    p_k = l_x,k + A_k' p_{k+1} + (l_xu,k + A_k' P_{k+1} B_k) du_k,       p_N = phi_x

where du_k is the current update (Algorithm 1, coupled: the sweep must solve a QP per
step) or the previous trial's update du^{i-1} (Algorithm 2, decoupled: fully offline).
Minimising H_k over du_k with lam_{k+1} = P_{k+1}(A_k dx_k + B_k du_k) + p_{k+1} gives the
per-step QP (14)/(15)/(21):

    min_du 1/2 du' H_k du + alpha du' (K_k dx_k + h_k)
    H_k = l_uu,k + B_k' P_{k+1} B_k        ("ddp": the DDP Q-function Hessian, default)
    K_k = l_ux,k + B_k' P_{k+1} A_k,   h_k = l_u,k + B_k' p_{k+1}.

Dropping B'PB (lam_{k+1} taken as fixed) gives H_k = l_uu,k = L_uu dt ("literal"): the
gain K/H is then L_uu^-1 f_u' P, of the order of P, and chatters at dt = 0.1; with
B_k = f_u dt + O(dt^2) the "ddp" Hessian is L_uu dt + O(dt^2), so both tend to (21) as
dt -> 0. At a fixed point (du = 0, dx = 0) p is the exact adjoint of the discrete problem
and the QP's optimality is its KKT condition: the iterations converge to the exact
optimum of the discretised problem. Non-PD H_k are made PD by modified Cholesky.

Two options for problems where the paper's literal choice misbehaves (both leave the
fixed point unchanged: at du = 0, dx = 0 the QP's KKT condition involves only h):
- `h_floor`: raise H_k's eigenvalues to at least h_floor * its largest. On the arm, the
  straight start is a kinematic singularity, the Gauss-Newton P has rank 1 in the
  end-effector output, and the feedback H^-1 K acts through a direction whose zeros move
  into the right half-plane as soon as the plant has joint damping or stiffness the model
  lacks (viscous, Coulomb, cables): the closed loop grows at ~100 /s for every alpha.
  A floor of 0.1 turns the gain towards M^-1 J' (collocated) and the loop is stable.
- `coupling`: scale the (l_xu + A'PB) du^{i-1} term of (20). Over 4 s the Lyapunov P of
  the undamped arm model is ~10^4 times l_xx; the term then predicts a costate change the
  closed loop never produces (16x the gradient, pointing against it after trial 1), and
  every trial after the first is rejected; 0 drops it.

The P and p recursions are linear; they run as blocked backward scans (sequential over
~sqrt(N) blocks, vectorised within), since a Python loop over N = 4000 steps of 6x6
products would dominate the offline time.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from controller.boxqp import BoxQP, make_pd
from controller.method import Hessian

HESSIANS = tuple(h.value for h in Hessian)


class BackwardScan:
    """Solves y_k = c_k + A_k' y_{k+1} A_k (matrices) or c_k + A_k' y_{k+1} (vectors)
    backwards from y_N, for k = N-1..0, in blocks.

    Arrays are held step-major within blocks, shape (L, nb, ...), so that each of the L
    sequential steps works on one contiguous slab of all nb blocks at once.
    """

    def __init__(self, A: np.ndarray):
        N, n, _ = A.shape
        self.N, self.n = N, n
        L = max(1, math.isqrt(N))
        nb = -(-N // L)
        self.L, self.nb, self.pad = L, nb, nb * L - N
        self.A = self._blocks(A, np.eye(n))
        self.At = np.ascontiguousarray(np.swapaxes(self.A, -1, -2))
        # Psi[l, b]: transition from step l of block b to the block's end
        Psi = np.empty((L + 1, nb, n, n))
        Psi[L] = np.eye(n)
        for l in range(L - 1, -1, -1):
            np.matmul(Psi[l + 1], self.A[l], out=Psi[l])
        self.Psi = Psi[:L]
        self.PsiT = np.ascontiguousarray(np.swapaxes(self.Psi, -1, -2))

    def _blocks(self, c: np.ndarray, fill=None) -> np.ndarray:
        """(N, ...) -> (L, nb, ...), front-padded with `fill` (zeros by default)."""
        if self.pad:
            pad = np.zeros((self.pad,) + c.shape[1:]) if fill is None else np.broadcast_to(fill, (self.pad,) + c.shape[1:])
            c = np.concatenate([pad, c])
        c = np.asarray(c).reshape((self.nb, self.L) + c.shape[1:])
        return np.ascontiguousarray(np.swapaxes(c, 0, 1))

    def _unblock(self, y: np.ndarray, yN: np.ndarray) -> np.ndarray:
        flat = np.swapaxes(y, 0, 1).reshape((self.nb * self.L,) + y.shape[2:])
        return np.concatenate([flat[self.pad:], yN[None]])

    def matrix(self, C: np.ndarray, YN: np.ndarray) -> np.ndarray:
        """Y (N+1, n, n) with Y_k = C_k + A_k' Y_{k+1} A_k."""
        nb, L, n = self.nb, self.L, self.n
        Cb = self._blocks(C)
        loc = np.zeros((L + 1, nb, n, n))
        for l in range(L - 1, -1, -1):
            loc[l] = Cb[l] + self.At[l] @ loc[l + 1] @ self.A[l]
        end = np.empty((nb, n, n))
        end[-1] = YN
        for b in range(nb - 2, -1, -1):
            end[b] = loc[0, b + 1] + self.PsiT[0, b + 1] @ end[b + 1] @ self.Psi[0, b + 1]
        ends = np.broadcast_to(end, (L, nb, n, n))
        Y = loc[:L] + self.PsiT @ np.ascontiguousarray(ends) @ self.Psi
        return self._unblock(Y, YN)

    def vector(self, c: np.ndarray, yN: np.ndarray) -> np.ndarray:
        """y (N+1, n) with y_k = c_k + A_k' y_{k+1}."""
        nb, L, n = self.nb, self.L, self.n
        cb = self._blocks(c)
        loc = np.zeros((L + 1, nb, n, 1))
        for l in range(L - 1, -1, -1):
            loc[l, :, :, 0] = cb[l] + (self.At[l] @ loc[l + 1])[..., 0]
        end = np.empty((nb, n))
        end[-1] = yN
        for b in range(nb - 2, -1, -1):
            end[b] = loc[0, b + 1, :, 0] + self.PsiT[0, b + 1] @ end[b + 1]
        ends = np.ascontiguousarray(np.broadcast_to(end[:, :, None], (L, nb, n, 1)))
        y = (loc[:L] + self.PsiT @ ends)[..., 0]
        return self._unblock(y, yN)


@dataclass
class SweepData:
    """Per step k = 0..N-1, what the per-step QP needs: b_k(dx) = K_k dx + h_k."""

    H: np.ndarray   # (N, m, m), positive definite
    K: np.ndarray   # (N, m, n)
    h: np.ndarray   # (N, m)
    P: np.ndarray   # (N+1, n, n)
    p: np.ndarray   # (N+1, n)


def floor_eigenvalues(H: np.ndarray, rel: float) -> np.ndarray:
    """Each H_k with its eigenvalues raised to at least rel * its largest one."""
    w, V = np.linalg.eigh(H)
    w = np.maximum(w, rel * w[..., -1:])
    return (V * w[..., None, :]) @ np.swapaxes(V, -1, -2)


class Linearization:
    """Model and cost derivatives along one reference, and the P recursion (which does
    not depend on the control update)."""

    def __init__(self, problem, model, X: np.ndarray, U: np.ndarray, hessian: str = "ddp",
                 h_floor: float = 0.0):
        if hessian not in HESSIANS:
            raise ValueError(f"hessian: expected one of {HESSIANS}, got {hessian!r}")
        if not 0.0 <= h_floor <= 1.0:
            raise ValueError(f"h_floor: expected a value in [0, 1], got {h_floor}")
        X, U = problem.check_trajectory(X, U, "reference")
        self.X, self.U = X, U
        self.A, self.B = model.jacobians(X, U)
        self.d = problem.stage_derivs(X[:-1], U)
        self.phix, phixx = problem.terminal_derivs(X[-1])
        self.scan = BackwardScan(self.A)
        self.P = self.scan.matrix(self.d.lxx, phixx)
        self.PB = self.P[1:] @ self.B                                     # P_{k+1} B_k
        PBt = np.swapaxes(self.PB, -1, -2)
        H = self.d.luu + self.B.swapaxes(-1, -2) @ self.PB if hessian == Hessian.DDP else self.d.luu
        self.H = floor_eigenvalues(make_pd(H), h_floor) if h_floor > 0 else make_pd(H)
        self.K = self.d.lux + PBt @ self.A

    def coupling(self, dU: np.ndarray) -> np.ndarray:
        """(l_xu + A'P B) du per step, shape (N, n)."""
        Pdu = (self.PB @ dU[..., None])[..., 0]
        return (np.einsum("kmn,km->kn", self.d.lux, dU)
                + (np.swapaxes(self.A, -1, -2) @ Pdu[..., None])[..., 0])

    def decoupled(self, dU: np.ndarray, coupling: float = 1.0) -> SweepData:
        """Algorithm 2's offline sweep (19)-(20) with the previous update dU (scaled by
        `coupling`: 1 is the paper's (20), 0 drops the term)."""
        c = self.d.lx if coupling == 0 else self.d.lx + self.coupling(coupling * dU)
        p = self.scan.vector(c, self.phix)
        h = self.d.lu + (np.swapaxes(self.B, -1, -2) @ p[1:, :, None])[..., 0]
        return SweepData(self.H, self.K, h, self.P, p)

    def coupled(self, dX: np.ndarray, alpha: float, lo: np.ndarray, hi: np.ndarray,
                qp: BoxQP | None = None) -> tuple[np.ndarray, SweepData]:
        """Algorithm 1's backward pass: (12)-(13) with the QP (15) solved at every step
        along dX (the previous iteration's state change). Returns (dU, sweep)."""
        N, n = self.U.shape[0], self.A.shape[1]
        qp = qp or BoxQP(self.U.shape[1])
        d, A, B, PB, K, H = self.d, self.A, self.B, self.PB, self.K, self.H
        At, Bt, lux_t = np.swapaxes(A, -1, -2), np.swapaxes(B, -1, -2), np.swapaxes(d.lux, -1, -2)
        lb, ub = lo - self.U, hi - self.U
        dU = np.empty_like(self.U)
        p = np.empty((N + 1, n))
        p[N] = self.phix
        h = np.empty_like(self.U)
        bfb = (K @ dX[:N, :, None])[..., 0]
        for k in range(N - 1, -1, -1):
            h[k] = d.lu[k] + Bt[k] @ p[k + 1]
            du = qp.solve(H[k], alpha * (bfb[k] + h[k]), lb[k], ub[k])
            dU[k] = du
            p[k] = d.lx[k] + At[k] @ (p[k + 1] + PB[k] @ du) + lux_t[k] @ du
        return dU, SweepData(H, K, h, self.P, p)
