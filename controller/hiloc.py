"""Algorithm 2 (HIL-OC) as its two halves, and the iteration over trials.

- `offline_sweep`: along the *measured* trajectory of the last accepted trial, the
  model's derivatives and the decoupled sweep (19)-(20) with the previous update du^{i-1}
  (see controller.sweep for the discrete-time derivation).
- `OnlineStep`: per sample j, from the measured x_j, the box QP (21) for du_j and
  u_j = u_j^{i-1} + du_j (22). Everything but dx, one 3x6 (m x n) product and the QP is
  precomputed, so the step is a few microseconds.

The iteration (`HILOC`) decides over trials. Alpha policy: the first trial after u^0
uses alpha0 (1 by default, as the paper; `alpha_next` sets the alpha after the first
accepted trial and `alpha_max` caps it). A trial whose measured cost does not decrease is rejected: the reference
stays and alpha halves; the sweep is reused, except that its coupling term (20) with the
previous update du^{i-1} is dropped (`reset_coupling`, one extra offline sweep, no extra
trial). That term extrapolates the last update; once a step has failed, the
extrapolation is what misleads, and without it h is the model's gradient, a descent
direction for small alpha when the model is exact (Theorem 1). Measured on the Section V
cLQR, this halves the trials at small s and turns stalls at alpha_min into convergence.
After an accepted trial alpha recovers by `alpha_grow` after `alpha_patience` accepted
trials in a row; the default grow = 1 keeps the last good alpha, because on both
benchmark problems every regrowth bought a rejected trial later (`hil bench lqr` reports
the trial counts). It stops when Algorithm 2's test holds (|dI| <= eps_I |I| and
sum_k ||du_k|| <= eps_u, on an accepted trial), when alpha falls below alpha_min
(Theorem 2's alpha* = 0: the model cannot improve the plant any further), or when the
trial budget is spent.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from controller.boxqp import BoxQP
from controller.method import Hessian, TrialOutcome
from controller.sweep import Linearization, SweepData
from plants.fields import Settings, SettingError, choice, flag, number


def offline_sweep(problem, model, X: np.ndarray, U: np.ndarray, dU: np.ndarray,
                  hessian: str = "ddp", h_floor: float = 0.0, coupling: float = 1.0) -> SweepData:
    """Sweep data along the measured (X, U) with the previous update dU."""
    dU = np.asarray(dU, float)
    if dU.shape != (problem.N, problem.m):
        raise ValueError(f"previous update: expected shape ({problem.N}, {problem.m}), got {dU.shape}")
    return Linearization(problem, model, X, U, hessian, h_floor).decoupled(dU, coupling)


class OnlineStep:
    """u_j = policy(j, x_j) for one trial: QP (21) around the reference (X, U)."""

    def __init__(self, problem, sweep: SweepData, X: np.ndarray, U: np.ndarray, alpha: float):
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha: expected a value in [0, 1], got {alpha}")
        self.N = problem.N
        self.alpha = alpha
        self.xref = np.ascontiguousarray(X[:-1])
        self.uref = np.ascontiguousarray(U)
        self.H = np.ascontiguousarray(sweep.H)
        self.aK = np.ascontiguousarray(alpha * sweep.K)
        self.ah = np.ascontiguousarray(alpha * sweep.h)
        self.lb = np.ascontiguousarray(problem.lo - U)
        self.ub = np.ascontiguousarray(problem.hi - U)
        self.dU = np.zeros_like(self.uref)   # the updates applied, for the next sweep and the log
        self.updates = self.dU
        self.qp = BoxQP(U.shape[1])

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        if not 0 <= j < self.N:
            raise ValueError(f"time step: expected 0 <= j < {self.N}, got {j}")
        dx = x - self.xref[j]
        s = dx @ dx
        if not s < math.inf:  # NaN or infinity in the measured state (one cheap test)
            raise ValueError(f"measured state at step {j}: expected finite values, got {x}")
        du = self.qp.solve(self.H[j], self.aK[j] @ dx + self.ah[j], self.lb[j], self.ub[j])
        self.dU[j] = du
        return self.uref[j] + du


class OpenLoop:
    """u_j = U[j]: the first trial of Algorithm 2 (u^0) and the FF baseline."""

    updates = None

    def __init__(self, U: np.ndarray):
        self.U = np.ascontiguousarray(U, dtype=float)
        self.N = len(self.U)

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        if not 0 <= j < self.N:
            raise ValueError(f"time step: expected 0 <= j < {self.N}, got {j}")
        return self.U[j]


@dataclass(frozen=True)
class HILOCSettings(Settings):
    """The iteration's settings; the defaults are the paper's Algorithm 2 (the arm's tuned
    defaults are the harness's [method] section)."""

    hessian: Hessian = choice(Hessian.DDP)
    h_floor: float = number(0.0, lo=0.0, hi=1.0)    # relative eigenvalue floor of the QP Hessian
    coupling: float = number(1.0, lo=0.0, hi=1.0)   # scale of the du^{i-1} term of (20); 1 = paper
    alpha0: float = number(1.0, lo=1e-9, hi=1.0)    # alpha of the first trial with the online QP
    alpha_next: float = number(0.0, lo=0.0, hi=1.0)  # after the first accepted (0: alpha0's chain)
    alpha_max: float = number(1.0, lo=1e-9, hi=1.0)
    alpha_grow: float = number(1.0, lo=1.0, hi=16.0)
    alpha_patience: int = number(1, positive=True, integer=True)  # accepted in a row before growth
    alpha_min: float = number(1.0 / 1024, positive=True)
    eps_I: float = number(1e-9, nonneg=True)     # relative to the reference cost
    eps_u: float = number(1e-6, nonneg=True)     # on sum_k ||du_k||, in control units
    max_trials: int = number(50, positive=True, integer=True)   # the initial trial included
    reset_coupling: bool = flag(True)            # on a rejection, drop du^{i-1} from the sweep

    def check(self) -> None:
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


class HILOC:
    """Algorithm 2 over trials. Use: while not done: policy = next_policy(); run a trial
    with it on the plant; finish_trial(X, U) with the measured states and applied controls.
    """

    name = "HIL-OC"

    @property
    def reference(self) -> np.ndarray | None:
        return self.X_ref

    def __init__(self, problem, model, U0: np.ndarray | None = None,
                 settings: HILOCSettings | None = None):
        self.problem = problem
        self.model = model
        self.settings = settings or HILOCSettings()
        U0 = np.zeros((problem.N, problem.m)) if U0 is None else np.asarray(U0, float)
        if U0.shape != (problem.N, problem.m):
            raise ValueError(f"U0: expected shape ({problem.N}, {problem.m}), got {U0.shape}")
        if np.any(U0 < problem.lo) or np.any(U0 > problem.hi):
            raise ValueError("U0: expected a feasible control (inside the box)")
        self.U0 = U0
        self.alpha = self.settings.alpha0
        self.X_ref: np.ndarray | None = None
        self.U_ref: np.ndarray | None = None
        self.cost_ref = math.inf
        self.dU_prev = np.zeros_like(U0)
        self.lin: Linearization | None = None   # derivatives and P along the reference
        self.sweep: SweepData | None = None
        self.outcomes: list[TrialOutcome] = []
        self.done = False
        self.reason = ""
        self._policy = None
        self._streak = 0

    @property
    def trial(self) -> int:
        return len(self.outcomes)

    def next_policy(self):
        """The policy for the next trial; runs the offline sweep when the reference changed."""
        if self.done:
            raise RuntimeError(f"HIL-OC has finished ({self.reason})")
        if self.X_ref is None:
            self._policy = OpenLoop(self.U0)
            return self._policy
        if self.lin is None:
            self.lin = Linearization(self.problem, self.model, self.X_ref, self.U_ref,
                                     self.settings.hessian, self.settings.h_floor)
        if self.sweep is None:
            self.sweep = self.lin.decoupled(self.dU_prev, self.settings.coupling)
        self._policy = OnlineStep(self.problem, self.sweep, self.X_ref, self.U_ref, self.alpha)
        return self._policy

    def finish_trial(self, X: np.ndarray, U: np.ndarray, cost: float | None = None) -> TrialOutcome:
        """Record the trial just run: measured states X (N+1, n), applied controls U (N, m)."""
        X, U = self.problem.check_trajectory(X, U, "measured trial")
        cost = self.problem.cost(X, U) if cost is None else float(cost)
        s = self.settings
        if self.X_ref is None:
            out = TrialOutcome(0, cost, 0.0, True, 0.0, 0.0)
            self._accept(X, U, cost, np.zeros_like(U))
            self.outcomes.append(out)
            self._check_budget()
            return out
        dU = U - self.U_ref
        du_sum = float(np.linalg.norm(dU, axis=1).sum())
        change = cost - self.cost_ref
        accepted = change < 0
        out = TrialOutcome(self.trial, cost, self.alpha, accepted, du_sum, change)
        self.outcomes.append(out)
        if accepted:
            converged = abs(change) <= s.eps_I * abs(self.cost_ref) and du_sum <= s.eps_u
            first = not any(o.accepted for o in self.outcomes[1:-1])
            self._accept(X, U, cost, dU)
            self._streak += 1
            if first and s.alpha_next > 0:
                self.alpha = min(s.alpha_max, s.alpha_next)
                self._streak = 0
            elif self._streak >= s.alpha_patience:
                self.alpha = min(s.alpha_max, self.alpha * s.alpha_grow)
                self._streak = 0
            if converged:
                self._finish("converged")
        else:
            self.alpha *= 0.5
            self._streak = 0
            if s.reset_coupling and np.any(self.dU_prev):
                self.dU_prev = np.zeros_like(self.dU_prev)
                self.sweep = None
            if self.alpha < s.alpha_min:
                self._finish("alpha below its floor: no further decrease with this model")
        self._check_budget()
        return out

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
