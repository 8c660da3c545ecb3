"""The baselines, all on the same model as HIL-OC.

- `algorithm1`: Algorithm 1 (model in the loop) to convergence: backward pass (12)-(13)
  with the QP (15) at every step, forward prediction with the model, backtracking on
  alpha (17).
- `FF`: Algorithm 1's solution applied open loop.
- `FB`: Algorithm 1's solution plus the online QP (15) with alpha = 1 around the
  model-predicted trajectory (the locally optimal feedback).
- `RTIMPC`: one Algorithm 1 iteration from the measured state per re-optimisation
  (every `every` steps), warm-started, shrinking horizon; the plan runs open loop
  between re-optimisations.
- `LinearMPC`: receding horizon n_t, from the measured state, for LTI models: the
  condensed box QP over the horizon, solved exactly by daqp with a warm start.

Each is a one-trial `controller.method.Method`, as HIL-OC is, so one runner drives them all.

Algorithm 1 taken literally can stall: its backward pass evaluates the feedback part of
(15) on the *previous* iteration's state change dx^{i-1}, so near the optimum, or after a
large step, the update it proposes is not a descent direction for any alpha. Detected as
a failed line search (no decrease with alpha down to alpha_min) before convergence.
Recovery: first drop dx^{i-1} (a pure projected-Newton step on the current prediction);
if that fails too, run the update closed-loop in the model's forward pass (the QP sees
the predicted dx of the new iterate, as Algorithm 2 does with the robot), which with the
model as its own "plant" has Theorem 1's descent guarantee for small alpha.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.boxqp import BoxQP, QPError
from controller.direct import condense
from controller.hiloc import OnlineStep, OpenLoop
from controller.method import TrialOutcome
from controller.sweep import Linearization, SweepData


@dataclass
class Alg1Result:
    U: np.ndarray
    X: np.ndarray            # model prediction
    cost: float              # predicted cost
    iterations: int
    status: str
    sweep: SweepData         # along (X, U) with du = 0: feeds FB
    recoveries: int = 0
    costs: list = field(default_factory=list)


def projected_gradient_residual(problem, sweep: SweepData, U: np.ndarray) -> float:
    """First-order optimality of U for the model problem: |U - clip(U - grad)|_inf."""
    g = sweep.h  # l_u + B'p with p the plain adjoint (du = 0): the reduced gradient
    return float(np.abs(U - np.clip(U - g, problem.lo, problem.hi)).max())


def _closed_loop_pass(problem, model, lin: Linearization, alpha: float):
    """Algorithm 2 on the model: update computed in the forward pass from predicted dx."""
    sweep = lin.decoupled(np.zeros_like(lin.U))
    pol = OnlineStep(problem, sweep, lin.X, lin.U, alpha)
    N = problem.N
    X = np.empty_like(lin.X)
    U = np.empty_like(lin.U)
    X[0] = problem.x0
    for j in range(N):
        U[j] = np.clip(pol(j, X[j]), problem.lo, problem.hi)
        X[j + 1] = model.step(X[j], U[j])
    return X, U


def algorithm1(problem, model, U0: np.ndarray | None = None, hessian: str = "ddp",
               max_iter: int = 200, eps_I: float = 1e-10, eps_u: float = 1e-7,
               alpha_min: float = 1.0 / 4096, on_iter=None) -> Alg1Result:
    """Algorithm 1 to convergence on the model (see the module docstring)."""
    N, m = problem.N, problem.m
    U = np.zeros((N, m)) if U0 is None else np.clip(np.asarray(U0, float), problem.lo, problem.hi)
    X = model.rollout(problem.x0, U)
    cost = problem.cost(X, U)
    dX = np.zeros_like(X)
    qp = BoxQP(m)
    costs = [cost]
    alpha, recoveries, status, it = 1.0, 0, "iteration budget spent", 0
    for it in range(1, max_iter + 1):
        lin = Linearization(problem, model, X, U, hessian)
        accepted = None
        for mode in ("literal", "no-dx", "closed-loop"):
            a = alpha
            while a >= alpha_min:
                if mode == "closed-loop":
                    Xn, Un = _closed_loop_pass(problem, model, lin, a)
                    dU = Un - U
                else:
                    dU, _ = lin.coupled(dX if mode == "literal" else np.zeros_like(dX), a,
                                        problem.lo, problem.hi, qp)
                    Un = np.clip(U + dU, problem.lo, problem.hi)
                    Xn = model.rollout(problem.x0, Un)
                cn = problem.cost(Xn, Un)
                if cn < cost:
                    accepted = (Xn, Un, cn, dU, a)
                    break
                a *= 0.5
            if accepted:
                break
            recoveries += 1
        if accepted is None:
            status = "stalled: no descent in any mode (at a local optimum of the model problem)"
            break
        Xn, Un, cn, dU, a = accepted
        change = cost - cn
        dX = Xn - X
        X, U, cost = Xn, Un, cn
        costs.append(cost)
        alpha = min(1.0, 2 * a)
        if on_iter:
            on_iter(it, cost, a)
        if change <= eps_I * abs(cost) and np.linalg.norm(dU, axis=1).sum() <= eps_u * N:
            status = "converged"
            break
    final = Linearization(problem, model, X, U, hessian).decoupled(np.zeros_like(U))
    if status != "converged" and projected_gradient_residual(problem, final, U) < 1e-9:
        status = "converged"
    return Alg1Result(U, X, cost, it, status, final, recoveries, costs)


class _OneTrial:
    """Shared bookkeeping of the one-trial methods."""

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


class FF(_OneTrial):
    name = "FF"

    def __init__(self, problem, solution: Alg1Result):
        super().__init__(problem)
        self.solution = solution

    def next_policy(self):
        return OpenLoop(self.solution.U)


class FB(_OneTrial):
    name = "FB"

    def __init__(self, problem, solution: Alg1Result):
        super().__init__(problem)
        self.solution = solution

    @property
    def reference(self) -> np.ndarray:
        return self.solution.X   # the feedback acts on x - x* of the model's prediction

    def next_policy(self):
        s = self.solution
        return OnlineStep(self.problem, s.sweep, s.X, s.U, 1.0)


class RTIPolicy:
    """Re-optimise every `every` steps from the measured state: one Algorithm 1
    iteration (full step, alpha = 1) on the shrinking horizon, warm-started.

    Each re-optimisation starts Algorithm 1 afresh from the measured state, so its
    dx^{i-1} is zero (as Algorithm 1's dx^0); feeding it the difference between the new
    prediction and the previous plan instead was measured 3.6x worse on the arm."""

    updates = None

    def __init__(self, problem, model, U_init: np.ndarray, every: int = 1, hessian: str = "ddp"):
        self.problem, self.model = problem, model
        self.U = np.array(U_init, float)
        self.every = max(1, int(every))
        self.hessian = hessian
        self.qp = BoxQP(problem.m)
        self.reopts = 0
        self.failures = 0

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        if j % self.every == 0 and j < self.problem.N - 1:
            self._reoptimise(j, np.asarray(x, float))
        return self.U[j]

    def _reoptimise(self, j, x):
        tail = self.problem.tail(j, x)
        Ut = self.U[j:]
        Xt = self.model.rollout(x, Ut)
        lin = Linearization(tail, self.model, Xt, Ut, self.hessian)
        try:
            dU, _ = lin.coupled(np.zeros_like(Xt), 1.0, tail.lo, tail.hi, self.qp)
        except QPError:
            self.failures += 1   # keep the plan: never send an unsolved update
            return
        self.U[j:] = np.clip(Ut + dU, tail.lo, tail.hi)
        self.reopts += 1


class RTIMPC(_OneTrial):
    name = "RTI"

    def __init__(self, problem, model, U_init: np.ndarray, every: int = 1, hessian: str = "ddp"):
        super().__init__(problem)
        self.model, self.U_init, self.every, self.hessian = model, U_init, every, hessian

    def next_policy(self):
        return RTIPolicy(self.problem, self.model, self.U_init, self.every, self.hessian)


class LinearMPCPolicy:
    """Receding-horizon cLQR from the measured state (LTI model (Ad, Bd))."""

    updates = None

    def __init__(self, problem, Ad: np.ndarray, Bd: np.ndarray, horizon: int):
        if horizon < 1:
            raise ValueError(f"MPC horizon: expected >= 1, got {horizon}")
        self.problem, self.Ad, self.Bd, self.horizon = problem, Ad, Bd, horizon
        self._qp: dict[int, tuple] = {}

    def _horizon_qp(self, H: int):
        """Cost of H steps as 1/2 U'GU + (F x)'U, cached per horizon length (LTI)."""
        if H not in self._qp:
            p = self.problem
            n, m = p.n, p.m
            Phi, Gam = condense(self.Ad, self.Bd, H)
            Gx = Gam.reshape(H + 1, n, H * m)[:H]
            G = np.einsum("kia,ij,kjb->ab", Gx, p.Qd, Gx, optimize=True) + np.kron(np.eye(H), p.Rd)
            SG = np.einsum("ij,kjc->kic", p.Sd, Gx).reshape(H * m, H * m)
            G = G + SG + SG.T
            G = 0.5 * (G + G.T)
            # linear term: x0-dependent, f = F x0
            Px = Phi[:H]                                           # (H, n, n): x_k = Px_k x0 + ...
            F = (np.einsum("kia,ij,kjb->ab", Gx, p.Qd, Px, optimize=True)
                 + np.einsum("ij,kjb->kib", p.Sd, Px).reshape(H * m, n))
            import daqp
            model = daqp.Model()
            lo, hi = np.tile(p.lo, H), np.tile(p.hi, H)
            flag, _ = model.setup(G, np.zeros(H * m), np.zeros((0, H * m)), hi, lo)
            if flag < 0:
                raise QPError(f"daqp setup failed for the MPC horizon {H} (flag {flag})")
            model.settings = {"primal_tol": 1e-10, "dual_tol": 1e-10}
            self._qp[H] = (model, F)
        return self._qp[H]

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        H = min(self.horizon, self.problem.N - j)
        model, F = self._horizon_qp(H)
        model.update(f=F @ x)
        z, _, flag, _ = model.solve()
        if flag < 1:
            raise QPError(f"MPC QP failed at step {j} (daqp flag {flag})")
        return z[: self.problem.m]


class LinearMPC(_OneTrial):
    def __init__(self, problem, Ad, Bd, horizon: int):
        super().__init__(problem)
        self.name = f"MPC({horizon})"
        self.Ad, self.Bd, self.horizon = Ad, Bd, horizon

    def next_policy(self):
        return LinearMPCPolicy(self.problem, self.Ad, self.Bd, self.horizon)
