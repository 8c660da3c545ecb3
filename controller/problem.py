"""Optimal control problems in discrete time, and the discrete models the solvers use.

A problem is a value: time grid (N intervals of dt, zero-order-hold controls), running
cost l_k(x_k, u_k) per interval and terminal cost phi(x_N) with first and second
derivatives (batched over k), box bounds and the initial state. Solvers take a problem
and a model; neither knows where the measured trajectories come from.

Two concrete problems:
- `LQRProblem`: the cLQR of Section V, eq. (23), discretised exactly (the period's cost
  1/2 int x'Qx + u'Ru under zero-order hold, Van Loan), no terminal cost;
- `ArmReachProblem`: the reaching task of Section VI, eq. (26)-(27); the integral is the
  left rectangle rule l_k = dt [e_k' Q e_k + u_k' R u_k] with e_k = r_E(q_k) - r_Ed(t_k).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
import functools
import math

import numpy as np

from plants.arm import ArmModel
from plants.fields import Settings, SettingError, choice, flag, number, table, text, vector
from plants.lti import LTISystem
from plants.params import NOMINAL, PRESETS, TORQUE_LIMIT, X0, check_arm_overrides
from plants.params_file import load_params_file


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, got NaN or infinity")
    return a


def check_pd(name: str, M: np.ndarray) -> np.ndarray:
    M = _finite(name, M)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"{name}: expected a square matrix, got shape {M.shape}")
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name}: expected a symmetric matrix")
    if np.linalg.eigvalsh(M).min() <= 0:
        raise ValueError(f"{name}: expected a positive definite matrix")
    return M


@dataclass
class StageDerivs:
    """Derivatives of the running costs l_k, each batched over k = 0..N-1."""

    lx: np.ndarray   # (N, n)
    lu: np.ndarray   # (N, m)
    lxx: np.ndarray  # (N, n, n)
    lux: np.ndarray  # (N, m, n)
    luu: np.ndarray  # (N, m, m)


@dataclass
class OCP:
    """Base: grid, bounds, initial state and input checks. Subclasses give the costs."""

    N: int
    dt: float
    x0: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self):
        if int(self.N) != self.N or self.N < 1:
            raise ValueError(f"N: expected a positive integer, got {self.N}")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"dt: expected a positive finite period, got {self.dt}")
        self.N = int(self.N)
        self.x0 = _finite("x0", self.x0).reshape(-1)
        self.lo = _finite("lo", self.lo).reshape(-1)
        self.hi = _finite("hi", self.hi).reshape(-1)
        if self.lo.shape != self.hi.shape:
            raise ValueError(f"bounds: lo has shape {self.lo.shape}, hi has {self.hi.shape}")
        if np.any(self.lo > self.hi):
            k = int(np.argmax(self.lo > self.hi))
            raise ValueError(f"bounds: expected lo <= hi, got lo[{k}] = {self.lo[k]} > hi[{k}] = {self.hi[k]}")

    @property
    def n(self) -> int:
        return self.x0.shape[0]

    @property
    def m(self) -> int:
        return self.lo.shape[0]

    @property
    def T(self) -> float:
        return self.N * self.dt

    def times(self) -> np.ndarray:
        return np.arange(self.N) * self.dt

    def check_trajectory(self, X: np.ndarray, U: np.ndarray, name: str = "trajectory"):
        """X (N+1, n) and U (N, m), finite; a clear ValueError otherwise."""
        X = np.asarray(X, float)
        U = np.asarray(U, float)
        if X.shape != (self.N + 1, self.n):
            raise ValueError(f"{name}: expected states of shape ({self.N + 1}, {self.n}), got {X.shape}")
        if U.shape != (self.N, self.m):
            raise ValueError(f"{name}: expected controls of shape ({self.N}, {self.m}), got {U.shape}")
        _finite(f"{name} states", X)
        _finite(f"{name} controls", U)
        return X, U

    def check_state(self, x: np.ndarray, name: str = "measured state") -> np.ndarray:
        x = np.asarray(x, float)
        if x.shape != (self.n,):
            raise ValueError(f"{name}: expected shape ({self.n},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name}: expected finite values, got {x}")
        return x

    def clip(self, U: np.ndarray) -> np.ndarray:
        return np.clip(U, self.lo, self.hi)

    def cost(self, X: np.ndarray, U: np.ndarray) -> float:
        X, U = self.check_trajectory(X, U)
        return float(self.stage_cost(X[:-1], U).sum() + self.terminal_cost(X[-1]))

    # subclasses
    def stage_cost(self, X: np.ndarray, U: np.ndarray, k0: int = 0) -> np.ndarray:
        """l_k for k = k0, k0+1, ...: X and U hold the states and controls of those steps."""
        raise NotImplementedError

    def stage_derivs(self, X: np.ndarray, U: np.ndarray, k0: int = 0) -> StageDerivs:
        raise NotImplementedError

    def tail(self, k0: int, x0: np.ndarray) -> "Tail":
        """The same problem over steps k0..N-1 from x0 (shrinking-horizon MPC)."""
        return Tail(N=self.N - k0, dt=self.dt, x0=x0, lo=self.lo, hi=self.hi, base=self, k0=k0)

    def terminal_cost(self, xN: np.ndarray) -> float:
        return 0.0

    def terminal_derivs(self, xN: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(self.n), np.zeros((self.n, self.n))


@dataclass
class LQRProblem(OCP):
    """1/2 int x'Qx + u'Ru dt with x' = Ax + Bu (the true or the model's (A, B) only
    enters the cost through the exact ZOH discretisation of the cost, see `make`)."""

    Qd: np.ndarray = None
    Sd: np.ndarray = None   # (m, n): the period's cross term u' Sd x
    Rd: np.ndarray = None

    def __post_init__(self):
        super().__post_init__()
        n, m = self.n, self.m
        self.Qd = _finite("Qd", self.Qd)
        self.Sd = _finite("Sd", self.Sd)
        self.Rd = check_pd("Rd", self.Rd)
        if self.Qd.shape != (n, n) or self.Sd.shape != (m, n) or self.Rd.shape != (m, m):
            raise ValueError(f"LQR weights: expected Qd ({n},{n}), Sd ({m},{n}), Rd ({m},{m}); "
                             f"got {self.Qd.shape}, {self.Sd.shape}, {self.Rd.shape}")

    @classmethod
    def make(cls, system: LTISystem, Q: np.ndarray, R: np.ndarray, x0: np.ndarray, lo, hi,
             dt: float, N: int) -> "LQRProblem":
        """The period's cost is discretised exactly with `system`: a controller passes its
        model (it knows nothing else); an evaluation of trials passes the true system."""
        check_pd("R", R)
        Qd, Sd, Rd = system.discretize_cost(np.asarray(Q, float), np.asarray(R, float), dt)
        m = system.m
        return cls(N=N, dt=dt, x0=x0, lo=np.broadcast_to(lo, (m,)), hi=np.broadcast_to(hi, (m,)),
                   Qd=Qd, Sd=Sd, Rd=Rd)

    def stage_cost(self, X, U, k0=0):
        return (0.5 * np.einsum("ki,ij,kj->k", X, self.Qd, X)
                + np.einsum("ki,ij,kj->k", U, self.Sd, X)
                + 0.5 * np.einsum("ki,ij,kj->k", U, self.Rd, U))

    def stage_derivs(self, X, U, k0=0):
        N = X.shape[0]
        return StageDerivs(
            lx=X @ self.Qd + U @ self.Sd,
            lu=U @ self.Rd + X @ self.Sd.T,
            lxx=np.broadcast_to(self.Qd, (N,) + self.Qd.shape),
            lux=np.broadcast_to(self.Sd, (N,) + self.Sd.shape),
            luu=np.broadcast_to(self.Rd, (N,) + self.Rd.shape),
        )


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile 10 tau^3 - 15 tau^4 + 6 tau^5 on [0, 1]."""
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


