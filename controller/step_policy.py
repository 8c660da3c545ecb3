"""How far each HIL-OC trial steps, decided from what the previous trials taught.

A policy sees one `Report` per trial (the measured cost, the reference's, the decrease the
local quadratic model predicted for the update actually applied, whether the trial was
stopped early) and returns a `Decision`: accept or reject the trial, the step (`alpha`, the
QP's scale (21); `mu`, a Levenberg-Marquardt term added to the QP Hessian) for the next
trial, and whether to stop iterating. Pure decisions, no arrays: the scripted tests drive
them with made-up outcomes.

- `PaperPolicy` ("paper"): Algorithm 2's rule as this project ran it: accept a trial whose
  cost decreased, else halve alpha; optional regrowth (`alpha_grow` after
  `alpha_patience` accepted in a row, `alpha_next` after the first accepted).
- `TrustPolicy` ("trust"): a trust region on alpha. The ratio rho = (measured change) /
  (predicted change) says how far the model's quadratic picture held over the step just
  taken: rho > RHO_GOOD grows alpha (so a fall is never permanent), rho < RHO_BAD shrinks it
  even when the cost fell (the next step would have overshot), and a rejected trial shrinks
  it to the minimiser of the parabola through the predicted slope and the measured change
  (Nocedal-Wright backtracking), within [SHRINK_MIN, SHRINK_MAX].

The prediction (`predicted_change`) is computed from the measured dx and the applied du
with the sweep's value function: no forward simulation of the model. For an exact model of
a linear plant with quadratic cost it equals the measured change, so rho = 1.

Early stop (risk bound): `StopRule` tells a policy's runner to end a trial whose running
cost already exceeds (1 + stop_margin) times the reference's total; such a trial cannot
be accepted (stage costs are >= 0), and stopping it early bounds what a wild step costs.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
import math

import numpy as np


class AlphaPolicy(StrEnum):
    PAPER = "paper"
    TRUST = "trust"


# Trust region constants (Nocedal & Wright, ch. 4 and 3.5): conventional, not tuned per plant.
RHO_GOOD = 0.75      # the model held: the next trial may step farther
RHO_BAD = 0.25       # accepted, but the model held poorly: step shorter
GROW = 2.0
SHRINK_MIN, SHRINK_MAX = 0.1, 0.5   # backtracking bounds on a rejection
SHRINK_STOPPED = 0.25               # a trial stopped early: its full change is unknown
MU_FACTOR = 2.0                     # mu up per failed trial (only with mu0 > 0)
MU_DOWN = 4.0                       # mu down per full step that held
MU_RANGE = 1e3                      # mu stays within mu0 / MU_RANGE .. mu0 * MU_RANGE
TAU0 = 0.25       # the first step may be expected to remove at most a quarter of the cost
TAU_GROW = 4.0    # ... and four times more after each capped step that held


@dataclass(frozen=True)
class Report:
    """What one trial (not the initial one) taught."""

    cost: float           # measured cost of the trial (of its steps so far if stopped)
    reference: float      # measured cost of the reference it was run against
    predicted: float      # second-order predicted change for the update applied
    slope: float          # first-order part of the prediction
    stopped: bool = False

    @property
    def change(self) -> float:
        return self.cost - self.reference

    @property
    def ratio(self) -> float:
        """Measured over predicted change; NaN when the model predicted no decrease."""
        if self.stopped or not self.predicted < 0:
            return math.nan
        return self.change / self.predicted


@dataclass(frozen=True)
class Decision:
    accepted: bool
    alpha: float                # for the next trial
    mu: float
    drop_coupling: bool = False  # rejected: drop the du^{i-1} term of (20) from the sweep
    finish: str = ""            # non-empty: stop iterating, with this reason


class PaperPolicy:
    """Algorithm 2's rule (see the module docstring); mu stays 0."""

    name = AlphaPolicy.PAPER

    def __init__(self, settings):
        s = self.s = settings
        self.alpha, self.mu = s.alpha0, 0.0     # the paper's QP has no LM term
        self._streak = 0
        self._accepted_any = False

    def decide(self, r: Report) -> Decision:
        s = self.s
        if r.change < 0 and not r.stopped:
            self._streak += 1
            if not self._accepted_any and s.alpha_next > 0:
                self.alpha = min(s.alpha_max, s.alpha_next)
                self._streak = 0
            elif self._streak >= s.alpha_patience:
                self.alpha = min(s.alpha_max, self.alpha * s.alpha_grow)
                self._streak = 0
            self._accepted_any = True
            return Decision(True, self.alpha, self.mu)
        self.alpha *= 0.5
        self._streak = 0
        return Decision(False, self.alpha, self.mu, drop_coupling=s.reset_coupling,
                        finish=_floor_reason(self.alpha, s.alpha_min))


