"""What every controller offers the harness: a `Method` gives one `Policy` per trial.

    while not method.done:
        policy = method.next_policy()          # HIL-OC runs its offline sweep here
        X, U = <run a trial: u_j = policy(j, x_j)>
        outcome = method.finish_trial(X, U)

HIL-OC (controller.hiloc) and every baseline (controller.baselines) implement these; the
session, the in-process runner and the benches use nothing else.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Optional, Protocol, runtime_checkable

import numpy as np


class Hessian(StrEnum):
    """The per-step QP Hessian (controller.sweep): DDP form or the paper's literal l_uu."""
    DDP = "ddp"
    LITERAL = "literal"


@dataclass
class TrialOutcome:
    trial: int            # 0 is the initial trial with u^0
    cost: float
    alpha: float          # alpha of the online QP (0 for the initial trial)
    accepted: bool
    du_sum: float         # sum_k ||du_k|| applied in this trial
    cost_change: float    # cost - cost of the reference it was measured against

    def as_dict(self) -> dict:
        return asdict(self)


@runtime_checkable
class Policy(Protocol):
    """u_j = policy(j, x_j) for one trial."""

    # du_j applied around the method's reference, per step (N, m), or None for a policy
    # that is not an update around a reference (open loop, MPC)
    updates: Optional[np.ndarray]

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class Method(Protocol):
    name: str
    done: bool
    reason: str
    outcomes: list[TrialOutcome]

    def next_policy(self) -> Policy: ...

    def finish_trial(self, X: np.ndarray, U: np.ndarray,
                     cost: Optional[float] = None) -> TrialOutcome: ...

    @property
    def reference(self) -> Optional[np.ndarray]:
        """The states (N+1, n) the current policy's updates are measured against, or None."""
        ...


@runtime_checkable
class TimedPolicy(Protocol):
    """A policy that measures its own phases per call that does the work (RTI: the
    preparation and the feedback phase of each re-optimisation), in seconds."""

    @property
    def phase_times(self) -> dict[str, np.ndarray]: ...


@runtime_checkable
class LearningMethod(Protocol):
    """A method that re-identifies its model between trials (HIL-OC with learning):
    `model_reports[k]` describes the model after trial k (estimates, uncertainty, residual)."""

    model_reports: list[dict]
    learner: object   # .save(path): the learned model as a params file


class OneTrialMethod:
    """Bookkeeping of the methods that run one trial and are done (FF, FB, MPC, RTI)."""

    name = "?"
    reference = None   # the policy is no update around a measured reference

    def __init__(self, problem):
        self.problem = problem
        self.done = False
        self.reason = ""
        self.outcomes: list[TrialOutcome] = []

    def finish_trial(self, X, U, cost=None) -> TrialOutcome:
        X, U = self.problem.check_trajectory(X, U, "measured trial")
        cost = self.problem.cost(X, U) if cost is None else float(cost)
        out = TrialOutcome(0, cost, 1.0, True, 0.0, 0.0)
        self.outcomes.append(out)
        self.done, self.reason = True, "one trial"
        return out