@dataclass
class ArmReachProblem(OCP):
    """Section VI: A -> B -> A with the end effector, x held, y on a minimum-jerk path."""

    Q: np.ndarray = None          # (2, 2) position-error weight
    R: np.ndarray = None          # (3, 3) torque weight
    kinematics: ArmModel = field(default=None, repr=False)
    lift: float = 0.2             # |B - A| along y [m]
    gauss_newton: bool = True     # l_xx without the kinematic second-derivative term

    def __post_init__(self):
        super().__post_init__()
        self.Q = check_pd("Q", self.Q)
        self.R = check_pd("R", self.R)
        if self.Q.shape != (2, 2) or self.R.shape != (3, 3):
            raise ValueError(f"arm weights: expected Q (2, 2) and R (3, 3), got {self.Q.shape}, {self.R.shape}")
        if self.kinematics is None:
            self.kinematics = ArmModel(NOMINAL)
        self.A = self.kinematics.ee(self.x0[:3])
        self.B = self.A + np.array([0.0, self.lift])
        self.r_des = self.desired(self.times())

    @classmethod
    def paper(cls, dt: float = 1e-3, T: float = 4.0) -> "ArmReachProblem":
        N = round(T / dt)
        if abs(N * dt - T) > 1e-9 * T:
            raise ValueError(f"control period: T = {T} s is not a multiple of dt = {dt} s")
        return cls(N=N, dt=dt, x0=np.array(X0),
                   lo=np.full(3, -TORQUE_LIMIT), hi=np.full(3, TORQUE_LIMIT),
                   Q=np.diag([500.0, 100.0]), R=np.diag([1.0, 1.0, 50.0]))

    def desired(self, t: np.ndarray) -> np.ndarray:
        """r_Ed(t): the desired end-effector path, shape (len(t), 2)."""
        t = np.asarray(t, float)
        half = self.T / 2
        up = t <= half
        tau = np.where(up, t / half, t / half - 1.0)
        s = np.where(up, min_jerk(np.clip(tau, 0, 1)), 1.0 - min_jerk(np.clip(tau, 0, 1)))
        r = np.empty(t.shape + (2,))
        r[..., 0] = self.A[0]
        r[..., 1] = self.A[1] + (self.B[1] - self.A[1]) * s
        return r

    def error(self, X: np.ndarray, k0: int = 0) -> np.ndarray:
        return self.kinematics.ee(X[:, :3]) - self.r_des[k0: k0 + X.shape[0]]

    def stage_cost(self, X, U, k0=0):
        e = self.error(X, k0)
        return self.dt * (np.einsum("ki,ij,kj->k", e, self.Q, e) + np.einsum("ki,ij,kj->k", U, self.R, U))

    def stage_derivs(self, X, U, k0=0):
        N, dt = X.shape[0], self.dt
        q = X[:, :3]
        e = self.error(X, k0)
        J = self.kinematics.ee_jac(q)            # (N, 2, 3)
        Qe = e @ self.Q                          # (N, 2)
        lx = np.zeros((N, 6))
        lx[:, :3] = 2 * dt * (Qe[:, None, :] @ J)[:, 0]
        lxx = np.zeros((N, 6, 6))
        lxx[:, :3, :3] = 2 * dt * (np.swapaxes(J, 1, 2) @ (self.Q @ J))
        if not self.gauss_newton:
            Hs = self.kinematics.ee_hess(q)      # (N, 2, 3, 3)
            lxx[:, :3, :3] += 2 * dt * np.einsum("ki,kiab->kab", Qe, Hs)
        return StageDerivs(
            lx=lx,
            lu=2 * dt * U @ self.R,
            lxx=lxx,
            lux=np.zeros((N, 3, 6)),
            luu=np.broadcast_to(2 * dt * self.R, (N, 3, 3)),
        )


