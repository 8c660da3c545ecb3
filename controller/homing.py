"""Homing: bring the arm back to x0 before a trial, in real time, over the trial's own loop.

On the real robot nothing resets the arm between trials (the bench's reset is a simulator
service), so before every trial the controller drives the arm back to x0 = (q0, 0) over the
same SYNC loop as a trial, at 1 kHz, from the MEASURED state (12-bit encoder angles and an
alpha-beta velocity estimate: quantised and noisy):

    for j = 0, 1, ...:   x_j = measured;   if done(j, x_j): stop;   u_j = policy(j, x_j)

Reference (`MinJerk`). The minimum-jerk move from the measured start to (q0, 0, 0) in T s,
all joints synchronised, T = max(MIN_DURATION_S, 1.875 max_j |q0_j - q_s_j| / speed) (1.875 =
the profile's peak ds/dtau); a measured start velocity is braked to rest within its own,
shorter T_b by a C2 blend added to it. Both are then stretched by 10 % steps until the
torque the reference's accelerations take, M(q_r) qdd_r, is at most FEEDFORWARD_SHARE of the
box (the box, not the speed, limits joint 1 of the stretched arm: M11 ~ 0.13 kg m^2, ~1.5
rad/s^2 at 0.2 N m). T = 0 when the arm is already within tolerance and at rest.

Tracking: computed torque with the model's own inverse dynamics (ArmModel.inverse_dynamics,
evaluated here in scalar arithmetic from its base parameters, `ScalarInverseDynamics`: the
same numbers in a few us instead of ~90 us), NOMINAL or learned, whatever it is given:

    a = qdd_r + kp (q_r - q) + kd (qd_r - qd_D)                 per joint, 1/s^2 and 1/s
    u = M(q) a + c(q, qd) + visc v_f + tau_c tanh(v_f / v_s) + k (q - q_rest)

Friction near zero velocity. The model's Coulomb term tau_c tanh(v / v_c), v_c = 0.02 rad/s,
fed the measured velocity is a sign function of estimator noise (one count of motion reads as
a 0.14 rad/s blip at 40 Hz) and chatters by +-tau_c; fed the reference velocity alone it
vanishes when the reference stops and the arm stalls a few counts away. So friction is
compensated at the velocity the PD asks for, v_f = qd_r + (kp / kd)(q_r - q) (the PD is a
velocity servo to exactly this: kp e + kd (qd_r - qd) = kd (v_f - qd)), the tanh widened to
the v_f of FRICTION_COUNTS counts of error (or to the model's v_c if that is wider): full
compensation while moving and a few counts off, fading to zero on the target count; smooth
reference and quantised angles only, so no chatter. And at least `coulomb_min` of it: the NOMINAL model has no friction at all, and the
PD in acceleration units cannot make up for it (on the light modes of this arm, M^-1 turns
5 mN m into up to 8 rad/s^2: tens of counts of stall error at any usable kp).

Damping and quantisation. qd_D is the measured velocity through a DAMPING_FILTER_HZ low-pass
(the count-crossing ripple through kd and the arm's 0.13 kg m^2 is otherwise a +-0.1 N m
buzz; the loops, 5-16 rad/s, barely notice 10 Hz); and a joint whose reference is at rest
(|qd_r| <= velocity_tolerance) and which reads on the reference's count gets no damping:
its estimate can only show count-crossing blips there, and damping a blip kicks the arm
back across the count edge, again and again (a dither). Off the count the damping acts,
always back towards the target count. Coriolis terms take the measured velocity.

Saturation. When M a + bias would leave the box, the commanded ACCELERATION is scaled by the
largest s in [0, 1] that keeps every torque inside (the direction of the joint-space motion
is kept; u = s M a + bias, then clipped: exactly within the box), and the reference clock
advances by s dt instead of dt: the reference waits for an arm that cannot follow (there is
no integrator to wind up; a reference running away from a saturated arm would be the same
thing).

`done(j, x)`: the reference clock has reached T, every joint is within tolerance_counts
counts of q0 and every |qd| <= velocity_tolerance, continuously for settle_s. `n_max` is the
number of steps allowed (timeout_s / dt); `status()` and `homing_failure_message` say what
happened. Pure computation: no clocks, no I/O; numpy and plants only. A call costs ~10 us.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import StrEnum
import math
from typing import Sequence

import numpy as np

from plants.arm import ArmModel
from plants.errors import UserError
from plants.fields import Settings, SettingError, choice, number, vector
from plants.params import Q0, TORQUE_LIMIT

COUNTS_PER_REV = 4096
COUNT = 2.0 * math.pi / COUNTS_PER_REV   # rad per encoder count (AS5045, 12 bits)

MIN_DURATION_S = 0.5      # no homing move shorter: 2.5 time constants of the slowest loop (1/5 s)
FEEDFORWARD_SHARE = 0.5   # the reference's model torque uses at most this share of the box;
#                           the rest is for feedback (model error, friction, the start)
PEAK_SPEED = 1.875        # max ds/dtau of s = 10 tau^3 - 15 tau^4 + 6 tau^5 (at tau = 1/2)
PEAK_ACCEL = 10.0 / math.sqrt(3.0)   # max |d2s/dtau2| (at tau = 1/2 -+ sqrt(3)/6)
MIN_BRAKE_S = 0.05        # the shortest braking of a start velocity
FRICTION_COUNTS = 1.5     # the Coulomb compensation's tanh scale, in counts of position error
DAMPING_FILTER_HZ = 10.0  # the damping's velocity low-pass: 4 x above the fastest loop
COULOMB_MIN_MAX = 0.25 * TORQUE_LIMIT


class HomingError(UserError):
    """Homing cannot be done as configured (e.g. the move needs longer than the timeout)."""


class HomingMode(StrEnum):
    AUTO = "auto"     # the bench's reset where the bench offers one, homing otherwise
    HOME = "home"     # always home, also on the bench (to test homing itself)
    RESET = "reset"   # require a bench reset; never home (refuse a rig without a bench)


@dataclass(frozen=True)
class HomingSettings(Settings):
    """The [homing] section: how the arm gets back to x0 between trials."""

    mode: HomingMode = choice(HomingMode.AUTO)   # auto: the bench's reset where there is one, else homing; home: always home; reset: require a bench reset
    # 3 counts = 4.6 mrad per joint, ~2.5 mm at the tip of the stretched arm per joint: a
    # start error well below a trial's tracking error, and reachable against Coulomb friction
    # (coulomb_min's spring reaches its full torque 1.5 counts off)
    tolerance_counts: int = number(3, integer=True, lo=1, hi=COUNTS_PER_REV // 2)
    # rad/s: an arm at rest reads exactly 0 (constant counts); one count of motion reads as
    # a 0.14 rad/s blip at 40 Hz, above 0.05 for 12 ms: "at rest" to the encoders' resolution
    velocity_tolerance: float = number(0.05, positive=True)
    # 1 rad/s: 0.55 m/s at the tip, about a trial's own speeds; the torque box, not the
    # speed, sets the duration of a heavy joint-1 move (the planner stretches it)
    speed: float = number(1.0, positive=True)
    # per-joint PD in acceleration units (the model's mass matrix turns them into torques),
    # critically damped at omega = 5, 8, 16 rad/s (kp = omega^2, kd = 2 omega): light outer
    # joints stiffer. Joint 1's kd is bounded by the velocity noise it turns into torque
    # (M11 kd1 * a 0.14 rad/s count blip = 0.18 N m unfiltered); all loops stay far below
    # the damping filter (63 rad/s) and the estimator (2 pi 40 = 251 rad/s)
    kp: tuple = vector((25.0, 64.0, 256.0), 3, positive=True)
    kd: tuple = vector((10.0, 16.0, 32.0), 3, positive=True)   # 1/s per joint, the PD's damping (see kp above)
    # N m per joint: the Coulomb friction compensated at least, where the model knows less.
    # NOMINAL knows none; real joints have a few per cent of the 0.2 N m box (bearings,
    # motor); 5 mN m = 2.5 % of it. Near the target it acts as a spring saturating at this
    # torque within 1.5 counts, so too much of it stiffens, it does not push past the target
    coulomb_min: tuple = vector((0.005, 0.005, 0.005), 3)
    # 0.25 s: 1.25 time constants of the slowest loop (1/5 s) in which nothing moves
    settle_s: float = number(0.25, nonneg=True)
    # 10 s: a half-turn on joint 1 of the stretched arm (~6 s) plus settling, with margin
    timeout_s: float = number(10.0, positive=True)

    def check(self) -> None:
        kd_max = 2 * math.pi * DAMPING_FILTER_HZ
        for i, (p, d) in enumerate(zip(self.kp, self.kd)):
            if d * d < p:   # damping ratio kd / (2 sqrt(kp)) below 1/2: overshoots the target
                raise SettingError(f"kd[{i}]", f"expected a damping ratio kd / (2 sqrt(kp)) >= 0.5 "
                                   f"with kp[{i}] = {p:g}, i.e. kd >= {math.sqrt(p):.4g}, got {d:g}")
            if d > kd_max:  # the damping loop would reach the damping filter's corner
                raise SettingError(f"kd[{i}]", f"expected at most {kd_max:.3g} 1/s (the damping "
                                   f"filter, {DAMPING_FILTER_HZ:g} Hz), got {d:g}")
        for i, c in enumerate(self.coulomb_min):
            if not 0 <= c <= COULOMB_MIN_MAX:
                raise SettingError(f"coulomb_min[{i}]", f"expected 0 to {COULOMB_MIN_MAX:g} N m "
                                   f"(a quarter of the torque box), got {c:g}")
        if self.timeout_s < MIN_DURATION_S + self.settle_s:
            raise SettingError("timeout_s", f"expected at least the shortest move ({MIN_DURATION_S} s) "
                               f"plus settle_s ({self.settle_s:g} s), got {self.timeout_s:g} s")

    def method(self, bench_reset: bool) -> HomingMode:
        """HOME or RESET for a rig that does (True) or does not offer a bench reset."""
        if self.mode is HomingMode.HOME:
            return HomingMode.HOME
        if self.mode is HomingMode.RESET and not bench_reset:
            raise SettingError("mode", "\"reset\" needs a bench reset, and this rig has none "
                               "(a real robot): use \"auto\" or \"home\"")
        return HomingMode.RESET if bench_reset else HomingMode.HOME


# ---- the reference ---------------------------------------------------------------------------

def min_jerk_duration(distance: float, speed: float, t_min: float = MIN_DURATION_S) -> float:
    """T of a min-jerk move over `distance` rad with peak speed `speed` (1.875 distance / T),
    at least t_min; 0 for no distance."""
    if not distance > 0:
        return 0.0
    return max(t_min, PEAK_SPEED * distance / speed)


class MinJerk:
    """The homing reference, per joint, all joints synchronised:

        q(t) = q_start + v_start T_b b(t / T_b) + h s(t / T),   h = q_goal - q_stop
        s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5   the rest-to-rest minimum-jerk profile (T)
        b(tau) = tau - tau^3 + tau^4 / 2         a start velocity braked to rest in T_b <= T
                                                 (b' = 1 - 3 tau^2 + 2 tau^3), 1/2 for tau >= 1

    q_stop = q_start + v_start T_b / 2 is where the braking alone would stop. At t = 0 it is
    (q_start, v_start, 0), at t >= T (q_goal, 0, 0), twice continuously differentiable in
    between; with v_start = 0 it is exactly the minimum-jerk move. The braking has its own,
    short, time scale: folding v_start into the one quintic over T instead would carry the
    arm further away the longer the move (by ~0.2 v_start T). T = 0: q_goal throughout."""

    def __init__(self, q_start: Sequence[float], q_goal: Sequence[float], duration: float,
                 v_start: Sequence[float] | None = None, brake_s: float = 0.0):
        self.q_start = np.asarray(q_start, float).reshape(3)
        self.q_goal = np.asarray(q_goal, float).reshape(3)
        self.v_start = np.zeros(3) if v_start is None else np.asarray(v_start, float).reshape(3)
        if not (duration >= 0 and math.isfinite(duration)):
            raise ValueError(f"min-jerk duration: expected a finite T >= 0, got {duration!r}")
        if not (0 <= brake_s <= duration):
            raise ValueError(f"min-jerk braking time: expected 0 <= T_b <= T = {duration}, got {brake_s!r}")
        if brake_s == 0 and duration > 0 and np.any(self.v_start != 0):
            raise ValueError("min-jerk: a start velocity needs a braking time T_b > 0")
        self.T = float(duration)
        self.T_b = float(brake_s) if np.any(self.v_start != 0) else 0.0
        self.q_stop = self.q_start + 0.5 * self.v_start * self.T_b
        self.h = self.q_goal - self.q_stop
        # scalar copies for the per-step path
        self._qs, self._h, self._v = self.q_start.tolist(), self.h.tolist(), self.v_start.tolist()
        self._stop, self._goal = self.q_stop.tolist(), self.q_goal.tolist()

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, qdd) at time(s) t: shapes (..., 3)."""
        t = np.asarray(t, float)[..., None]
        if self.T == 0:
            z = np.zeros(t.shape[:-1] + (3,))
            return z + self.q_goal, z.copy(), z.copy()
        T = self.T
        tau = np.clip(t / T, 0.0, 1.0)
        t2 = tau * tau
        q = self.q_stop + self.h * (t2 * tau * (10 + tau * (-15 + 6 * tau)))
        qd = self.h * (t2 * (30 + tau * (-60 + 30 * tau))) / T
        qdd = self.h * (tau * (60 + tau * (-180 + 120 * tau))) / (T * T)
        if self.T_b:
            Tb, v = self.T_b, self.v_start
            sb = np.clip(t / Tb, 0.0, 1.0)
            s2 = sb * sb
            q = q + v * Tb * (sb - s2 * sb + 0.5 * s2 * s2 - 0.5)
            qd = qd + v * (1 - 3 * s2 + 2 * s2 * sb)
            qdd = qdd + v * (6 * sb * (sb - 1)) / Tb
        return q, qd, qdd

    def scalar(self, t: float):
        """(q, qd, qdd) at one time as three lists of floats (the per-step path)."""
        T = self.T
        if t >= T:
            return self._goal, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        tau = t / T if t > 0 else 0.0
        t2 = tau * tau
        s = t2 * tau * (10 + tau * (-15 + 6 * tau))
        ds = t2 * (30 + tau * (-60 + 30 * tau)) / T
        dds = tau * (60 + tau * (-180 + 120 * tau)) / (T * T)
        st, h = self._stop, self._h
        q = [st[0] + h[0] * s, st[1] + h[1] * s, st[2] + h[2] * s]
        qd = [h[0] * ds, h[1] * ds, h[2] * ds]
        qdd = [h[0] * dds, h[1] * dds, h[2] * dds]
        Tb = self.T_b
        if Tb and t < Tb:
            sb = t / Tb if t > 0 else 0.0
            s2 = sb * sb
            b = Tb * (sb - s2 * sb + 0.5 * s2 * s2 - 0.5)
            db = 1 - 3 * s2 + 2 * s2 * sb
            ddb = 6 * sb * (sb - 1) / Tb
            v = self._v
            for i in range(3):
                q[i] += v[i] * b
                qd[i] += v[i] * db
                qdd[i] += v[i] * ddb
        return q, qd, qdd


# ---- the model's inverse dynamics, one state at a time -------------------------------------------

class ScalarInverseDynamics:
    """ArmModel.inverse_dynamics for one state in Python floats, split for saturation:

        u = M(q) qdd + bias,  bias = c(q, qd) + visc v_f + tau_c tanh(v_f / v_s) + k q - kq

    from the model's base parameters (plants.arm.BASE_NAMES), link lengths and v_c. With
    v_f = qd and v_s = the model's v_c it is inverse_dynamics exactly (to rounding)."""

    def __init__(self, model: ArmModel):
        th = [float(v) for v in model.base_parameters()]
        L = [float(v) for v in model.L]
        self.D = th[0:3]
        sx2, sx3, sy2, sy3 = th[3:7]
        # pairs (1,2), (1,3), (2,3): F = G cos(phi) - H sin(phi), E = dF/dphi
        self.G = (L[0] * sx2, L[0] * sx3, L[1] * sx3)
        self.H = (L[0] * sy2, L[0] * sy3, L[1] * sy3)
        self.visc, self.tau_c, self.k, self.kq = th[7:10], th[10:13], th[13:16], th[16:19]
        self.v_c = float(model.v_c)

    def __call__(self, q, qd, qdd, v_f=None, v_s=None):
        """(M qdd, bias) as two lists of 3 floats; v_f: the friction's velocity (default qd),
        v_s: its tanh scale per joint (default the model's v_c)."""
        q1, q2, q3 = q
        w1, w2, w3 = qd
        a1, a2, a3 = qdd
        if v_f is None:
            v_f = qd
        if v_s is None:
            v_s = (self.v_c,) * 3
        G, H = self.G, self.H
        c12, s12 = math.cos(q2), math.sin(q2)
        c13, s13 = math.cos(q2 + q3), math.sin(q2 + q3)
        c23, s23 = math.cos(q3), math.sin(q3)
        F12, E12 = G[0] * c12 - H[0] * s12, -(G[0] * s12 + H[0] * c12)
        F13, E13 = G[1] * c13 - H[1] * s13, -(G[1] * s13 + H[1] * c13)
        F23, E23 = G[2] * c23 - H[2] * s23, -(G[2] * s23 + H[2] * c23)
        t1 = a1                       # absolute angle accelerations and rates
        t2 = t1 + a2
        t3 = t2 + a3
        o1 = w1
        o2 = o1 + w2
        o3 = o2 + w3
        o1, o2, o3 = o1 * o1, o2 * o2, o3 * o3
        D = self.D
        i1 = D[0] * t1 + F12 * t2 + F13 * t3     # body wrenches: inertial part ...
        i2 = D[1] * t2 + F12 * t1 + F23 * t3
        i3 = D[2] * t3 + F13 * t1 + F23 * t2
        b1 = E12 * o2 + E13 * o3                  # ... and centripetal part
        b2 = -E12 * o1 + E23 * o3
        b3 = -E13 * o1 - E23 * o2
        vis, tc, k, kq = self.visc, self.tau_c, self.k, self.kq
        v1, v2, v3 = v_f
        f1 = vis[0] * v1 + tc[0] * math.tanh(v1 / v_s[0]) + k[0] * q1 - kq[0]
        f2 = vis[1] * v2 + tc[1] * math.tanh(v2 / v_s[1]) + k[1] * q2 - kq[1]
        f3 = vis[2] * v3 + tc[2] * math.tanh(v3 / v_s[2]) + k[2] * q3 - kq[2]
        # joint r carries the bodies r..3
        return ([i1 + i2 + i3, i2 + i3, i3], [b1 + b2 + b3 + f1, b2 + b3 + f2, b3 + f3])


# ---- the policy --------------------------------------------------------------------------------

@dataclass(frozen=True)
class HomingStatus:
    """Where a homing stands (for a log event and the messages)."""

    steps: int                  # policy calls so far
    elapsed_s: float            # time since the first call (by the step index j)
    duration_s: float           # the reference's planned T
    reference_s: float          # the reference clock (behind the loop's time after saturation)
    reference_done: bool        # the reference clock has reached T
    settled: bool               # done() has returned True
    error_counts: tuple         # |q - q0| per joint at the last measured state, in counts
    max_error_counts: float
    worst_joint: int            # 1-based: the joint of max_error_counts
    lag_counts: tuple           # |q - q_ref| per joint at the last call, in counts
    abs_velocity: tuple         # |qd| per joint at the last measured state, rad/s
    max_abs_u: float            # the largest |u_j| commanded so far, N m
    saturated_steps: int        # calls whose command was scaled down to fit the box

    def as_dict(self) -> dict:
        return asdict(self)


class HomingPolicy:
    """policy(j, x) -> u (3,) and done(j, x) for one homing from `x_start` to (q0, 0).

    `model`: an ArmModel (or anything with one as `.model`, e.g. ArmDiscreteModel), NOMINAL
    or learned; `dt` the loop's period; `u_max` the torque box. Raises HomingError when the
    move cannot finish within settings.timeout_s."""

    def __init__(self, model, x_start: Sequence[float], q0: Sequence[float] = Q0,
                 settings: HomingSettings | None = None, dt: float = 1e-3,
                 u_max: float = TORQUE_LIMIT):
        arm = model if isinstance(model, ArmModel) else getattr(model, "model", None)
        if not isinstance(arm, ArmModel):
            raise TypeError(f"homing: expected an ArmModel, got {type(model).__name__}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"homing: dt: expected a positive period, got {dt!r}")
        if not (0 < u_max <= TORQUE_LIMIT):
            raise ValueError(f"homing: u_max: expected 0 < u_max <= {TORQUE_LIMIT}, got {u_max!r}")
        x_start = np.asarray(x_start, float).reshape(6)
        if not np.all(np.isfinite(x_start)):
            raise ValueError(f"homing: the start state is not finite: {x_start}")
        self.settings = s = settings if settings is not None else HomingSettings()
        self.model, self.dt, self.u_max = arm, float(dt), float(u_max)
        self.x_start = x_start
        self.q0 = np.asarray(q0, float).reshape(3)
        self.tol = s.tolerance_counts * COUNT * (1 + 1e-9)   # quantised angles sit on the edge
        self.n_max = int(round(s.timeout_s / self.dt))
        self.n_settle = int(round(s.settle_s / self.dt))
        self._id = ScalarInverseDynamics(arm)
        self._half = 0.5 * COUNT
        self._v_rest = s.velocity_tolerance
        self._a_f = 1.0 - math.exp(-2 * math.pi * DAMPING_FILTER_HZ * self.dt)
        self._wf = x_start[3:].tolist()
        self._kp, self._kd = list(s.kp), list(s.kd)
        self._lam = [p / d for p, d in zip(s.kp, s.kd)]
        self._id.tau_c = [max(a, b) for a, b in zip(self._id.tau_c, s.coulomb_min)]
        self._v_s = tuple(max(arm.v_c, lam * FRICTION_COUNTS * COUNT) for lam in self._lam)
        self._goal = self.q0.tolist()
        self.reference = self._plan(x_start)
        self.T = self.reference.T
        if self.T + s.settle_s > s.timeout_s:
            d = float(np.max(np.abs(self.q0 - x_start[:3])))
            v = float(np.max(np.abs(x_start[3:])))
            raise HomingError(f"homing: a move of {d:.3g} rad from a start at up to {v:.3g} rad/s "
                              f"needs {self.T:.3g} s at speed {s.speed:g} rad/s within "
                              f"{FEEDFORWARD_SHARE:g} of the torque box, plus settle_s {s.settle_s:g} s: "
                              f"more than [homing] timeout_s = {s.timeout_s:g} s")
        # state: the reference clock, the last step seen, the settle run, bookkeeping
        self._t = 0.0
        self._rate = 1.0
        self._j_last: int | None = None
        self._j_first: int | None = None
        self._ok_since: int | None = None
        self.settled = False
        self.steps = 0
        self.max_abs_u = 0.0
        self.saturated_steps = 0
        self._x_last = x_start.tolist()
        self._lag = [0.0, 0.0, 0.0]

    # -- planning
    def _plan(self, x_start: np.ndarray) -> MinJerk:
        s = self.settings
        q_s, v_s = x_start[:3], x_start[3:]
        dist = float(np.max(np.abs(self.q0 - q_s)))
        if dist <= self.tol and float(np.max(np.abs(v_s))) <= s.velocity_tolerance:
            return MinJerk(self.q0, self.q0, 0.0)            # already there: settle only
        limit = FEEDFORWARD_SHARE * self.u_max
        # braking: the peak deceleration 1.5 |v| / T_b within the share of the box each
        # joint would have alone (the check below has the last word)
        a_max = limit / np.diag(self.model.mass_matrix(q_s))
        T_b = float(np.max(1.5 * np.abs(v_s) / a_max))
        if T_b > 0:
            T_b = max(T_b, MIN_BRAKE_S)
        T = max(min_jerk_duration(max(float(np.max(np.abs(self.q0 - q_s - 0.5 * v_s * T_b))), COUNT),
                                  s.speed), T_b)
        tt = np.linspace(0.0, 1.0, 101)
        for _ in range(60):   # stretch until the feedforward fits (1.1^60 ~ 300 x)
            ref = MinJerk(q_s, self.q0, T, v_s, T_b)
            t = np.concatenate([tt * T_b, tt * T]) if T_b else tt * T
            q, qd, qdd = ref(t)
            # the torque the reference's accelerations take (what T changes; Coriolis,
            # friction and cables at the measured start velocity are there whatever T is)
            u = np.einsum("kij,kj->ki", self.model.mass_matrix(q), qdd)
            if float(np.max(np.abs(u))) <= limit:
                break
            T_b *= 1.1
            T = max(min_jerk_duration(max(float(np.max(np.abs(ref.q_goal - q_s - 0.5 * v_s * T_b))),
                                          COUNT), s.speed), 1.1 * T, T_b)
        return ref

    # -- the loop's calls
    def __call__(self, j: int, x) -> np.ndarray:
        q1, q2, q3, w1, w2, w3 = x.tolist() if type(x) is np.ndarray else [float(v) for v in x]
        if not math.isfinite(q1 + q2 + q3 + w1 + w2 + w3):
            return np.zeros(3)   # no measurement: no torque (the loop counts the step anyway)
        if self._j_last is None:
            self._j_first = j
            gap = 0.0
        else:
            gap = (j - self._j_last) * self.dt
            self._t = min(self._t + self._rate * gap, self.T)
        self._j_last = j
        self.steps += 1
        self._x_last = (q1, q2, q3, w1, w2, w3)
        wf = self._wf
        a = self._a_f if gap <= self.dt else 1.0 - (1.0 - self._a_f) ** round(gap / self.dt)
        wf[0] += a * (w1 - wf[0])
        wf[1] += a * (w2 - wf[1])
        wf[2] += a * (w3 - wf[2])
        d1, d2, d3 = wf
        qr, vr, ar = self.reference.scalar(self._t)
        kp, kd, lam = self._kp, self._kd, self._lam
        e1, e2, e3 = qr[0] - q1, qr[1] - q2, qr[2] - q3
        self._lag = [e1, e2, e3]
        # A joint whose reference is (nearly) at rest and which reads on the reference's count
        # gets no damping: its velocity estimate can only show count-crossing blips (one count
        # reads as ~0.14 rad/s at 40 Hz), and damping a blip kicks the arm back across the
        # count edge, again and again (a dither). Off the count the damping acts, inwards.
        h, vz = self._half, self._v_rest
        if -h < e1 < h and -vz <= vr[0] <= vz:
            d1 = vr[0]
        if -h < e2 < h and -vz <= vr[1] <= vz:
            d2 = vr[1]
        if -h < e3 < h and -vz <= vr[2] <= vz:
            d3 = vr[2]
        acc = (ar[0] + kp[0] * e1 + kd[0] * (vr[0] - d1),
               ar[1] + kp[1] * e2 + kd[1] * (vr[1] - d2),
               ar[2] + kp[2] * e3 + kd[2] * (vr[2] - d3))
        v_f = (vr[0] + lam[0] * e1, vr[1] + lam[1] * e2, vr[2] + lam[2] * e3)
        m, b = self._id((q1, q2, q3), (w1, w2, w3), acc, v_f, self._v_s)
        # the largest share of the commanded acceleration that fits the box
        lim = self.u_max
        sc = 1.0
        for mi, bi in zip(m, b):
            ui = mi + bi
            if ui > lim:
                si = (lim - bi) / mi if mi > 0 else 0.0
            elif ui < -lim:
                si = (-lim - bi) / mi if mi < 0 else 0.0
            else:
                continue
            if si < sc:
                sc = si
        if sc < 1.0:
            sc = sc if sc > 0.0 else 0.0
            self.saturated_steps += 1
        self._rate = sc
        u1 = min(max(sc * m[0] + b[0], -lim), lim)
        u2 = min(max(sc * m[1] + b[1], -lim), lim)
        u3 = min(max(sc * m[2] + b[2], -lim), lim)
        a = max(abs(u1), abs(u2), abs(u3))
        if a > self.max_abs_u:
            self.max_abs_u = a
        return np.array((u1, u2, u3))

    def done(self, j: int, x) -> bool:
        """True once the reference is over and the arm has stayed within tolerance of q0, at
        rest, for settle_s (continuously, by the step index j)."""
        xs = x.tolist() if type(x) is np.ndarray else [float(v) for v in x]
        self._x_last = xs
        g, tol, vt = self._goal, self.tol, self.settings.velocity_tolerance
        ok = (self._t >= self.T
              and abs(xs[0] - g[0]) <= tol and abs(xs[1] - g[1]) <= tol and abs(xs[2] - g[2]) <= tol
              and abs(xs[3]) <= vt and abs(xs[4]) <= vt and abs(xs[5]) <= vt)
        if not ok:
            self._ok_since = None
            self.settled = False
            return False
        if self._ok_since is None:
            self._ok_since = j
        self.settled = j - self._ok_since >= self.n_settle
        return self.settled

    # -- reporting
    def status(self, x=None) -> HomingStatus:
        xs = self._x_last if x is None else [float(v) for v in np.asarray(x, float).reshape(6)]
        err = tuple(abs(xs[i] - self._goal[i]) / COUNT for i in range(3))
        worst = int(np.argmax(err))
        first = self._j_first if self._j_first is not None else 0
        last = self._j_last if self._j_last is not None else first - 1
        return HomingStatus(
            steps=self.steps, elapsed_s=(last - first + 1) * self.dt, duration_s=self.T,
            reference_s=self._t,
            reference_done=self._t >= self.T, settled=self.settled,
            error_counts=err, max_error_counts=err[worst], worst_joint=worst + 1,
            lag_counts=tuple(abs(v) / COUNT for v in self._lag),
            abs_velocity=tuple(abs(v) for v in xs[3:]), max_abs_u=self.max_abs_u,
            saturated_steps=self.saturated_steps)


def homing_failure_message(policy: HomingPolicy, x=None) -> str:
    """One line: why homing has not finished (for a timeout), e.g.
    "homing: joint 2 still 812 counts (1.25 rad) from q0 after 10 s (stuck or held?)"."""
    st = policy.status(x)
    s = policy.settings
    after = f"after {st.elapsed_s:.3g} s"
    tol = s.tolerance_counts
    lag = max(range(3), key=lambda i: st.lag_counts[i])
    if st.lag_counts[lag] > tol and st.lag_counts[lag] >= st.max_error_counts / 2:
        # a joint that does not follow its reference: it names the culprit even when the
        # others, waiting for it, are further from q0
        i = lag
        why = ("stuck or held?" if st.abs_velocity[i] <= s.velocity_tolerance
               else "cannot follow: too weak, or pushed?")
        return (f"homing: joint {i + 1} still {st.error_counts[i]:.0f} counts "
                f"({st.error_counts[i] * COUNT:.3g} rad) from q0 {after} ({why} it lags its "
                f"reference by {st.lag_counts[i]:.0f} counts)")
    if st.max_error_counts > tol:
        i = st.worst_joint - 1
        why = "stuck or held?" if st.abs_velocity[i] <= s.velocity_tolerance else "still moving"
        return (f"homing: joint {i + 1} still {st.error_counts[i]:.0f} counts "
                f"({st.error_counts[i] * COUNT:.3g} rad) from q0 {after} ({why})")
    i = max(range(3), key=lambda k: st.abs_velocity[k])
    if st.abs_velocity[i] > s.velocity_tolerance:
        return (f"homing: within {tol} counts of q0 but joint {i + 1} still moving "
                f"({st.abs_velocity[i]:.3g} rad/s > velocity_tolerance {s.velocity_tolerance:g}) {after}")
    if not st.reference_done:
        return (f"homing: the reference has not finished ({st.reference_s:.3g} of {st.duration_s:.3g} s: "
                f"held back by saturation) {after}")
    if st.settled:
        return f"homing: settled {after}"
    return (f"homing: within {tol} counts of q0 and at rest, but not yet for settle_s = "
            f"{s.settle_s:g} s {after}")
