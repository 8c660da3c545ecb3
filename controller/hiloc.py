"""Algorithm 2 (HIL-OC) as its two halves, and the iteration over trials.

- offline, between trials, along the *measured* trajectory of the reference (the last
  accepted trial): the model's derivatives and a backward sweep. Two sweeps (`sweep`):
  "paper" is the decoupled (19)-(20) with the previous update du^{i-1} (controller.sweep);
  "riccati" is the DDP backward pass of the same local problem (4)-(7): P is the Riccati
  value Hessian P_k = Q_xx - K' H^-1 K on the free controls (box-DDP, Tassa et al. 2014)
  instead of the Lyapunov sum (19). Both use the model only for A_k, B_k along the
  measured states and both have the same fixed point (at du = 0, dx = 0 the QP's KKT
  condition involves only h = l_u + B'p with p the adjoint). They differ in the step:
  with the Lyapunov P the per-step QP is a preconditioned gradient step whose feedback
  ignores that later controls will also move, and on the Section V cLQR the iteration's
  spectral radius is 0.87-0.99 even with the exact model; the Riccati pass makes the QP
  the exact minimiser of the local problem (one trial to the optimum of an exactly modelled
  unconstrained LQ problem): `hil bench lqr`, trials to 0.5 % at s = 0.5, 14 instead of
  more than 50. On the arm its gains need a Levenberg-Marquardt term (`mu0`, see
  `RiccatiSweep.sweep`), and alpha scales only the feedforward (`feedback` "full", the DDP
  line search): the Riccati value assumes the whole feedback, and with alpha scaling it
  the iteration stalled (measured: cost 6.3 to 3.0 in 5 trials, then every trial rejected
  down to alpha = 0.003).
- `OnlineStep`: per sample j, from the measured x_j, the box QP (21) for du_j and
  u_j = u_j^{i-1} + du_j (22). Everything but dx, one m x n product and the QP is
  precomputed, so the step is a few microseconds.

The iteration (`HILOC`) decides over trials with a step policy (controller.step_policy):
"paper" (halve alpha on a rejected trial; Algorithm 2's rule) or "trust" (a trust region
on alpha from the ratio of the measured to the predicted cost change, and a cap on the
decrease the Riccati pass expects from the next step). A trial whose
measured cost does not decrease is rejected: the reference stays; the sweep is reused,
except that its coupling term (20) with the previous update du^{i-1} is dropped
(`reset_coupling`, one extra offline sweep, no extra trial): that term extrapolates the
last update, and once a step has failed the extrapolation is what misleads. `stop_margin`
bounds a trial's risk: the policy asks its runner (`policy.stop`) to end a trial whose
running cost exceeds (1 + stop_margin) times the reference's; the runner then hands
`finish_trial` the steps it ran, and the trial is rejected. With `learning` the model's
uncertain parameters are re-identified after every trial from all trials so far
(controller.learning); the model is still used only for derivatives along the measured
trajectory. It stops when Algorithm 2's test holds (|dI| <= eps_I |I| and
sum_k ||du_k|| <= eps_u, on an accepted trial), when alpha falls below alpha_min
(Theorem 2's alpha* = 0), or when the trial budget is spent.

`replan` (off by default; not the paper's): trials 1..replan are not steps around the
reference but the model's own optimum (controller.replan: box-DDP on the model learned so
far, from the reference's applied controls) run with its Riccati feedback around the
model's predicted states. Accepted, like any trial, only when the measured cost decreases;
the step policy does not see it (its prediction is no step of the local model). With
`start = "model"` in the harness, trial 0 is Algorithm 1's optimum on the nominal model,
whose motion identifies the arm well enough that the replanned trial 1 is in the exact
model's basin (see controller/replan.py).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
import math

import numpy as np
from scipy.linalg import lapack

from controller import sweep_kernel
from controller.boxqp import BoxQP, make_pd
from controller.learning import default_learner
from controller.method import Hessian, TrialOutcome
from controller.step_policy import TAU0, AlphaPolicy, Report, StopRule, make_policy
from controller.sweep import Linearization, SweepData, floor_eigenvalues
from plants.fields import Settings, SettingError, choice, flag, number


class Feedback(StrEnum):
    AUTO = "auto"          # the policy's own: paper -> alpha, trust -> full
    ALPHA = "alpha"        # (21): alpha scales the feedback and the feedforward
    FULL = "full"          # the DDP line search: alpha scales the feedforward only


class Switch(StrEnum):
    AUTO = "auto"          # the policy's own: on with trust, off with paper
    ON = "on"
    OFF = "off"


class SweepKind(StrEnum):
    AUTO = "auto"          # the policy's own: paper -> (19)-(20), trust -> riccati
    PAPER = "paper"
    RICCATI = "riccati"


def offline_sweep(problem, model, X: np.ndarray, U: np.ndarray, dU: np.ndarray,
                  hessian: str = "ddp", h_floor: float = 0.0, coupling: float = 1.0) -> SweepData:
    """Sweep data along the measured (X, U) with the previous update dU."""
    dU = np.asarray(dU, float)
    if dU.shape != (problem.N, problem.m):
        raise ValueError(f"previous update: expected shape ({problem.N}, {problem.m}), got {dU.shape}")
    return Linearization(problem, model, X, U, hessian, h_floor).decoupled(dU, coupling)


# ---- the local quadratic model of a sweep, for predicted cost changes ---------------------

@dataclass
class LocalModel:
    """Q-function pieces per step along the reference, with V_k(dx) = p_k'dx + 1/2 dx'P_k dx
    the sweep's value: for any (P, p) with P_N = phi_xx, p_N = phi_x, summing the stage
    costs plus V_{k+1}(A dx + B du) - V_k(dx) over k gives the model's second-order change

        dI = sum_k qx'dx + qu'du + 1/2 dx'qxx dx + du'qux dx + 1/2 du'quu du

    with qx = Q_x - p_k, qxx = Q_xx - P_k (both zero for the paper sweep without coupling).
    Evaluated at the measured dx and the applied du, it needs no forward simulation."""

    qx: np.ndarray    # (N, n)
    qu: np.ndarray    # (N, m)
    qxx: np.ndarray   # (N, n, n)
    qux: np.ndarray   # (N, m, n)
    quu: np.ndarray   # (N, m, m)

    def predict(self, dX: np.ndarray, dU: np.ndarray) -> tuple[float, float]:
        """(first-order, second-order) predicted change over the steps of dU."""
        k = len(dU)
        dx = dX[:k]
        slope = float(np.einsum("ki,ki->", self.qx[:k], dx) + np.einsum("ki,ki->", self.qu[:k], dU))
        quad = (0.5 * np.einsum("ki,kij,kj->", dx, self.qxx[:k], dx)
                + np.einsum("ki,kij,kj->", dU, self.qux[:k], dx)
                + 0.5 * np.einsum("ki,kij,kj->", dU, self.quu[:k], dU))
        return slope, slope + float(quad)


def _t(a):
    return np.swapaxes(a, -1, -2)


def paper_local_model(lin: Linearization, sweep: SweepData) -> LocalModel:
    P, p = sweep.P, sweep.p
    return LocalModel(
        qx=lin.d.lx + (_t(lin.A) @ p[1:, :, None])[..., 0] - p[:-1],
        qu=sweep.h,
        qxx=lin.d.lxx + _t(lin.A) @ P[1:] @ lin.A - P[:-1],
        qux=lin.K,
        quu=lin.d.luu + _t(lin.B) @ lin.PB)


def regularised(H: np.ndarray, luu: np.ndarray, mu: float, h_floor: float) -> np.ndarray:
    """The QP Hessian: PD, plus mu l_uu (Levenberg-Marquardt, in the control cost's own
    metric: mu I would erase the weighting of the controls), eigenvalues floored."""
    if mu > 0:
        H = H + mu * luu
    H = make_pd(H)
    return floor_eigenvalues(H, h_floor) if h_floor > 0 else H


BOUND_TOL = 1e-9      # of the box's width: a QP solution this close to a bound is on it


def _sweep_python(L, lg, AB, ABt, phixx, phix, lb, ub, mu, rel):
    """The sweep's recursion in Python: the reference of controller.sweep_kernel (which
    returns the same tuple), and what runs without numba."""
    N, n = L.shape[0], phix.shape[0]
    m = L.shape[1] - n
    P = np.empty((N + 1, n, n))
    p = np.empty((N + 1, n))
    P[N], p[N] = phixx, phix
    H = np.empty((N, m, m))
    Qx_all, Qxx_all = np.empty((N, n)), np.empty((N, n, n))
    qu_all, qux_all, quu_all = np.empty((N, m)), np.empty((N, m, n)), np.empty((N, m, m))
    qp = BoxQP(m)
    mu_eye = mu * np.eye(m)
    dv0 = dv1 = 0.0
    # LAPACK through scipy's thin wrappers: the same routines as np.linalg (potrf,
    # syevd, gesv) at a quarter of the call overhead, which is what this loop pays
    potrf, syevd, gesv = lapack.dpotrf, lapack.dsyevd, lapack.dgesv
    for k in range(N - 1, -1, -1):
        Q = L[k] + (ABt[k] @ P[k + 1]) @ AB[k]
        q = lg[k] + ABt[k] @ p[k + 1]
        Qxx, Qux, Qx, Qu = Q[:n, :n], Q[n:, :n], q[:n], q[n:]
        S = Q[n:, n:]
        Quu = 0.5 * (S + S.T)
        if potrf(Quu)[1] != 0:     # make_pd: PD as it is, the common case
            Quu = make_pd(Quu)
        Hk = Quu + mu_eye if mu > 0 else Quu
        if rel > 0:                # floor_eigenvalues of one matrix
            w, V, info = syevd(Hk)
            if info != 0:
                raise np.linalg.LinAlgError(f"step {k}: eigenvalues did not converge")
            w = np.maximum(w, rel * w[-1])
            Hk = (V * w) @ V.T
        # the full step at dx = 0 decides which controls the box clamps
        rhs = np.empty((m, n + 1))
        rhs[:, 0], rhs[:, 1:] = Qu, Qux
        sol, info = gesv(Hk, rhs)[2:]
        if info != 0:
            raise np.linalg.LinAlgError(f"step {k}: singular QP Hessian")
        du = -sol[:, 0]
        lbk, ubk = lb[k], ub[k]
        if (du >= lbk).all() and (du <= ubk).all():
            Kf = -sol[:, 1:]
        else:
            du = qp.solve(Hk, Qu, lbk, ubk)
            # a control daqp leaves within its tolerance of a bound is clamped (no gain)
            tol = BOUND_TOL * (ubk - lbk)
            free = (du > lbk + tol) & (du < ubk - tol)
            Kf = np.zeros((m, n))
            if free.any():
                Kf[free] = -np.linalg.solve(Hk[np.ix_(free, free)], Qux[free])
        dv0 += du @ Qu
        dv1 += 0.5 * du @ Quu @ du
        KQ = Kf.T @ Quu
        Pk = Qxx + KQ @ Kf + Kf.T @ Qux + Qux.T @ Kf
        P[k] = 0.5 * (Pk + Pk.T)
        p[k] = Qx + KQ @ du + Kf.T @ Qu + Qux.T @ du
        H[k] = Hk
        Qx_all[k], Qxx_all[k] = Qx, Qxx
        qu_all[k], qux_all[k], quu_all[k] = Qu, Qux, Quu
    return P, p, H, Qx_all, Qxx_all, qu_all, qux_all, quu_all, dv0, dv1, 0


class RiccatiSweep:
    """The DDP backward pass (box-DDP) along a measured reference: model derivatives once,
    then `sweep(mu)` per regularisation (module docstring). `compiled`: the recursion in
    controller.sweep_kernel (numba) where it is installed, else `_sweep_python`."""

    compiled = True

    def __init__(self, problem, model, X: np.ndarray, U: np.ndarray, h_floor: float = 0.0):
        if not 0.0 <= h_floor <= 1.0:
            raise ValueError(f"h_floor: expected a value in [0, 1], got {h_floor}")
        X, U = problem.check_trajectory(X, U, "reference")
        self.problem, self.X, self.U, self.h_floor = problem, X, U, h_floor
        self.A, self.B = model.jacobians(X, U)
        self.d = problem.stage_derivs(X[:-1], U)
        self.phix, self.phixx = problem.terminal_derivs(X[-1])

    def sweep(self, mu: float = 0.0) -> tuple[SweepData, LocalModel]:
        """The sweep with the QP Hessian Q_uu + mu I. mu is a Levenberg-Marquardt term in
        the controls' own units, the same for every control: with a model that lacks the
        plant's damping and stiffness, the unregularised Riccati gains destabilise the loop
        (measured on the arm: every trial stopped, for any alpha), and a term relative to
        l_uu or to diag(Q_uu) does not bound the gains of the cheap controls (measured: the
        same)."""
        prob, d = self.problem, self.d
        A, B, U = self.A, self.B, self.U
        N, m = U.shape
        n = A.shape[1]
        # one (n+m)-square Q per step: [A B]' P [A B] plus the stage Hessian, in 3 products
        # (the loop is numpy-call bound: 4000 steps of 6x6 algebra)
        AB = np.concatenate([A, B], axis=2)
        ABt = np.ascontiguousarray(_t(AB))
        L = np.empty((N, n + m, n + m))
        L[:, :n, :n], L[:, n:, :n], L[:, n:, n:] = d.lxx, d.lux, d.luu
        L[:, :n, n:] = _t(d.lux)
        lg = np.concatenate([d.lx, d.lu], axis=1)
        lb, ub = prob.lo - U, prob.hi - U
        args = (L, lg, AB, ABt, np.ascontiguousarray(self.phixx, float), np.ascontiguousarray(self.phix, float),
                np.ascontiguousarray(lb), np.ascontiguousarray(ub), float(mu), float(self.h_floor))
        run = sweep_kernel.sweep if (self.compiled and sweep_kernel.available(m)) else _sweep_python
        P, p, H, Qx_all, Qxx_all, qu, qux, quu, dv0, dv1, _ = run(*args)
        lm = LocalModel(np.empty((N, n)), qu, np.empty((N, n, n)), qux, quu)
        lm.qx[:], lm.qxx[:] = Qx_all - p[:-1], Qxx_all - P[:-1]
        dv = np.array([dv0, dv1])
        self.expected = dv     # the full step's expected change: alpha dv[0] + alpha^2 dv[1]
        return SweepData(H, lm.qux, lm.qu, P, p), lm


# ---- one trial's policies ----------------------------------------------------------------

class OnlineStep:
    """u_j = policy(j, x_j) for one trial: QP (21) around the reference (X, U). With a
    `stop` rule, `self.stop` turns True once the running cost exceeds its limit."""

    def __init__(self, problem, sweep: SweepData, X: np.ndarray, U: np.ndarray, alpha: float,
                 stop: StopRule | None = None, feedback: float | None = None):
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha: expected a value in [0, 1], got {alpha}")
        # (21) scales the whole b(dx) by alpha; `feedback` = 1 keeps the gain whole and
        # scales only the feedforward h (the DDP line search)
        kscale = alpha if feedback is None else feedback
        self.N = problem.N
        self.alpha = alpha
        self.xref = np.ascontiguousarray(X[:-1])
        self.uref = np.ascontiguousarray(U)
        self.H = np.ascontiguousarray(sweep.H)
        self.aK = np.ascontiguousarray(kscale * sweep.K)
        self.ah = np.ascontiguousarray(alpha * sweep.h)
        self.lb = np.ascontiguousarray(problem.lo - U)
        self.ub = np.ascontiguousarray(problem.hi - U)
        self.qp = BoxQP(U.shape[1])
        # the unconstrained step -H^-1 f is the QP's minimiser whenever it is inside the box
        # (H is positive definite): one product instead of a QP solve on most steps
        self.Hinv = np.ascontiguousarray(np.linalg.inv(self.H))
        self.rule = stop
        self.stop = False          # the runner may end the trial after this step
        self.stopped_at: int | None = None
        n, m = self.xref.shape[1], self.uref.shape[1]
        self.scalar = n * m <= SCALAR_MAX
        if self.scalar:
            # small n m (the arm's 6 x 3): the step in Python floats, one affine map of the
            # measured state while inside the box, u = U_j - Hinv_j (aK_j (x - xref_j) + ah_j)
            # = G_j x + e_j; eight small numpy calls cost 3x more alone, and more still in a
            # session, where numpy's code is cold after the wire's Python
            G = -np.einsum("kab,kbc->kac", self.Hinv, self.aK)
            e = self.uref + np.einsum("kab,kb->ka", -self.Hinv, self.ah) - np.einsum("kab,kb->ka", G, self.xref)
            self._affine = _affine(n, m)
            self._steps = list(zip(G.reshape(self.N, -1).tolist(), e.tolist()))
            self._u_box = list(zip(np.asarray(problem.lo, float).tolist(), np.asarray(problem.hi, float).tolist()))
            self._rows = self.uref.tolist()     # u per step (U where no step ran)
        else:
            self.dU = np.zeros_like(self.uref)
            self._box = [list(zip(lo, hi)) for lo, hi in zip(self.lb.tolist(), self.ub.tolist())]

    @property
    def updates(self) -> np.ndarray:
        """du per step as applied (N, m; 0 where no step ran): for the next sweep and the log."""
        return np.array(self._rows, float) - self.uref if self.scalar else self.dU

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        if self.scalar:
            return self._scalar_step(j, x)
        if not 0 <= j < self.N:
            raise ValueError(f"time step: expected 0 <= j < {self.N}, got {j}")
        try:
            dx = x - self.xref[j]
        except ValueError:
            raise ValueError(f"measured state at step {j}: expected {self.xref.shape[1]} values, got {x}") from None
        s = dx @ dx
        if not s < math.inf:  # NaN or infinity in the measured state (one cheap test)
            raise ValueError(f"measured state at step {j}: expected finite values, got {x}")
        f = self.aK[j] @ dx + self.ah[j]
        du = self.Hinv[j] @ f
        np.negative(du, out=du)
        for v, (lo, hi) in zip(du.tolist(), self._box[j]):
            if not lo <= v <= hi:      # a bound is active: the QP decides
                du = self.qp.solve(self.H[j], f, self.lb[j], self.ub[j])
                break
        self.dU[j] = du
        u = self.uref[j] + du
        if self.rule is not None and not self.stop and self.rule.record(j, x, u):
            self.stop, self.stopped_at = True, j
        return u

    def _scalar_step(self, j: int, x) -> np.ndarray:
        """__call__ in Python floats: the same step, rounded differently (1e-17)."""
        if not 0 <= j < self.N:
            raise ValueError(f"time step: expected 0 <= j < {self.N}, got {j}")
        G, e = self._steps[j]
        try:
            u = self._affine(x.tolist() if type(x) is np.ndarray else x, G, e)
        except ValueError:
            raise ValueError(f"measured state at step {j}: expected {self.xref.shape[1]} values, got {x}") from None
        if not math.isfinite(sum(u)):
            raise ValueError(f"measured state at step {j}: expected finite values, got {x}")
        for v, (lo, hi) in zip(u, self._u_box):
            if not lo <= v <= hi:      # a bound is active: the QP decides
                dx = np.asarray(x, float) - self.xref[j]
                du = self.qp.solve(self.H[j], self.aK[j] @ dx + self.ah[j], self.lb[j], self.ub[j])
                u = self.uref[j] + du
                self._rows[j] = u.tolist()
                break
        else:
            self._rows[j] = u
            u = np.array(u)
        if self.rule is not None and not self.stop and self.rule.record(j, x, u):
            self.stop, self.stopped_at = True, j
        return u


SCALAR_MAX = 32    # n m at most: OnlineStep in Python floats (the arm: 6 x 3)


def _affine(n: int, m: int):
    """f(x, G, e) = G x + e for a list x of n floats, G flat (m n), e (m), as one unrolled
    Python expression (compiled once per size): no loop, no call per product."""
    key = (n, m)
    if key not in _AFFINE:
        rows = [" + ".join(f"G[{a * n + b}] * x{b}" for b in range(n)) + f" + e[{a}]" for a in range(m)]
        src = (f"def f(x, G, e):\n    {', '.join(f'x{b}' for b in range(n))}, = x\n"
               f"    return [{', '.join(rows)}]\n")
        scope: dict = {}
        exec(compile(src, f"<affine {n}x{m}>", "exec"), scope)
        _AFFINE[key] = scope["f"]
    return _AFFINE[key]


_AFFINE: dict = {}


class OpenLoop:
    """u_j = U[j]: the first trial of Algorithm 2 (u^0) and the FF baseline."""

    updates = None
    stop = False

    def __init__(self, U: np.ndarray):
        self.U = np.ascontiguousarray(U, dtype=float)
        self.N = len(self.U)

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        if not 0 <= j < self.N:
            raise ValueError(f"time step: expected 0 <= j < {self.N}, got {j}")
        return self.U[j]


# ---- the iteration -----------------------------------------------------------------------

@dataclass(frozen=True)
class HILOCSettings(Settings):
    """The iteration's settings; the defaults are the paper's Algorithm 2 (the tuned
    defaults are the harness's [method] section). `alpha_policy` chooses a bundle: "paper"
    (halving, the (19)-(20) sweep, alpha scaling the whole b(dx), no learning) or "trust"
    (trust region, the Riccati sweep, alpha on the feedforward, learning); `sweep`,
    `feedback` and `learning` left at "auto" follow it."""

    hessian: Hessian = choice(Hessian.DDP)       # the per-step QP Hessian: DDP form, or the paper's literal l_uu
    h_floor: float = number(0.0, lo=0.0, hi=1.0)    # relative eigenvalue floor of the QP Hessian
    coupling: float = number(1.0, lo=0.0, hi=1.0)   # scale of the du^{i-1} term of (20); 1 = paper
    alpha0: float = number(1.0, lo=1e-9, hi=1.0)    # alpha of the first trial with the online QP
    alpha_next: float = number(0.0, lo=0.0, hi=1.0)  # after the first accepted (0: alpha0's chain)
    alpha_max: float = number(1.0, lo=1e-9, hi=1.0)  # the largest step alpha
    alpha_grow: float = number(1.0, lo=1.0, hi=16.0)  # alpha's factor after alpha_patience accepted trials
    alpha_patience: int = number(1, positive=True, integer=True)  # accepted in a row before growth
    alpha_min: float = number(1.0 / 1024, positive=True)   # below it the iteration stops (no decrease with this model)
    eps_I: float = number(1e-9, nonneg=True)     # relative to the reference cost
    eps_u: float = number(1e-6, nonneg=True)     # on sum_k ||du_k||, in control units
    max_trials: int = number(50, positive=True, integer=True)   # the initial trial included
    reset_coupling: bool = flag(True)            # on a rejection, drop du^{i-1} from the sweep
    alpha_policy: AlphaPolicy = choice(AlphaPolicy.PAPER)   # paper: halve; trust: rho-driven
    sweep: SweepKind = choice(SweepKind.AUTO)    # paper (19)-(20) or riccati; auto: the policy's
    feedback: Feedback = choice(Feedback.AUTO)   # what alpha scales in the QP (21)
    mu0: float = number(0.0, nonneg=True)        # Levenberg-Marquardt: QP Hessian + mu I
    stop_margin: float = number(0.0, nonneg=True)  # > 0: stop a trial above (1 + it) x reference
    learning: Switch = choice(Switch.AUTO)       # re-identify the model after every trial
    learn_prior: float = number(1.0, positive=True)  # prior std of the uncertain parameters, x nominal scale
    tau0: float = number(TAU0, positive=True)    # trust: the first cap on the decrease a sweep may expect, x the cost
    replan: int = number(0, nonneg=True, integer=True)   # trials 1..replan: the model's optimum (learned so far) with its feedback
    replan_iter: int = number(30, positive=True, integer=True)   # replan: box-DDP iterations on the model (controller.replan)
    replan_mu: float = number(0.03, nonneg=True)  # replan: Levenberg-Marquardt term of its feedback gains (0: the DDP's last)

    def check(self) -> None:
        if self.tau0 != TAU0 and self.alpha_policy != AlphaPolicy.TRUST:
            raise SettingError("tau0", 'only the trust policy caps the expected decrease (alpha_policy = "trust")')
        if self.alpha0 > self.alpha_max:
            raise SettingError("alpha0", f"expected at most alpha_max = {self.alpha_max}, "
                               f"got {self.alpha0}")
        if self.alpha_min > self.alpha0:
            raise SettingError("alpha_min", f"expected at most alpha0 = {self.alpha0}, "
                               f"got {self.alpha_min}")

    @classmethod
    def of(cls, settings: Settings) -> "HILOCSettings":
        """The HIL-OC fields of a larger settings object (e.g. the [method] section)."""
        return cls(**{k: getattr(settings, k) for k in cls.field_names()})

    @property
    def sweep_kind(self) -> SweepKind:
        if self.sweep != SweepKind.AUTO:
            return self.sweep
        return SweepKind.RICCATI if self.alpha_policy == AlphaPolicy.TRUST else SweepKind.PAPER

    @property
    def learns(self) -> bool:
        if self.learning != Switch.AUTO:
            return self.learning == Switch.ON
        return self.alpha_policy == AlphaPolicy.TRUST

    @property
    def feedback_kind(self) -> Feedback:
        if self.feedback != Feedback.AUTO:
            return self.feedback
        return Feedback.FULL if self.alpha_policy == AlphaPolicy.TRUST else Feedback.ALPHA


@dataclass
class HILOCOutcome(TrialOutcome):
    """A trial's outcome with what the step policy saw."""

    predicted: float = math.nan    # second-order predicted change for the update applied
    ratio: float = math.nan        # measured / predicted change
    mu: float = 0.0
    stopped_at: int = -1           # the last step run of a trial stopped early, else -1


class HILOC:
    """Algorithm 2 over trials. Use: while not done: policy = next_policy(); run a trial
    with it on the plant (ending it early if `policy.stop` turns True); finish_trial(X, U)
    with the measured states and applied controls of the steps run.
    """

    name = "HIL-OC"

    @property
    def reference(self) -> np.ndarray | None:
        if self._plan is not None and self._plan_trial == self.trial:
            return self._plan.X      # the replanned trial's feedback acts on x - X of the model
        return self.X_ref

    def __init__(self, problem, model, U0: np.ndarray | None = None,
                 settings: HILOCSettings | None = None, learner=None, planner=None, first=None):
        self.problem = problem
        self.model = model
        self.settings = settings or HILOCSettings()
        U0 = np.zeros((problem.N, problem.m)) if U0 is None else np.asarray(U0, float)
        if U0.shape != (problem.N, problem.m):
            raise ValueError(f"U0: expected shape ({problem.N}, {problem.m}), got {U0.shape}")
        if np.any(U0 < problem.lo) or np.any(U0 > problem.hi):
            raise ValueError("U0: expected a feasible control (inside the box)")
        self.U0 = U0
        # `first`: a factory of trial 0's policy instead of U0 open loop (controller.start):
        # Algorithm 2 takes any feasible u^0, the measured trial becomes the reference
        self.first = first
        self.step_policy = make_policy(self.settings)
        self.alpha, self.mu = self.step_policy.alpha, self.step_policy.mu
        self.X_ref: np.ndarray | None = None
        self.U_ref: np.ndarray | None = None
        self.cost_ref = math.inf
        self.dU_prev = np.zeros_like(U0)
        self.lin: Linearization | RiccatiSweep | None = None   # derivatives along the reference
        self.sweep: SweepData | None = None
        self.local: LocalModel | None = None
        self._sweep_mu: float | None = None
        self.outcomes: list[TrialOutcome] = []
        self.done = False
        self.reason = ""
        self._policy = None
        self._prepared = -1          # the trial whose sweep and step are ready
        if learner is None and self.settings.learns:
            learner = default_learner(problem, model, self.settings)
        self.learner = learner     # given: used whatever `learning` says
        self.model_reports: list[dict] = []    # per trial, with learning: controller.learning
        self._plan = None            # with `replan`: controller.replan.Plan of trial _plan_trial
        self._plan_trial = -1
        # with `replan`: controller.replan.model_optimum, given (that module builds on this one)
        if self.settings.replan and planner is None:
            raise ValueError("replan: expected a planner (controller.replan.model_optimum)")
        self.planner = planner

    @property
    def trial(self) -> int:
        return len(self.outcomes)

    def next_policy(self):
        """The policy for the next trial; runs the offline sweep when the reference changed."""
        if self.done:
            raise RuntimeError(f"HIL-OC has finished ({self.reason})")
        if self.X_ref is None:
            self._policy = self.first() if self.first is not None else OpenLoop(self.U0)
            return self._policy
        s = self.settings
        # summed every N/20 steps, at most 128: under 1 % of the arm's steps pay the batched
        # evaluation (~30 us, measured p99 of the step 12 -> 41 us when every 25)
        every = max(1, min(128, self.problem.N // 20))
        stop = (StopRule(self.problem, (1.0 + s.stop_margin) * self.cost_ref, every=every)
                if s.stop_margin > 0 else None)
        if self._replanning:
            if self._plan_trial != self.trial:
                # from the reference's applied controls: known on resume (a replay of
                # finished trials), so a resumed session plans what the original did
                self._plan = self.planner(self.problem, self.model, self.U_ref, max_iter=s.replan_iter,
                                           feedback_mu=s.replan_mu)
                self._plan_trial = self.trial
            self._policy = self._plan.policy(self.problem, stop)
            return self._policy
        self._prepare()
        fb = 1.0 if s.feedback_kind == Feedback.FULL else None
        self._policy = OnlineStep(self.problem, self.sweep, self.X_ref, self.U_ref, self.alpha, stop, fb)
        return self._policy

    @property
    def _replanning(self) -> bool:
        """Whether the next trial is a replanned one (`replan`: trials 1..replan)."""
        return 1 <= self.trial <= self.settings.replan

    def _prepare(self):
        """The sweep and the step of the next trial, once per trial (a replayed trial, on
        resume, gets exactly what its policy had)."""
        if self._prepared == self.trial:
            return
        s = self.settings
        riccati = s.sweep_kind == SweepKind.RICCATI
        if self.lin is None:
            self.lin = (RiccatiSweep(self.problem, self.model, self.X_ref, self.U_ref, s.h_floor) if riccati
                        else Linearization(self.problem, self.model, self.X_ref, self.U_ref,
                                           s.hessian, s.h_floor))
        if self.sweep is None or self._sweep_mu != self.mu:
            if riccati:
                self.sweep, self.local = self.lin.sweep(self.mu)
            else:
                sw = self.lin.decoupled(self.dU_prev, s.coupling)
                self.local = paper_local_model(self.lin, sw)
                if self.mu > 0:
                    sw = SweepData(regularised(self.local.quu, self.lin.d.luu, self.mu, s.h_floor),
                                   sw.K, sw.h, sw.P, sw.p)
                self.sweep = sw
            self._sweep_mu = self.mu
        if riccati and hasattr(self.step_policy, "cap"):
            self.alpha = self.step_policy.cap(tuple(self.lin.expected), self.cost_ref)
        self._prepared = self.trial

    def _check_measured(self, X, U):
        X, U = np.asarray(X, float), np.asarray(U, float)
        N, n, m = self.problem.N, self.problem.n, self.problem.m
        if (self.X_ref is not None and U.ndim == 2 and U.shape[1] == m and 1 <= len(U) < N
                and X.shape == (len(U) + 1, n)):
            if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
                raise ValueError("measured trial: expected finite values, got NaN or infinity")
            return X, U, True
        X, U = self.problem.check_trajectory(X, U, "measured trial")
        return X, U, False

    def finish_trial(self, X: np.ndarray, U: np.ndarray, cost: float | None = None) -> TrialOutcome:
        """Record the trial just run: measured states X (k+1, n) and applied controls U (k, m),
        k = N, or fewer steps when the policy asked to stop."""
        X, U, partial = self._check_measured(X, U)
        prob = self.problem
        if cost is None:
            cost = (float(prob.stage_cost(X[:-1], U).sum()) if partial else prob.cost(X, U))
        cost = float(cost)
        s = self.settings
        if self.X_ref is None:
            out = HILOCOutcome(0, cost, 0.0, True, 0.0, 0.0, mu=self.mu)
            self._accept(X, U, cost, np.zeros_like(U))
            self.outcomes.append(out)
            self._learn(X, U)
            self._check_budget()
            return out
        if self._replanning:
            return self._finish_replanned(X, U, cost, partial)
        self._prepare()
        k = len(U)
        dU = U - self.U_ref[:k]
        du_sum = float(np.linalg.norm(dU, axis=1).sum())
        slope, predicted = self.local.predict(X - self.X_ref[:k + 1], dU)
        report = Report(cost, self.cost_ref, predicted, slope, stopped=partial)
        decision = self.step_policy.decide(report)
        out = HILOCOutcome(self.trial, cost, self.alpha, decision.accepted, du_sum, report.change,
                           predicted=predicted, ratio=report.ratio, mu=self.mu,
                           stopped_at=k - 1 if partial else -1)
        self.outcomes.append(out)
        self.alpha, self.mu = decision.alpha, decision.mu
        if decision.accepted:
            converged = abs(report.change) <= s.eps_I * abs(self.cost_ref) and du_sum <= s.eps_u
            self._accept(X, U, cost, dU)
            if converged:
                self._finish("converged")
        else:
            if decision.drop_coupling and np.any(self.dU_prev):
                self.dU_prev = np.zeros_like(self.dU_prev)
                if s.sweep_kind == SweepKind.PAPER:
                    self.sweep = None
            if decision.finish:
                self._finish(decision.finish)
        self._learn(X, U)
        self._check_budget()
        return out

    def _finish_replanned(self, X, U, cost, partial) -> TrialOutcome:
        """The replanned trial: accepted when its measured cost is below the reference's; the
        step policy does not see it (it is no step of the local model along the reference).
        Needs no plan (a replay on resume calls finish_trial only)."""
        accepted = cost < self.cost_ref and not partial
        predicted = (self._plan.cost - self.cost_ref) if self._plan_trial == self.trial else math.nan
        change = cost - self.cost_ref
        out = HILOCOutcome(self.trial, cost, 0.0, accepted, float(np.linalg.norm(
            U - self.U_ref[:len(U)], axis=1).sum()), change, predicted=predicted,
            ratio=change / predicted if predicted < 0 and not partial else math.nan, mu=self.mu,
            stopped_at=len(U) - 1 if partial else -1)
        self.outcomes.append(out)
        if accepted:
            self._accept(X, U, cost, np.zeros_like(U))
        self._learn(X, U)
        self._check_budget()
        return out

    def _learn(self, X, U):
        if self.learner is None:
            return
        self.learner.update(X, U)
        self.model_reports.append(self.learner.report())
        if self.done:
            return
        self.model = self.learner.model
        if self.learner.problem is not None and self.learner.problem is not self.problem:
            self.problem = self.learner.problem
            self.cost_ref = self.problem.cost(self.X_ref, self.U_ref)   # same data, the new cost
        self.lin = self.sweep = None

    def _accept(self, X, U, cost, dU):
        self.X_ref, self.U_ref, self.cost_ref, self.dU_prev = X.copy(), U.copy(), cost, dU
        self.lin = self.sweep = None

    def _check_budget(self):
        if not self.done and self.trial >= self.settings.max_trials:
            self._finish("trial budget spent")

    def _finish(self, reason: str):
        self.done, self.reason = True, reason

    @property
    def best(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The reference: the best accepted trial (X, U, cost)."""
        return self.X_ref, self.U_ref, self.cost_ref