@dataclass
class Tail(OCP):
    """A problem's steps k0..N-1 from a given state; costs are the base problem's."""

    base: OCP = field(default=None, repr=False)
    k0: int = 0

    def stage_cost(self, X, U, k0=0):
        return self.base.stage_cost(X, U, self.k0 + k0)

    def stage_derivs(self, X, U, k0=0):
        return self.base.stage_derivs(X, U, self.k0 + k0)

    def terminal_cost(self, xN):
        return self.base.terminal_cost(xN)

    def terminal_derivs(self, xN):
        return self.base.terminal_derivs(xN)


# ---- discrete models (used for derivatives, and by the baselines for prediction) ----

class LinearModel:
    """x_{k+1} = Ad x_k + Bd u_k."""

    def __init__(self, Ad: np.ndarray, Bd: np.ndarray):
        self.Ad = np.asarray(Ad, float)
        self.Bd = np.asarray(Bd, float)
        self.n, self.m = self.Bd.shape

    @classmethod
    def from_system(cls, system: LTISystem, dt: float) -> "LinearModel":
        return cls(*system.discretize(dt))

    def step(self, x, u):
        return self.Ad @ x + self.Bd @ u

    def rollout(self, x0, U):
        X = np.empty((len(U) + 1, self.n))
        X[0] = x0
        for k in range(len(U)):
            X[k + 1] = self.Ad @ X[k] + self.Bd @ U[k]
        return X

    def jacobians(self, X, U):
        N = U.shape[0]
        return (np.broadcast_to(self.Ad, (N, self.n, self.n)),
                np.broadcast_to(self.Bd, (N, self.n, self.m)))


