"""RTI-MPC: Diehl's real-time iteration on the horizon OCP, from the measured state.

At every re-optimisation instant j (every `every` steps) over the horizon of H steps
(`horizon`; 0 = the rest of the task; shrinking at the end of the task):

- preparation (needs no measurement): shift the previous solution by `every` steps (the
  steps a fixed horizon gains at its end: the initial guess's controls, the model's
  rollout), linearise the model along the shifted guess at every node (multiple
  shooting: the gaps c_k = F(xbar_k, ubar_k) - xbar_{k+1} enter the QP, no simulation
  from the new state), form the Gauss-Newton QP (controller.riccati_qp: cost Hessian
  l_xx projected on the PSD cone, l_ux, l_uu; box on the controls), solve it exactly for
  the predicted state (the shifted guess's first node; PDAS warm-started from the shifted
  active set) and precompute its affine dependence on the initial state;
- feedback (the measured x enters only the initial-value embedding dx_0 = x - xbar_0):
  the QP's exact solution for that dx_0 (the prepared affine map when the active set
  holds, else PDAS with partial refactorisation), and the full Newton step: u_j.

One SQP iteration per instant, as Diehl's RTI; on a linear model with a quadratic cost
the QP is the OCP itself, so u_j is the exact receding-horizon optimum from x_j.

Between re-optimisations (`between`): "feedback" (default) applies the QP's local
feedback law u = ubar_i + du_i + K_i (x - xbar_i - dx_i) (K_i: the Riccati gain of the
QP's active set, zero rows for controls at a bound), the exact QP solution from the
measured state at that step while the active set holds; "plan" applies ubar_i + du_i.
The feedback law costs one 3x6 product per step, and without it the plant runs open loop
for `every` steps on an inexact model.

`policy.phase_times` holds the per-instant durations (seconds) of both phases, measured
with time.perf_counter around the two pure computations.
"""
from __future__ import annotations

import time

import numpy as np

from controller.boxqp import QPError
from controller.method import OneTrialMethod
from controller.problem import ArmDiscreteModel, LinearModel
from controller.riccati_qp import LQP, RiccatiBoxQP

BETWEEN = ("feedback", "plan")


def linearize(model, X: np.ndarray, U: np.ndarray):
    """(F, A, B): the model's one-period map and its Jacobians at the nodes (X_k, U_k)."""
    if isinstance(model, LinearModel):
        N = len(U)
        return (X @ model.Ad.T + U @ model.Bd.T, np.broadcast_to(model.Ad, (N,) + model.Ad.shape),
                np.broadcast_to(model.Bd, (N,) + model.Bd.shape))
    if isinstance(model, ArmDiscreteModel):
        return model.model.step_jac(X, U, model.dt, model.substeps)
    A, B = model.jacobians(X, U)
    return np.array([model.step(x, u) for x, u in zip(X, U)]), A, B


def psd(H: np.ndarray) -> np.ndarray:
    """Each H_k with negative eigenvalues set to zero (a Gauss-Newton Hessian is PSD)."""
    w, V = np.linalg.eigh(H)
    if w.min(initial=0.0) >= 0:
        return H
    return (V * np.maximum(w, 0.0)[..., None, :]) @ np.swapaxes(V, -1, -2)


def gauss_newton_qp(problem, model, X: np.ndarray, U: np.ndarray, k0: int = 0) -> LQP:
    """The QP of one SQP iteration around the nodes X (H+1, n), U (H, m) of the steps
    k0..k0+H-1 of `problem`: dynamics linearised with gaps, the cost's derivatives, the
    box on u. The terminal cost is the problem's when the horizon reaches the task's
    end, else zero."""
    H = len(U)
    d = problem.stage_derivs(X[:-1], U, k0)
    F, A, B = linearize(model, X[:-1], U)
    if k0 + H == problem.N:
        qN, QN = problem.terminal_derivs(X[-1])
    else:
        qN, QN = np.zeros(problem.n), np.zeros((problem.n, problem.n))
    return LQP(A=A, B=B, c=F - X[1:], Q=psd(d.lxx), S=d.lux, R=d.luu, q=d.lx, r=d.lu,
               QN=psd(QN), qN=qN, lb=problem.lo - U, ub=problem.hi - U)


