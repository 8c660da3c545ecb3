"""The baselines, all on the same model as HIL-OC.

- `algorithm1`: Algorithm 1 (model in the loop) to convergence: the cLQR subproblem
  (4)-(7) around the model's prediction, forward prediction with the model, a line
  search on the step (17); stops when the projected-gradient residual is below `gtol`.
- `FF`: Algorithm 1's solution applied open loop.
- `FB`: Algorithm 1's solution plus the online QP (15) with alpha = 1 around the
  model-predicted trajectory (the locally optimal feedback).
- `RTIMPC` (controller.rti): Diehl's real-time iteration from the measured state.
- `LinearMPC`: receding horizon n_t, from the measured state, for LTI models: the
  condensed box QP over the horizon, solved exactly by daqp with a warm start.

Each is a one-trial `controller.method.Method`, as HIL-OC is, so one runner drives them all.

The subproblem step (`step`). "exact" (default) solves the subproblem (4)-(7) exactly, by
the Riccati box QP of controller.riccati_qp (with the Gauss-Newton cost Hessian: on the
cLQR the subproblem is the problem, one step reaches the optimum), then backtracks
u + a du from a = 1. "paper" is the paper's backward pass (12)-(15): the QP (15) per
step, with the feedback part evaluated on the *previous* iteration's state change
dx^{i-1}; that is a block Gauss-Seidel sweep on the subproblem and converges linearly
(measured on the cLQR n = 20, eigenvalues in [-0.5, 0.5], s = 0.4: the cost error falls
by a factor of ~0.96 per iteration, a residual of 1e-2 after 200). Both have the same
fixed point, so FF and FB do not depend on the choice once converged; "paper" is kept
for comparison. It can also stall (no decrease for any alpha): then it first drops
dx^{i-1} (a pure projected-Newton step on the current prediction), and if that fails
too, runs the update closed-loop in the model's forward pass (the QP sees the predicted
dx of the new iterate, as Algorithm 2 does with the robot).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.boxqp import BoxQP, QPError
from controller.direct import condense
from controller.hiloc import OnlineStep, OpenLoop
from controller.method import OneTrialMethod
from controller.riccati_qp import RiccatiBoxQP
from controller.rti import RTIMPC, RTIPolicy, gauss_newton_qp  # noqa: F401 (RTI lives in controller.rti)
from controller.sweep import Linearization, SweepData

STEPS = ("exact", "paper")
ROUNDING = 1e-13   # relative: below this a cost change is rounding (measured ~3e-14 on the arm)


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
    residual: float = float("nan")   # projected-gradient residual at U (model problem)
    reason: str = ""                  # why it stopped (the test that held, or the failure)

    @property
    def converged(self) -> bool:
        return self.status == "converged"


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


def _residual(problem, lqp, U) -> float:
    """Projected-gradient residual of U from the subproblem's data at du = 0 (its reduced
    gradient there is the model problem's gradient: the exact discrete adjoint)."""
    g = lqp.gradient(np.zeros((len(U) + 1, problem.n)), np.zeros_like(U))
    return float(np.abs(U - np.clip(U - g, problem.lo, problem.hi)).max())


def _paper_step(problem, model, lin, X, U, dX, cost, alpha, alpha_min, qp):
    """The paper's (12)-(15) with its recoveries: (X, U, cost, dU, alpha, recoveries) or
    None when no mode decreases the cost."""
    recoveries = 0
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
                return Xn, Un, cn, dU, a, recoveries
            a *= 0.5
        recoveries += 1
    return None


