"""The closed-loop demo (`hil loop`): a joint-space PD that holds x0, then steps in q.

    u_j = clip(Kp (q_ref(t_j) - q_j) - Kd qd_j, -TORQUE_LIMIT, TORQUE_LIMIT)
    q_ref(t) = q0 for t < t_step, q0 + step afterwards

Gains: constant matrices shaped by the controller's model (NOMINAL) mass matrix M0 at Q0,
Kp = M0 w^2, Kd = 2 M0 w with w = 2 pi 2.5 rad/s: linearised at Q0 every joint-space mode
is a critically damped 2.5 Hz loop (diagonal gains on this strongly coupled arm put one
damping mode near 55 Hz, where the lag of a velocity filter destabilises it). The step
(0.1, -0.1, 0.1) rad saturates the torques at first; Coulomb friction and the cables
leave a steady-state error of a few mrad (no integral action: it is a PD), and the
encoder quantisation a small torque dither; "settled" (SETTLE_TOL) is 0.02 rad.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

from plants.arm import ArmModel
from plants.params import NOMINAL, Q0, TORQUE_LIMIT

OMEGA = 2 * math.pi * 2.5
STEP = (0.1, -0.1, 0.1)
SETTLE_TOL = 0.02   # rad


class PDStep:
    """policy(j, x) -> u for the demo (a callable object so its parameters are visible)."""

    updates = None

    def __init__(self, period: float, t_step: float = 0.5, step: Sequence[float] = STEP,
                 q0: Sequence[float] = Q0, kp=None, kd=None,
                 omega: float = OMEGA) -> None:
        self.period = period
        self.j_step = int(round(t_step / period))
        self.q0 = np.asarray(q0, dtype=float)
        self.q1 = self.q0 + np.asarray(step, dtype=float)
        if kp is None or kd is None:
            m0 = ArmModel(NOMINAL).mass_matrix(np.asarray(Q0, dtype=float))
        self.kp = np.asarray(m0 * omega ** 2 if kp is None else kp, dtype=float)
        self.kd = np.asarray(m0 * 2 * omega if kd is None else kd, dtype=float)
        if self.kp.ndim == 1:
            self.kp = np.diag(self.kp)
        if self.kd.ndim == 1:
            self.kd = np.diag(self.kd)

    def reference(self, j: int) -> np.ndarray:
        return self.q0 if j < self.j_step else self.q1

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        e = self.reference(j) - x[:3]
        return np.clip(self.kp @ e - self.kd @ x[3:], -TORQUE_LIMIT, TORQUE_LIMIT)


def settled(q: np.ndarray, target: Sequence[float], tol: float = SETTLE_TOL,
            period: float = 1e-3, hold: float = 0.5) -> Optional[float]:
    """Time after which |q - target| <= tol for good (None if never, or not for `hold` s)."""
    err = np.max(np.abs(q - np.asarray(target)), axis=1)
    bad = np.nonzero(~(err <= tol))[0]
    first_ok = 0 if len(bad) == 0 else bad[-1] + 1
    if first_ok >= len(err) or (len(err) - first_ok) * period < hold:
        return None
    return first_ok * period