class RTIPolicy:
    """u_j = policy(j, x_j) for one trial (see the module docstring)."""

    updates = None

    def __init__(self, problem, model, U_init: np.ndarray, every: int = 1, horizon: int = 0,
                 between: str = "feedback", X_init: np.ndarray | None = None):
        if int(every) != every or every < 1:
            raise ValueError(f"RTI every: expected a positive number of steps, got {every}")
        if int(horizon) != horizon or horizon < 0:
            raise ValueError(f"RTI horizon: expected a number of steps >= 1 (0: the rest of the task), got {horizon}")
        if between not in BETWEEN:
            raise ValueError(f"RTI between: expected one of {BETWEEN}, got {between!r}")
        self.problem, self.model = problem, model
        self.N = problem.N
        self.every, self.horizon, self.between = int(every), int(horizon) or problem.N, between
        U_init = np.asarray(U_init, float)
        if U_init.shape != (problem.N, problem.m):
            raise ValueError(f"RTI initial guess: expected controls of shape ({problem.N}, {problem.m}), "
                             f"got {U_init.shape}")
        self.U_init = problem.clip(U_init)
        self.X_init = model.rollout(problem.x0, self.U_init) if X_init is None else np.asarray(X_init, float)
        self._prep = []      # seconds per instant
        self._feed = []
        self.qp_methods: list[str] = []
        self.qp_iterations: list[int] = []
        self.reopts = 0
        self.failures = 0
        self._plan = None    # (j0, Xbar, Ubar, solver, solution) of the last instant

    # ---- timing ----------------------------------------------------------------------
    @property
    def phase_times(self) -> dict[str, np.ndarray]:
        """Durations in seconds per re-optimisation instant: preparation and feedback."""
        return {"preparation": np.array(self._prep), "feedback": np.array(self._feed)}

    @property
    def plan(self):
        """(j0, X, U) of the last re-optimisation: its new iterate over steps j0.., or None."""
        if self._plan is None:
            return None
        j0, X, U, _, sol = self._plan
        return j0, X + sol.dx, np.clip(U + sol.du, self.problem.lo, self.problem.hi)

    # ---- the two phases (pure given the policy's state) --------------------------------
    def _guess(self, j: int):
        """(Xbar, Ubar, lower, upper) for the instant j: the last solution shifted."""
        p = self.problem
        H = min(self.horizon, self.N - j)
        if self._plan is None:
            U = self.U_init[j:j + H].copy()
            X = self.X_init[j:j + H + 1].copy()
            tight = 1e-9 * (p.hi - p.lo)
            return X, U, U <= p.lo + tight, U >= p.hi - tight
        j0, Xb, Ub, _, sol = self._plan
        s = j - j0
        X = (Xb + sol.dx)[s:]
        U = np.clip((Ub + sol.du)[s:], p.lo, p.hi)
        lower, upper = sol.lower[s:], sol.upper[s:]
        extra = H - len(U)
        if extra > 0:   # a fixed horizon moves on: the initial guess, simulated by the model
            Ue = self.U_init[j + len(U):j + H]
            Xe = self.model.rollout(X[-1], Ue)
            X = np.concatenate([X, Xe[1:]])
            U = np.concatenate([U, Ue])
            tight = 1e-9 * (p.hi - p.lo)
            lower = np.concatenate([lower, Ue <= p.lo + tight])
            upper = np.concatenate([upper, Ue >= p.hi - tight])
        return X[:H + 1], U[:H], lower[:H], upper[:H]

    def prepare(self, j: int):
        """Everything of instant j that does not need the measured state."""
        X, U, lower, upper = self._guess(j)
        solver = RiccatiBoxQP(gauss_newton_qp(self.problem, self.model, X, U, j))
        solver.solve(np.zeros(self.problem.n), lower, upper)
        solver.prepare_resolve()
        return X, U, solver

    def feedback(self, prepared, x: np.ndarray):
        X, U, solver = prepared
        sol = solver.resolve(x - X[0])
        return np.clip(U[0] + sol.du[0], self.problem.lo, self.problem.hi), sol

    # ---- the policy ----------------------------------------------------------------------
    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        if not 0 <= j < self.N:
            raise ValueError(f"time step: expected 0 <= j < {self.N}, got {j}")
        x = self.problem.check_state(x)
        if j % self.every == 0:
            try:
                t0 = time.perf_counter()
                prepared = self.prepare(j)
                t1 = time.perf_counter()
                u, sol = self.feedback(prepared, x)
                t2 = time.perf_counter()
            except QPError:
                self.failures += 1   # keep the last plan: never send an unsolved update
            else:
                self._prep.append(t1 - t0)
                self._feed.append(t2 - t1)
                self.qp_methods.append(sol.method)
                self.qp_iterations.append(sol.iterations)
                self.reopts += 1
                X, U, solver = prepared
                self._plan = (j, X, U, solver, sol)
                return u
        return self._between(j, x)

    def _between(self, j: int, x: np.ndarray) -> np.ndarray:
        p = self.problem
        if self._plan is None:
            return self.U_init[j]
        j0, X, U, solver, sol = self._plan
        i = j - j0
        if i >= len(U):
            return self.U_init[j]
        u = U[i] + sol.du[i]
        if self.between == "feedback":
            u = u + solver.KK[i, :, :p.n] @ (x - X[i] - sol.dx[i])
        return np.clip(u, p.lo, p.hi)


class RTIMPC(OneTrialMethod):
    """The RTI-MPC baseline as a one-trial Method (the initial guess: Algorithm 1's
    solution). `hessian` is accepted for the harness's call and not used: the RTI's QP
    has the Gauss-Newton Hessian (controller.riccati_qp)."""

    name = "RTI"

    def __init__(self, problem, model, U_init: np.ndarray, every: int = 1, hessian: str = "ddp",
                 horizon: int = 0, between: str = "feedback"):
        super().__init__(problem)
        self.model = model
        self.U_init = np.asarray(U_init, float)
        self.every, self.horizon, self.between = every, horizon, between
        self.hessian = hessian
        self.policy: RTIPolicy | None = None
        # settings refused now, not at the first trial (a throwaway policy checks them)
        RTIPolicy(problem, model, self.U_init, every, horizon, between, X_init=np.zeros((problem.N + 1, problem.n)))

    def next_policy(self) -> RTIPolicy:
        self.policy = RTIPolicy(self.problem, self.model, self.U_init, self.every, self.horizon, self.between)
        return self.policy
