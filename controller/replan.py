"""The model's optimum from a warm start, with its locally optimal feedback: what HIL-OC's
`replan` runs between its first and second trial, on the model learned from the first.

`model_optimum` is box-DDP on the model (Tassa et al. 2014): the Riccati sweep of
controller.hiloc along the model's own trajectory, then a forward pass *closed loop in
the model* (u_j = u_j + alpha h_j + K_j dx_j through the per-step QP, the trajectory
re-simulated), a backtracking line search on alpha, and a Levenberg-Marquardt term mu on
the QP Hessian raised when no alpha decreases the cost. The closed-loop forward pass is
what Algorithm 1's open-loop line search lacks: on the arm, from the nominal optimum on
the models learned from the FF trial (ideal and encoder sensing), Algorithm 1 reached
predicted costs of 0.0042-0.0044 in 40 iterations (steps mostly 1/8-1/4), this
0.0034-0.0036 in 17-31 (measured). Pure computation: arrays in, arrays out.

`Plan.policy` is the trial it gives: u_j = U_j + du_j, du_j from the QP with the plan's
Riccati gains (the feedforward h left out: at the optimum it is zero, and short of it
the plant would run a model step nobody measured), around the model's predicted X. That
is controller.baselines.FB with the Riccati gains instead of the Lyapunov sweep (19).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from controller.hiloc import OnlineStep, RiccatiSweep
from controller.step_policy import StopRule
from controller.sweep import SweepData

ARMIJO = 0.1   # accept a step that achieves a tenth of the decrease its quadratic model expects


def closed_loop(problem, model, policy) -> tuple[np.ndarray, np.ndarray]:
    """One trial of `policy` on the model: (X (N+1, n), U (N, m)), controls clamped to the box."""
    N = problem.N
    X = np.empty((N + 1, problem.n))
    U = np.empty((N, problem.m))
    lo, hi = problem.lo, problem.hi
    fast = getattr(model, "step_list", None)
    X[0] = problem.x0
    x = [float(v) for v in problem.x0]
    for j in range(N):
        u = np.clip(policy(j, X[j]), lo, hi)
        U[j] = u
        if fast is not None:
            x = fast(x, u.tolist())
            X[j + 1] = x
        else:
            X[j + 1] = model.step(X[j], u)
    return X, U


@dataclass
class Plan:
    X: np.ndarray            # the model's trajectory under U (N+1, n)
    U: np.ndarray            # the optimised controls (N, m)
    cost: float              # the model's (predicted) cost
    sweep: SweepData         # the Riccati sweep along (X, U): the feedback of `policy`
    iterations: int
    reason: str              # why it stopped
    costs: list = field(default_factory=list)   # per accepted iteration, the start first

    def policy(self, problem, stop: StopRule | None = None) -> OnlineStep:
        """The trial: U plus the Riccati feedback on x - X (no feedforward)."""
        return OnlineStep(problem, self.sweep, self.X, self.U, 0.0, stop, feedback=1.0)


def model_optimum(problem, model, U0: np.ndarray, max_iter: int = 30, rel_tol: float = 1e-4,
                  mu0: float = 1e-6, mu_max: float = 1e6, alpha_min: float = 1.0 / 1024,
                  feedback_mu: float = 0.0) -> Plan:
    """Box-DDP on `model` from U0 (module docstring). Stops after `max_iter` accepted
    iterations, when an iteration decreases the cost (or the full step is expected to) by
    less than `rel_tol` of it, or when no step decreases it up to mu_max. The plan's feedback gains are the Riccati sweep's
    with the QP Hessian + feedback_mu I (0: the last iteration's mu)."""
    U0 = np.clip(np.asarray(U0, float), problem.lo, problem.hi)
    if U0.shape != (problem.N, problem.m):
        raise ValueError(f"U0: expected shape ({problem.N}, {problem.m}), got {U0.shape}")
    X, U = model.rollout(problem.x0, U0), U0
    cost = problem.cost(X, U)
    if not math.isfinite(cost):
        raise ValueError("U0: the model's cost is not finite")
    costs = [cost]
    mu, alpha = mu0, 1.0
    reason, it = f"iteration budget ({max_iter}) spent", 0
    sweep = None
    while it < max_iter:
        lin = RiccatiSweep(problem, model, X, U)
        step = None
        while step is None and mu <= mu_max:
            sweep, _ = lin.sweep(mu)
            e1, e2 = lin.expected
            if not -(e1 + e2) > rel_tol * cost:   # the full step would not count: at the optimum
                break
            a = alpha
            while a >= alpha_min:
                Xn, Un = closed_loop(problem, model, OnlineStep(problem, sweep, X, U, a, None, 1.0))
                cn = problem.cost(Xn, Un)
                if cn < cost and cost - cn >= -ARMIJO * (a * e1 + a * a * e2):
                    step = (Xn, Un, cn, a)
                    break
                a *= 0.5
            if step is None:
                mu = max(10.0 * mu, 1e-9)
                alpha = 1.0
        if step is None:
            e1, e2 = lin.expected
            reason = (f"expected decrease {-(e1 + e2) / cost:.1e} of the cost, below {rel_tol:g}"
                      if not -(e1 + e2) > rel_tol * cost
                      else f"no decrease for any step down to {alpha_min:g} with mu up to {mu_max:g}")
            break
        Xn, Un, cn, a = step
        it += 1
        change = cost - cn
        X, U, cost = Xn, Un, cn
        costs.append(cost)
        alpha = min(1.0, 2.0 * a)
        mu = max(mu / 3.0, min(mu0, 1e-9))
        if change < rel_tol * cost:
            reason = f"relative decrease {change / cost:.1e} below {rel_tol:g}"
            break
    sweep, _ = RiccatiSweep(problem, model, X, U).sweep(feedback_mu if feedback_mu > 0 else mu)
    return Plan(X, U, cost, sweep, it, reason, costs)
