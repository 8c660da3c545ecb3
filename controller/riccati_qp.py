"""Box-constrained linear-quadratic OCPs, solved exactly with one Riccati recursion per
active set.

    min  sum_k 1/2 dx'Q dx + du'S dx + 1/2 du'R du + q'dx + r'du  +  1/2 dx_N'Q_N dx_N + q_N'dx_N
    s.t. dx_{k+1} = A_k dx_k + B_k du_k + c_k,   dx_0 given,   lb_k <= du_k <= ub_k

This is the QP of one Gauss-Newton SQP iteration of an OCP with box-constrained controls
(controller.rti), and the cLQR subproblem (4)-(7) of Algorithm 1 (controller.baselines).

Method: primal-dual active set (PDAS; Hintermueller, Ito and Kunisch 2003) in the limit
of a small complementarity constant c: a bound stays active while its multiplier has the
right sign, a free control becomes active when it leaves its box. For a fixed active set
the QP is an equality-constrained LQ problem: the fixed controls are constants, and one
Riccati recursion over the free ones (a Cholesky of the free block of R + B'PB per stage)
gives its exact solution, the affine feedback du_k = K_k dx_k + k_k, and the multipliers
of the active bounds as affine functions of dx_k (the reduced gradient
g_k = R du + S dx + r + B' lambda_{k+1}, lambda_{k+1} = P_{k+1} dx_{k+1} + p_{k+1}). PDAS
stops when the sets repeat: then the KKT conditions hold to rounding. Its cost is one
backward and one forward pass per iteration; a warm start (the previous active set) needs
one or two. PDAS can cycle on problems far from M-matrix structure; a repeated set or the
iteration cap switches to a projected Newton method (Bertsekas 1982: Newton on the free
controls by the same Riccati recursion, Armijo search along the projection arc), which
converges globally and identifies the active set in finitely many steps; a final PDAS
solve from its active set confirms it.

The recursion works on homogeneous coordinates, so that one (m+n+1)-square matrix per
stage carries the Hessian, the gradient and the dynamics' offset: with y = (du, dx, 1),
the stage cost is 1/2 y'H_k y and (dx_{k+1}, 1) = M_k y. The value function is
V_k(dx) = 1/2 (dx, 1)' Pa_k (dx, 1).

Parametric re-solve (`resolve`): for a fixed active set, the solution and the multipliers
are affine in dx_0. After a solve, `resolve(dx0')` first evaluates that affine map at the
new dx_0 (vectorised over the horizon: no recursion) and checks primal and dual
feasibility; only if the active set changes does it run PDAS, whose backward passes then
restart at the latest stage whose set changed (the stages after it keep their factors).
This is the feedback phase of the real-time iteration: everything else is preparation.
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
from scipy.linalg import lapack

from controller.boxqp import QPError

_dposv = lapack.dposv


def _finite(name: str, a, shape) -> np.ndarray:
    a = np.asarray(a, float)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, got NaN or infinity")
    return a


def forward_affine(M: np.ndarray, D: np.ndarray, X0: np.ndarray) -> np.ndarray:
    """X_{k+1} = M_k X_k + D_k for k = 0..N-1 from X0 (n, p), as (N+1, n, p).

    In blocks of ~sqrt(N) steps: sequential over the steps of a block (vectorised over the
    blocks), then over the blocks' starts; a Python loop of N small products would
    dominate the solver's time."""
    N, n, _ = M.shape
    p = X0.shape[1]
    L = max(1, math.isqrt(N))
    nb = -(-N // L)
    pad = nb * L - N
    if pad:   # identity steps at the end keep the blocks full and leave X_N unchanged
        M = np.concatenate([M, np.broadcast_to(np.eye(n), (pad, n, n))])
        D = np.concatenate([D, np.zeros((pad, n, p))])
    Mb = M.reshape(nb, L, n, n)
    Db = D.reshape(nb, L, n, p)
    z = np.zeros((nb, L, n, p))          # each block from a zero start ...
    T = np.empty((nb, L, n, n))          # ... and its transition from the block's start
    T[:, 0] = np.eye(n)
    for l in range(L - 1):
        z[:, l + 1] = Mb[:, l] @ z[:, l] + Db[:, l]
        T[:, l + 1] = Mb[:, l] @ T[:, l]
    end_T = Mb[:, L - 1] @ T[:, L - 1]
    end_z = Mb[:, L - 1] @ z[:, L - 1] + Db[:, L - 1]
    starts = np.empty((nb + 1, n, p))
    starts[0] = X0
    for b in range(nb):
        starts[b + 1] = end_T[b] @ starts[b] + end_z[b]
    X = T @ starts[:nb, None] + z
    return np.concatenate([X.reshape(nb * L, n, p), starts[nb:]])[:N + 1]


@dataclass
class LQP:
    """A box-constrained LQ problem in deviations (see the module docstring)."""

    A: np.ndarray    # (N, n, n)
    B: np.ndarray    # (N, n, m)
    c: np.ndarray    # (N, n)  gaps (multiple shooting); zero in single shooting
    Q: np.ndarray    # (N, n, n)
    S: np.ndarray    # (N, m, n)
    R: np.ndarray    # (N, m, m)
    q: np.ndarray    # (N, n)
    r: np.ndarray    # (N, m)
    QN: np.ndarray   # (n, n)
    qN: np.ndarray   # (n,)
    lb: np.ndarray   # (N, m)
    ub: np.ndarray   # (N, m)

    def __post_init__(self):
        B = np.asarray(self.B, float)
        if B.ndim != 3:
            raise ValueError(f"B: expected shape (N, n, m), got {B.shape}")
        N, n, m = B.shape
        if N < 1:
            raise ValueError("LQP: expected at least one stage")
        self.A = _finite("A", self.A, (N, n, n))
        self.B = _finite("B", B, (N, n, m))
        self.c = _finite("c", self.c, (N, n))
        self.Q = _finite("Q", self.Q, (N, n, n))
        self.S = _finite("S", self.S, (N, m, n))
        self.R = _finite("R", self.R, (N, m, m))
        self.q = _finite("q", self.q, (N, n))
        self.r = _finite("r", self.r, (N, m))
        self.QN = _finite("QN", self.QN, (n, n))
        self.qN = _finite("qN", self.qN, (n,))
        self.lb = _finite("lb", np.array(np.broadcast_to(self.lb, (N, m))), (N, m))
        self.ub = _finite("ub", np.array(np.broadcast_to(self.ub, (N, m))), (N, m))
        if np.any(self.lb > self.ub):
            k, i = np.argwhere(self.lb > self.ub)[0]
            raise ValueError(f"LQP bounds: expected lb <= ub, got lb[{k}, {i}] = {self.lb[k, i]} "
                             f"> ub[{k}, {i}] = {self.ub[k, i]}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.B.shape

    def rollout(self, dx0: np.ndarray, du: np.ndarray) -> np.ndarray:
        """dx (N+1, n) of the dynamics under du."""
        N, n, _ = self.shape
        dx = np.empty((N + 1, n))
        dx[0] = dx0
        Bu = np.einsum("kij,kj->ki", self.B, du) + self.c
        for k in range(N):
            dx[k + 1] = self.A[k] @ dx[k] + Bu[k]
        return dx

    def objective(self, dx: np.ndarray, du: np.ndarray) -> float:
        x, u = dx[:-1], du
        return float(0.5 * np.einsum("ki,kij,kj->", x, self.Q, x) + np.einsum("ki,kij,kj->", u, self.S, x)
                     + 0.5 * np.einsum("ki,kij,kj->", u, self.R, u) + np.einsum("ki,ki->", self.q, x)
                     + np.einsum("ki,ki->", self.r, u)
                     + 0.5 * dx[-1] @ self.QN @ dx[-1] + self.qN @ dx[-1])

    def gradient(self, dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        """The reduced gradient d objective / d du (N, m) along (dx, du) by the adjoint
        recursion: independent of the Riccati factors (used to verify and to globalise)."""
        N, n, _ = self.shape
        lam = self.QN @ dx[N] + self.qN
        g = np.empty_like(du)
        Sx = np.einsum("kij,kj->ki", self.S, dx[:-1])
        Ru = np.einsum("kij,kj->ki", self.R, du)
        lx = np.einsum("kij,kj->ki", self.Q, dx[:-1]) + np.einsum("kji,kj->ki", self.S, du) + self.q
        for k in range(N - 1, -1, -1):
            g[k] = Ru[k] + Sx[k] + self.r[k] + self.B[k].T @ lam
            lam = lx[k] + self.A[k].T @ lam
        return g


def kkt_residual(lqp: LQP, dx0: np.ndarray, du: np.ndarray) -> float:
    """|du - clip(du - g, lb, ub)|_inf with g from an independent rollout and adjoint pass:
    zero exactly at the QP's solution (and positive for an infeasible du)."""
    dx = lqp.rollout(dx0, du)
    g = lqp.gradient(dx, du)
    return float(np.abs(du - np.clip(du - g, lqp.lb, lqp.ub)).max(initial=0.0))


@dataclass
class LQSolution:
    du: np.ndarray        # (N, m)
    dx: np.ndarray        # (N+1, n)
    g: np.ndarray         # (N, m) multipliers of the bounds: the reduced gradient, 0 where free
    lower: np.ndarray     # (N, m) bool: at lb
    upper: np.ndarray     # (N, m) bool: at ub
    iterations: int       # active sets tried (Riccati factorisations, full or partial)
    method: str           # "parametric", "pdas", "projected newton"
    stages: int = 0       # stages refactorised in total (N per full recursion)


CONFIRM_SETS = 8   # PDAS sets allowed to confirm the projected Newton point


class RiccatiBoxQP:
    """The solver for one LQP (its data fixed, dx_0 free): `solve`, then `resolve` for
    other initial states (see the module docstring)."""

    def __init__(self, lqp: LQP, max_pdas: int = 40, max_newton: int = 200, tol: float = 1e-11):
        self.lqp = lqp
        N, n, m = lqp.shape
        self.N, self.n, self.m = N, n, m
        self.max_pdas, self.max_newton = max_pdas, max_newton
        s = m + n + 1
        # stage Hessians in y = (du, dx, 1) and the dynamics (dx_{k+1}, 1) = M y
        H = np.zeros((N, s, s))
        H[:, :m, :m] = lqp.R
        H[:, :m, m:m + n] = lqp.S
        H[:, m:m + n, :m] = np.swapaxes(lqp.S, 1, 2)
        H[:, m:m + n, m:m + n] = lqp.Q
        H[:, :m, -1] = H[:, -1, :m] = lqp.r
        H[:, m:m + n, -1] = H[:, -1, m:m + n] = lqp.q
        self.H = 0.5 * (H + np.swapaxes(H, 1, 2))
        M = np.zeros((N, n + 1, s))
        M[:, :n, :m] = lqp.B
        M[:, :n, m:m + n] = lqp.A
        M[:, :n, -1] = lqp.c
        M[:, n, -1] = 1.0
        self.M = M
        self.Mt = np.ascontiguousarray(np.swapaxes(M, 1, 2))
        PN = np.zeros((n + 1, n + 1))
        PN[:n, :n] = 0.5 * (lqp.QN + lqp.QN.T)
        PN[:n, n] = PN[n, :n] = lqp.qN
        self.Pa = np.empty((N + 1, n + 1, n + 1))
        self.Pa[N] = PN
        self.KK = np.zeros((N, m, n + 1))     # du_k = KK_k (dx_k, 1)
        self.W = np.zeros((N, m, n + 1))      # g_k = W_k (dx_k, 1), zero rows where free
        # the bound tolerances: rounding, not slack (relative to the data's scale)
        self.tol_u = tol * (1.0 + np.maximum(np.abs(lqp.lb), np.abs(lqp.ub)))
        self.tol_g = tol * (1.0 + np.abs(lqp.r) + np.abs(np.einsum("kii->ki", lqp.R)))
        self.fixed = np.zeros((N, m), bool)
        self.value = np.zeros((N, m))
        self.lower = np.zeros((N, m), bool)
        self.upper = np.zeros((N, m), bool)
        self._sol: LQSolution | None = None
        self._sens = None

    # ---- one equality-constrained LQ: controls in `fixed` held at `value` -------------
    def _backward(self, k_hi: int) -> None:
        """Riccati from stage k_hi down to 0 (stages > k_hi keep their factors)."""
        m, n = self.m, self.n
        H, M, Mt, Pa, KK, W = self.H, self.M, self.Mt, self.Pa, self.KK, self.W
        fixed, value = self.fixed, self.value
        any_fixed = fixed.any(axis=1)
        for k in range(k_hi, -1, -1):
            Z = Mt[k] @ (Pa[k + 1] @ M[k]) + H[k]
            Zuu = Z[:m, :m]
            Zus = Z[:m, m:]
            if not any_fixed[k]:
                _, sol, info = _dposv(Zuu, Zus)
                if info != 0:
                    raise QPError(f"Riccati QP: the reduced Hessian at stage {k} is not positive definite")
                K = -sol
                Wk = np.zeros((m, n + 1))
            else:
                f = ~fixed[k]
                K = np.zeros((m, n + 1))
                K[fixed[k], -1] = value[k, fixed[k]]
                if f.any():
                    rhs = Zus[f] + Zuu[f] @ K
                    _, sol, info = _dposv(Zuu[np.ix_(f, f)], rhs)
                    if info != 0:
                        raise QPError(f"Riccati QP: the reduced Hessian at stage {k} is not positive definite")
                    K[f] = -sol
                Wk = Zuu @ K + Zus
                Wk[f] = 0.0            # exactly zero by construction; rounding removed
            KK[k] = K
            W[k] = Wk
            P = Z[m:, m:] + Zus.T @ K + K.T @ Wk
            Pa[k] = 0.5 * (P + P.T)

    def _forward(self, dx0: np.ndarray, sens: bool = False):
        """(du, dx, g) of the current factors from dx0 (and the closed-loop transitions
        Phi_k = d dx_k / d dx_0 if `sens`)."""
        n = self.n
        K, k = self.KK[:, :, :n], self.KK[:, :, n]
        Acl = self.lqp.A + self.lqp.B @ K
        ccl = (self.lqp.B @ k[:, :, None])[:, :, 0] + self.lqp.c
        dx0 = np.asarray(dx0, float)
        if sens:   # columns: dx, then d dx / d dx_0
            D = np.zeros((self.N, n, n + 1))
            D[:, :, 0] = ccl
            Y = forward_affine(Acl, D, np.concatenate([dx0[:, None], np.eye(n)], axis=1))
            dx, Phi = Y[:, :, 0], Y[:, :, 1:]
        else:
            dx, Phi = forward_affine(Acl, ccl[:, :, None], dx0[:, None])[:, :, 0], None
        du = (K @ dx[:-1, :, None])[:, :, 0] + k
        g = (self.W[:, :, :n] @ dx[:-1, :, None])[:, :, 0] + self.W[:, :, n]
        return (du, dx, g, Phi) if sens else (du, dx, g)

    # ---- PDAS ----------------------------------------------------------------------------
    def _set_active(self, lower, upper) -> int:
        """Fix the controls of the sets at their bounds; returns the latest changed stage
        (-1: none)."""
        changed = np.flatnonzero(((lower != self.lower) | (upper != self.upper)).any(axis=1))
        self.lower, self.upper = lower, upper
        self.fixed = lower | upper
        self.value = np.where(lower, self.lqp.lb, np.where(upper, self.lqp.ub, 0.0))
        return int(changed[-1]) if len(changed) else -1

    def _update_sets(self, du, g):
        lqp = self.lqp
        free = ~(self.lower | self.upper)
        lower = (self.lower & (g >= -self.tol_g)) | (free & (du < lqp.lb - self.tol_u))
        upper = (self.upper & (g <= self.tol_g)) | (free & (du > lqp.ub + self.tol_u))
        return lower, upper

    def _pdas(self, dx0, k_hi: int, iterations: int, stages: int, budget: int | None = None):
        """PDAS from the current sets, whose factors are valid above stage k_hi, for at most
        `budget` sets (default max_pdas)."""
        seen = set()
        for _ in range(self.max_pdas if budget is None else budget):
            if k_hi >= 0:
                self._backward(k_hi)
                stages += k_hi + 1
            iterations += 1
            du, dx, g = self._forward(dx0)
            lower, upper = self._update_sets(du, g)
            if np.array_equal(lower, self.lower) and np.array_equal(upper, self.upper):
                du = np.where(self.lower, self.lqp.lb, np.where(self.upper, self.lqp.ub, du))
                return LQSolution(du, dx, g, self.lower.copy(), self.upper.copy(), iterations, "pdas", stages)
            key = lower.tobytes() + upper.tobytes()
            if key in seen:
                break   # a cycle
            seen.add(key)
            k_hi = self._set_active(lower, upper)
        return None

    # ---- projected Newton (the globalisation) --------------------------------------------
    def _projected_newton(self, dx0, z0: np.ndarray, iterations: int, stages: int):
        lqp = self.lqp
        lb, ub = lqp.lb, lqp.ub
        z = np.clip(z0, lb, ub)
        dx = lqp.rollout(dx0, z)
        J = lqp.objective(dx, z)
        for _ in range(self.max_newton):
            g = lqp.gradient(dx, z)
            res = np.abs(z - np.clip(z - g, lb, ub))
            if res.max(initial=0.0) <= self.tol_g.max():
                break
            eps = min(1e-3, float(res.max()))
            binding = ((z <= lb + eps) & (g > 0)) | ((z >= ub - eps) & (g < 0))
            # Newton point on the free controls, the binding ones held where they are
            self.fixed, self.value = binding, np.where(binding, z, 0.0)
            self._backward(self.N - 1)
            stages += self.N
            iterations += 1
            zn, _, _ = self._forward(dx0)
            d = zn - z
            alpha = 1.0
            while alpha > 1e-12:
                zt = np.clip(z + alpha * d, lb, ub)
                dxt = lqp.rollout(dx0, zt)
                Jt = lqp.objective(dxt, zt)
                if Jt <= J + 1e-4 * float(np.sum(g * (zt - z))):
                    break
                alpha *= 0.5
            else:
                break   # no decrease: z is optimal to rounding
            z, dx, J = zt, dxt, Jt
        # confirm by PDAS from the identified set (and get the factors for `resolve`)
        g = lqp.gradient(dx, z)
        tight = self.tol_u + 1e-9 * (ub - lb)
        lower = (z <= lb + tight) & (g > 0)
        upper = (z >= ub - tight) & (g < 0)
        self.lower = np.zeros_like(lower)
        self.upper = np.zeros_like(upper)
        self._set_active(lower, upper)
        # a few sets, whatever max_pdas: at a degenerate bound (g ~ 0) the tolerance that
        # identified the set and PDAS's own rule can differ by one set
        sol = self._pdas(dx0, self.N - 1, iterations, stages, budget=max(self.max_pdas, CONFIRM_SETS))
        if sol is None:
            raise QPError("Riccati QP: no convergence (PDAS cycled after projected Newton)")
        sol.method = "projected newton"
        return sol

    # ---- public --------------------------------------------------------------------------
    def solve(self, dx0, lower: np.ndarray | None = None, upper: np.ndarray | None = None) -> LQSolution:
        """The exact solution from dx0, PDAS warm-started from the sets (lower, upper)."""
        N, m = self.N, self.m
        dx0 = _finite("dx0", dx0, (self.n,))
        lower = np.zeros((N, m), bool) if lower is None else np.asarray(lower, bool).copy()
        upper = np.zeros((N, m), bool) if upper is None else np.asarray(upper, bool).copy()
        if lower.shape != (N, m) or upper.shape != (N, m):
            raise ValueError(f"active sets: expected shape ({N}, {m}), got {lower.shape} and {upper.shape}")
        upper &= ~lower
        self.lower = np.zeros((N, m), bool)
        self.upper = np.zeros((N, m), bool)
        self._set_active(lower, upper)
        sol = self._pdas(dx0, N - 1, 0, 0)
        if sol is None:
            sol = self._projected_newton(dx0, self.value, self.max_pdas, self.max_pdas * N)
        self._sol, self._sens = sol, None
        return sol

    def _sensitivity(self):
        """d(dx_k, du_k, g_k)/d dx_0 for the current active set (closed-loop transitions)."""
        if self._sens is None:
            n = self.n
            _, _, _, Phi = self._forward(self._sol.dx[0], sens=True)
            # stacked 2-D, so that applying them is one matrix-vector product each
            self._sens = (np.ascontiguousarray(Phi).reshape(-1, n),
                          (self.KK[:, :, :n] @ Phi[:-1]).reshape(-1, n),
                          (self.W[:, :, :n] @ Phi[:-1]).reshape(-1, n))
        return self._sens

    def prepare_resolve(self) -> None:
        """Precompute the affine maps `resolve` uses (no dependence on the new dx0)."""
        if self._sol is None:
            raise QPError("Riccati QP: resolve before solve")
        self._sensitivity()

    def resolve(self, dx0) -> LQSolution:
        """The exact solution from another dx0: the affine map of the last active set if it
        stays optimal, else PDAS from there (partial refactorisation)."""
        if self._sol is None:
            raise QPError("Riccati QP: resolve before solve")
        dx0 = _finite("dx0", dx0, (self.n,))
        base = self._sol
        Phi, D, E = self._sensitivity()
        d = dx0 - base.dx[0]
        du = base.du + (D @ d).reshape(base.du.shape)
        g = base.g + (E @ d).reshape(base.g.shape)
        free = ~(base.lower | base.upper)
        lqp = self.lqp
        ok = (not np.any(free & ((du < lqp.lb - self.tol_u) | (du > lqp.ub + self.tol_u)))
              and not np.any(base.lower & (g < -self.tol_g)) and not np.any(base.upper & (g > self.tol_g)))
        if ok:
            du = np.where(base.lower, lqp.lb, np.where(base.upper, lqp.ub, du))
            return LQSolution(du, base.dx + (Phi @ d).reshape(base.dx.shape), g, base.lower, base.upper, 0,
                              "parametric", 0)
        # the factors in self are base's: PDAS from the sets the affine point implies
        self.lower, self.upper = base.lower.copy(), base.upper.copy()
        self.fixed = self.lower | self.upper
        self.value = np.where(self.lower, lqp.lb, np.where(self.upper, lqp.ub, 0.0))
        lower, upper = self._update_sets(du, g)
        k_hi = self._set_active(lower, upper)
        sol = self._pdas(dx0, k_hi, 0, 0)
        if sol is None:
            sol = self._projected_newton(dx0, du, self.max_pdas, 0)
        self._sol, self._sens = sol, None
        return sol

    def gains(self) -> np.ndarray:
        """(N, m, n) feedback K_k of the last solution's active set (zero rows where fixed):
        du_k = du*_k + K_k (dx_k - dx*_k) while that set stays optimal."""
        return self.KK[:, :, :self.n].copy()