class ArmDiscreteModel:
    """The arm over one control period: RK4 with `substeps` steps, u held (ZOH)."""

    def __init__(self, model: ArmModel, dt: float, substeps: int = 1):
        self.model = model
        self.dt = dt
        self.substeps = substeps
        self.n, self.m = 6, 3

    def step(self, x, u):
        return self.model.step(x, u, self.dt, self.substeps)

    def step_list(self, x: list, u: list) -> list:
        """`step` on Python floats (lists): the fast path for one state at a time."""
        f = self.model.f_scalar
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            k1 = f(x, u)
            k2 = f([a + 0.5 * h * b for a, b in zip(x, k1)], u)
            k3 = f([a + 0.5 * h * b for a, b in zip(x, k2)], u)
            k4 = f([a + h * b for a, b in zip(x, k3)], u)
            x = [a + h / 6.0 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
        return x

    def rollout(self, x0, U):
        """Sequential simulation with Python floats (batched NumPy is slow for one state)."""
        X = np.empty((len(U) + 1, 6))
        x = [float(v) for v in x0]
        X[0] = x
        for k, u in enumerate(U.tolist()):
            x = self.step_list(x, u)
            X[k + 1] = x
        return X

    def jacobians(self, X, U):
        _, A, B = self.model.step_jac(X[: len(U)], U, self.dt, self.substeps)
        return A, B

    def problem_with_it(self) -> str | None:
        """Why a sweep cannot use this model, or None: its mass matrix must be finite and
        positive definite, well enough conditioned for a Cholesky factor, over every pose
        (it depends on the relative angles only: a grid of them, the extremes included),
        and one RK4 period from rest at x0 must not grow (friction or cables too stiff for
        the step make the discrete model blow up, and the sweep with it)."""
        rel = np.linspace(-math.pi, math.pi, 9)
        q = np.stack(np.meshgrid(rel, rel, indexing="ij"), -1).reshape(-1, 2)
        with np.errstate(all="ignore"):
            M = self.model.mass_matrix(np.concatenate([np.zeros((len(q), 1)), q], axis=1))
            if not np.all(np.isfinite(M)):
                return "its mass matrix is not finite"
            eig = np.linalg.eigvalsh(M)
            if eig.min() <= 0 or not np.all(eig.max(axis=1) <= MAX_MASS_CONDITION * eig.min(axis=1)):
                worst = float(np.max(eig.max(axis=1) / np.maximum(eig.min(axis=1), 1e-300)))
                return (f"its mass matrix is not positive definite over the workspace (condition "
                        f"{worst:.3g}, at most {MAX_MASS_CONDITION:g}): the masses and inertias disagree")
            x, A, B = self.model.step_jac(np.array(X0, float), np.zeros(3), self.dt, self.substeps)
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
                return "one step from x0 is not finite"
            growth = float(np.max(np.abs(np.linalg.eigvals(A))))
        if growth > MAX_STEP_GROWTH:
            return (f"one RK4 step of {self.dt / self.substeps * 1e3:g} ms grows by x{growth:.3g} from rest "
                    f"(at most {MAX_STEP_GROWTH}): friction or cables too stiff for the step; "
                    "raise model.substeps or check the parameters")
        return None


@functools.lru_cache(maxsize=256)
def model_problem(params, dt: float, substeps: int) -> str | None:
    """ArmDiscreteModel.problem_with_it of these parameters, once per model (~1.5 ms: a
    campaign builds the same configurations many times)."""
    return ArmDiscreteModel(ArmModel(params), dt, substeps).problem_with_it()


# A usable model (ArmDiscreteModel.problem_with_it): the nominal arm's mass matrix has a
# condition of about 230 over the workspace; 1e8 leaves a Cholesky factor 8 digits. A
# physical arm does not grow from rest (the nominal step: 1.0); RK4 past its stability
# limit grows by x40 at b = 5 N m s/rad, x9e5 at b = 50.
MAX_MASS_CONDITION = 1e8
MAX_STEP_GROWTH = 1.01


# ---- the task and the model as settings (the harness's [task] and [model] sections) ------

Preset = StrEnum("Preset", {name: name for name in PRESETS})


# Memory per step of a trial, measured (peak RSS of `hil run`, virtual bus, 2 trials): 113
# MiB at 4000 steps, 293 at 32000, 523 at 64000, i.e. 85 MiB + 7.5 kB per step (the sweep's
# (N, 6, 6) arrays alone peak at 4.4 kB per step, tracemalloc); 10 kB with margin. 200k
# steps keep a session under 2 GiB, well under a 24 GiB machine. (Reading a log back,
# analyze or resume, holds about 16 kB per step of every trial.)
MAX_STEPS = 200_000
SESSION_BYTES_PER_STEP = 10_000
# Larger weights overflow the cost's derivatives or the sweep's eigenvalue floor (1e308:
# LinAlgError); 1e12 still runs a session end to end (checked at T = 0.2 s).
MAX_WEIGHT = 1e12


@dataclass(frozen=True)
class ArmTask(Settings):
    """The reaching task of Section VI (the [task] section); `problem()` builds it."""

    T: float = number(4.0, positive=True)           # s, a trial's duration (a multiple of dt)
    dt: float = number(1e-3, positive=True)         # s, the control period (SYNC period)
    Q: tuple = vector((500.0, 100.0), 2, positive=True)     # 1/m^2 s, weights of the x_E, y_E tracking error
    R: tuple = vector((1.0, 1.0, 50.0), 3, positive=True)   # 1/(N m)^2 s, weights of the three torques
    u_max: float = number(TORQUE_LIMIT, positive=True)     # N m, the torque box +-u_max (at most the drives')
    lift: float = number(0.2)                       # m, how far the desired path lifts y_E (eq. 27)
    gauss_newton: bool = flag(True)                 # the cost's Hessian without the kinematics' curvature

    def check(self) -> None:
        steps = self.T / self.dt
        if abs(steps - round(steps)) > 1e-9 * steps:
            raise SettingError("T", f"expected a multiple of task.dt = {self.dt} s, got {self.T} s")
        if round(steps) > MAX_STEPS:
            gib = SESSION_BYTES_PER_STEP * 100_000 / 2**30
            raise SettingError("T", f"{self.T:g} s at dt = {self.dt:g} s is {round(steps)} steps; "
                               f"at most {MAX_STEPS} steps fit (about {gib:.1f} GiB per 100k steps)")
        for name in ("Q", "R"):
            for i, w in enumerate(getattr(self, name)):
                if w > MAX_WEIGHT:
                    raise SettingError(f"{name}[{i}]", f"expected a weight of at most {MAX_WEIGHT:g}, "
                                       f"got {w!r}")
        if self.u_max > TORQUE_LIMIT:
            raise SettingError("u_max", f"expected at most the drives' limit {TORQUE_LIMIT} N m, "
                               f"got {self.u_max}")

    def problem(self) -> ArmReachProblem:
        return ArmReachProblem(N=round(self.T / self.dt), dt=self.dt, x0=np.array(X0),
                               lo=np.full(3, -self.u_max), hi=np.full(3, self.u_max),
                               Q=np.diag(self.Q), R=np.diag(self.R), lift=self.lift,
                               gauss_newton=self.gauss_newton)


@dataclass(frozen=True)
class ModelSettings(Settings):
    """The controller's model (the [model] section): a preset, overrides, RK4 substeps."""

    preset: Preset = choice(Preset.NOMINAL)          # the parameter table the model starts from (plants/params.py)
    params: dict = table(check_arm_overrides)        # arm parameter overrides of the preset, NAME = value (SI)
    substeps: int = number(1, positive=True, integer=True)   # RK4 steps per control period in the model
    params_file: str = text("")   # a learned model (plants.params_file): under `params`

    def check(self) -> None:
        # the range rules live in ArmParams: building the parameters here is the check
        learned = {}
        if self.params_file:
            try:
                learned = load_params_file(self.params_file)
            except ValueError as exc:
                raise SettingError("params_file", str(exc)) from None
        try:
            arm = PRESETS[self.preset].with_values(**{**learned, **self.params})
        except ValueError as exc:
            raise SettingError("params", str(exc)) from None
        object.__setattr__(self, "_arm_params", arm)   # not a field: as_dict, ==, hash ignore it

    def arm_params(self):
        return self._arm_params

    def model(self, dt: float) -> ArmDiscreteModel:
        return ArmDiscreteModel(ArmModel(self._arm_params), dt, self.substeps)