def algorithm1(problem, model, U0: np.ndarray | None = None, hessian: str = "ddp",
               max_iter: int = 200, eps_I: float = 0.0, eps_u: float = 0.0,
               alpha_min: float = 1.0 / 4096, on_iter=None, step: str = "exact",
               gtol: float = 1e-9) -> Alg1Result:
    """Algorithm 1 to convergence on the model (see the module docstring).

    Converged: the projected-gradient residual |U - clip(U - grad)|_inf is at most
    `gtol`, or (step "exact") the subproblem's predicted decrease, the Newton decrement,
    is below the cost's rounding (ROUNDING |I|: on the arm the cost's last digits are
    noise at ~3e-14 |I|, reached at a residual of ~1e-7 with Newton steps of ~5e-9 N m).
    Otherwise `status` says why it stopped (budget, no descent, the paper's test);
    `reason` and `residual` say how far it got. The paper's test (|dI| <= eps_I |I| and
    sum_k |du_k| <= eps_u N) is off by default: with 1e-10 and 1e-7 it stopped the arm at
    a residual of 3.8e-6."""
    if step not in STEPS:
        raise ValueError(f"Algorithm 1 step: expected one of {STEPS}, got {step!r}")
    N, m = problem.N, problem.m
    U = np.zeros((N, m)) if U0 is None else np.clip(np.asarray(U0, float), problem.lo, problem.hi)
    X = model.rollout(problem.x0, U)
    cost = problem.cost(X, U)
    dX = np.zeros_like(X)
    qp = BoxQP(m)
    costs = [cost]
    alpha, recoveries, status, it = 1.0, 0, "iteration budget spent", 0
    reason = ""
    lower = upper = None
    residual = float("nan")
    for it in range(1, max_iter + 1):
        lqp = gauss_newton_qp(problem, model, X, U, 0)
        residual = _residual(problem, lqp, U)
        if residual <= gtol:
            status, it = "converged", it - 1
            reason = f"projected-gradient residual {residual:.1e} <= gtol {gtol:g}"
            break
        if step == "exact":
            accepted = None
            sol = RiccatiBoxQP(lqp).solve(np.zeros(problem.n), lower, upper)
            lower, upper = sol.lower, sol.upper
            decrement = -lqp.objective(sol.dx, sol.du)   # the subproblem's predicted decrease
            if decrement <= ROUNDING * abs(cost):
                status, it = "converged", it - 1
                reason = (f"Newton decrement {decrement:.1e} below the cost's rounding "
                          f"({ROUNDING:g} |I|), residual {residual:.1e}")
                break
            a = alpha   # twice the last accepted step: on stiff models each halving is a rollout
            while a >= alpha_min:
                Un = np.clip(U + a * sol.du, problem.lo, problem.hi)
                Xn = model.rollout(problem.x0, Un)
                cn = problem.cost(Xn, Un)
                if cn < cost:
                    accepted = (Xn, Un, cn, Un - U, a)
                    break
                a *= 0.5
        else:
            lin = Linearization(problem, model, X, U, hessian)
            res = _paper_step(problem, model, lin, X, U, dX, cost, alpha, alpha_min, qp)
            accepted = None if res is None else res[:5]
            recoveries += 3 if res is None else res[5]
        if accepted is None:
            status = (f"stalled: no descent with a step of at least {alpha_min:g} "
                      f"(projected-gradient residual {residual:.2e} > gtol {gtol:g})")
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
            status = "stopped: the paper's test (cost change and step below eps_I, eps_u)"
            break
    final = Linearization(problem, model, X, U, hessian).decoupled(np.zeros_like(U))
    residual = projected_gradient_residual(problem, final, U)
    if status != "converged" and residual <= gtol:
        status, reason = "converged", f"projected-gradient residual {residual:.1e} <= gtol {gtol:g}"
    reason = reason or f"{status}, projected-gradient residual {residual:.1e}"
    return Alg1Result(U, X, cost, it, status, final, recoveries, costs, residual, reason)


class FF(OneTrialMethod):
    name = "FF"

    def __init__(self, problem, solution: Alg1Result):
        super().__init__(problem)
        self.solution = solution

    def next_policy(self):
        return OpenLoop(self.solution.U)


class FB(OneTrialMethod):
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


class LinearMPC(OneTrialMethod):
    def __init__(self, problem, Ad, Bd, horizon: int):
        super().__init__(problem)
        self.name = f"MPC({horizon})"
        self.Ad, self.Bd, self.horizon = Ad, Bd, horizon

    def next_policy(self):
        return LinearMPCPolicy(self.problem, self.Ad, self.Bd, self.horizon)