class TrustPolicy:
    """A trust region on alpha driven by the measured/predicted ratio (module docstring)."""

    name = AlphaPolicy.TRUST

    def __init__(self, settings):
        s = self.s = settings
        # alpha0 is the paper rule's: here the expected-decrease cap sizes the first steps
        self.alpha, self.mu = s.alpha_max, s.mu0
        self.tau = s.tau0
        self._capped = False

    def cap(self, expected: tuple[float, float], reference: float) -> float:
        """alpha for the next trial: the policy's, or less, so that the sweep's expected
        change alpha e1 + alpha^2 e2 removes at most tau of the reference's cost."""
        e1, e2 = expected
        target = -self.tau * reference
        a = self.alpha
        self._capped = False
        if not (e1 < 0 and a * e1 + a * a * e2 < target):
            return a
        disc = e1 * e1 + 4.0 * e2 * target
        if e2 <= 0:
            a_cap = target / e1
        elif disc < 0:           # the parabola never reaches the target: its vertex
            return a
        else:
            a_cap = (-e1 - math.sqrt(disc)) / (2.0 * e2)
        self.alpha = float(min(a, max(a_cap, self.s.alpha_min)))
        self._capped = self.alpha < a
        return self.alpha

    def decide(self, r: Report) -> Decision:
        s = self.s
        rho = r.ratio
        accepted = r.change < 0 and not r.stopped
        t = parabola_minimiser(r)
        if accepted and rho >= RHO_BAD and self._capped:    # the model held where capped
            self.tau = min(1.0, TAU_GROW * self.tau)
        elif not accepted:
            self.tau *= SHRINK_MAX
        if not accepted:
            f = SHRINK_STOPPED if r.stopped else _clip(t, SHRINK_MIN, SHRINK_MAX, SHRINK_MAX)
        elif rho >= RHO_BAD:   # never shrink here: a steady ratio is a mis-scaled slope, not a cliff
            f = _clip(t, 1.0, GROW, GROW if rho >= RHO_GOOD else 1.0)
        else:                       # NaN too: a decrease the model did not foresee
            f = _clip(t, SHRINK_MIN, SHRINK_MAX, SHRINK_MAX)
        # Levenberg-Marquardt: toward Newton while full steps hold, back on a failure
        if accepted and rho >= RHO_GOOD and self.alpha >= s.alpha_max and self.tau >= 1.0:
            self.mu = max(self.mu / MU_DOWN, s.mu0 / MU_RANGE)
        elif not accepted:
            self.mu = min(self.mu * MU_FACTOR, s.mu0 * MU_RANGE)
        self.alpha = min(s.alpha_max, f * self.alpha)
        return Decision(accepted, self.alpha, self.mu, drop_coupling=not accepted,
                        finish="" if accepted else _floor_reason(self.alpha, s.alpha_min))


def parabola_minimiser(r: Report) -> float | None:
    """The multiple t of the last step that minimises f(t) = g t + c t^2 with g the
    predicted slope and f(1) = the measured change; None without a positive curvature or
    a descent slope."""
    g = r.slope
    c = r.change - g
    if r.stopped or not (g < 0 and c > 0):
        return None
    return -g / (2.0 * c)


def _clip(t: float | None, lo: float, hi: float, default: float) -> float:
    return default if t is None else float(np.clip(t, lo, hi))


def _floor_reason(alpha: float, alpha_min: float) -> str:
    return "alpha below its floor: no further decrease with this model" if alpha < alpha_min else ""


def make_policy(settings):
    return {AlphaPolicy.PAPER: PaperPolicy, AlphaPolicy.TRUST: TrustPolicy}[settings.alpha_policy](settings)


class StopRule:
    """Running-cost bound of one trial: `exceeded(j)` once the stages so far cost more than
    `limit`. The cost is summed in chunks of `every` steps (one batched evaluation per
    chunk keeps the per-step cost to a few array writes)."""

    def __init__(self, problem, limit: float, every: int = 10):
        self.problem, self.limit, self.every = problem, float(limit), int(every)
        # NaN until recorded: a step the runner skipped (a missed deadline) costs nothing here
        self.X = np.full((problem.N, problem.n), np.nan)
        self.U = np.full((problem.N, problem.m), np.nan)
        self.running = 0.0
        self._done = 0     # steps summed so far

    def record(self, j: int, x: np.ndarray, u: np.ndarray) -> bool:
        """Step j's state and control; True when the bound is exceeded (checked per chunk)."""
        self.X[j] = x
        self.U[j] = u
        if j + 1 - self._done < self.every and j + 1 < self.problem.N:
            return False
        k0, k1 = self._done, j + 1
        self.running += float(np.nansum(self.problem.stage_cost(self.X[k0:k1], self.U[k0:k1], k0)))
        self._done = k1
        return self.running > self.limit
