"""Every trial starts at x0, and the controller checks it (the harness's half of homing).

Before a trial the arm must be at x0 = (q0, 0): HIL-OC's sweep runs along the measured
trajectory of a trial that started there. `prepare_start` gets it there, per [homing] mode:

- reset: the bench resets the FMU (the simulator's service, SDO 0x2000);
- home: the controller moves the arm back over the wire, in the rig's own timing (real time
  on a robot): `controller.homing.HomingPolicy` (minimum-jerk reference, computed-torque PD
  with the model's friction and cable compensation, the learned model once there is one,
  always inside the torque box) planned from the first measurement, until the arm has been
  within `tolerance_counts` of q0 and at rest for `settle_s`; a timeout, an encoder fault or
  a drive fault aborts it with the drives safe (`HomingError`);
- auto (default): reset where the bench offers it, home otherwise (a robot, or a stand-in
  started with `--no-reset`).

Either way the trial itself then refuses a start it did not get (`start_check`: SYNC 0's
measured state against x0, before any torque is commanded). A homing run's frames go to the
log with the trial's, its summary to /session/event (kind "homing"); it is never learning
data.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from controller.homing import (COUNT, HomingError, HomingMode, HomingPolicy, HomingSettings,
                               homing_failure_message)


@dataclass
class StartReport:
    """How a trial's start was reached: "reset" or "home" (with the homing run's figures)."""
    how: str
    seconds: float = 0.0
    steps: int = 0
    status: dict | None = None
    frames_tx: dict | None = None     # the homing run's frame counts (RunRecord's)
    frames_rx: dict | None = None

    def summary(self) -> dict:
        """For the trial's summary (what its logged frames include besides the trial's)."""
        if self.how != "home":
            return {}
        return {"homing": {"seconds": self.seconds, "steps": self.steps,
                           "frames_tx": self.frames_tx or {}, "frames_rx": self.frames_rx or {},
                           **{k: v for k, v in (self.status or {}).items()
                              if isinstance(v, (int, float, bool))}}}

    def text(self) -> str:
        if self.how == "reset":
            return "bench reset to x0"
        st = self.status or {}
        return (f"homed in {self.seconds:.2f} s ({self.steps} steps): within "
                f"{st.get('max_error_counts', math.nan):.0f} counts of q0 (joint "
                f"{st.get('worst_joint', 0)}), max |u| {st.get('max_abs_u', math.nan):.3g} N m")


class _Planned:
    """A HomingPolicy planned from the run's first measurement (the start is not known
    before the arm is read)."""

    updates = None

    def __init__(self, model, q0, settings: HomingSettings, dt: float):
        self.model, self.q0, self.settings, self.dt = model, q0, settings, dt
        self.policy: HomingPolicy | None = None
        self.x_last = None

    def done(self, j: int, x) -> bool:
        if self.policy is None:
            self.policy = HomingPolicy(self.model, x, self.q0, self.settings, self.dt)
        self.x_last = x
        return self.policy.done(j, x)

    def __call__(self, j: int, x):
        return self.policy(j, x)


def home(ctl, x0, model, settings: HomingSettings, dt: float) -> StartReport:
    """Move the arm to x0 over the wire (module docstring); HomingError if it cannot."""
    q0 = np.asarray(x0, float)[:3]
    planned = _Planned(model, q0, settings, dt)
    n = int(round(settings.timeout_s / dt))
    rec = ctl.run(planned, n, x0_hint=x0, until=planned.done)
    if rec.aborted:
        raise HomingError(f"homing aborted: {rec.abort_reason}")
    if rec.stopped_at < 0:            # the timeout: the loop ran out of steps
        ctl.disable(safe=True)
        p = planned.policy
        raise HomingError(homing_failure_message(p, planned.x_last) if p is not None
                          else "homing: no measurement")
    st = planned.policy.status(planned.x_last)
    return StartReport("home", rec.stopped_at * dt, rec.stopped_at, st.as_dict(),
                       dict(rec.frames_tx), dict(rec.frames_rx))


def prepare_start(rig, x0, model, settings: HomingSettings, dt: float) -> StartReport:
    """Reset or home (module docstring)."""
    ctl = rig.ctl
    if settings.method(ctl.can_reset) == HomingMode.RESET:
        ctl.reset_plant(x0)
        return StartReport("reset")
    report = home(ctl, x0, model, settings, dt)
    if ctl.has_bench:        # a stand-in that does not reset: it still counts the trial
        ctl.mark_trial()
    return report


def start_check(x0, settings: HomingSettings):
    """check(x) -> "" or why the measured start x is not x0 (within tolerance_counts and
    velocity_tolerance); the trial aborts at SYNC 0 with it."""
    q0 = np.asarray(x0, float)[:3]
    tol = settings.tolerance_counts * COUNT * (1 + 1e-9)
    vtol = settings.velocity_tolerance

    def check(x) -> str:
        x = np.asarray(x, float)
        dq = np.abs(x[:3] - q0)
        i = int(np.argmax(dq))
        if not dq[i] <= tol:
            return (f"the arm is not at x0: joint {i + 1} is {dq[i]:.3g} rad "
                    f"({dq[i] / COUNT:.0f} counts) from q0, tolerance {settings.tolerance_counts} "
                    "counts ([homing] tolerance_counts): refused as a start")
        v = np.abs(x[3:])
        k = int(np.argmax(v))
        if not v[k] <= vtol:
            return (f"the arm is not at rest: joint {k + 1} moves at {v[k]:.3g} rad/s, tolerance "
                    f"{vtol:g} ([homing] velocity_tolerance): refused as a start")
        return ""
    return check
