"""Joint angles from AS5045 counts, and the velocity estimate.

Unwrapping. An AS5045 reports the angle modulo one turn (4096 counts). `Unwrapper`
turns the stream into a continuous joint angle: the first reading is placed on the
2*pi branch nearest a hint (the expected start angle, default 0), later ones move by
the signed count difference wrapped to [-2048, 2048) counts, i.e. the joint may turn
by less than half a revolution per period (at 1 kHz: < 3141 rad/s).

Velocity. At 1 kHz one count (2*pi/4096 = 1.53e-3 rad) of raw finite difference is
1.53 rad/s, so the difference must be filtered. Estimators (`make_estimator(name)`):

    alpha-beta   (default) steady-state alpha-beta tracker on the unwrapped angle:
                   predict  q- = q^ + T v^ ;  r = z - q-
                   correct  q^ = q- + alpha r ;  v^ = v^ + (beta / T) r
                 with both closed-loop poles at p = exp(-2 pi f T) (critically damped):
                 alpha = 1 - p^2, beta = (1 - p)^2. f = `bandwidth` Hz (default 50).
                 Unbiased on constant velocity (no lag in steady ramps); an invalid
                 reading is skipped (predict only).
    lowpass      first-order low-pass of the finite difference, corner `bandwidth` Hz.
    diff         raw finite difference (for comparison only).

The position passed to the controller is the measured angle (`position="measured"`,
quantisation error within +-1/2 count) or the tracker's (`position="filtered"`).
Ideal sensing (the FMU's exact state over the bench path) bypasses all of this; see
`controller_node`. Measured noise figures: docs/can.md and `python -m harness.bench.wire`.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

from can_bridge.wire.codec import COUNT, COUNTS_PER_REV

TWO_PI = 2.0 * math.pi
HALF = COUNTS_PER_REV // 2


class Unwrapper:
    """Counts modulo 4096 -> continuous joint angles (rad), per joint."""

    def __init__(self, n: int = 3, offset: Sequence[float] | None = None) -> None:
        self.n = n
        self.offset = list(offset) if offset is not None else [0.0] * n
        self.last: list[Optional[int]] = [None] * n
        self.turns = [0] * n   # accumulated counts since the first reading
        self.base = [0.0] * n
        self.hint = [0.0] * n

    def reset(self, hint: Sequence[float] | None = None) -> None:
        self.hint = list(hint) if hint is not None else [0.0] * self.n
        self.last = [None] * self.n

    def update(self, i: int, counts: int) -> float:
        last = self.last[i]
        if last is None:
            q = counts * COUNT - self.offset[i]
            q += TWO_PI * round((self.hint[i] - q) / TWO_PI)
            self.base[i] = q
            self.turns[i] = 0
        else:
            d = (counts - last + HALF) % COUNTS_PER_REV - HALF
            self.turns[i] += d
        self.last[i] = counts
        return self.base[i] + self.turns[i] * COUNT


class _Tracker:
    """Per-joint state shared by the estimators: the first valid reading starts a joint
    at rest; an invalid one (None) predicts with the last velocity."""

    name = "?"

    def __init__(self, period: float, bandwidth: float, n: int, position: str) -> None:
        if not (bandwidth > 0 and period > 0):
            raise ValueError(f"{self.name}: bandwidth and period must be > 0")
        self.T = period
        self.n = n
        self.bandwidth = bandwidth
        self.filtered_position = _position(position)
        self.q = [0.0] * n
        self.v = [0.0] * n
        self.started = [False] * n

    def reset(self) -> None:
        self.started = [False] * self.n
        self.v = [0.0] * self.n

    def update(self, i: int, z: Optional[float]) -> tuple[float, float]:
        """One period for joint i with measurement z (None: invalid, predict only)."""
        if not self.started[i]:
            if z is None:
                return math.nan, math.nan
            self.q[i], self.v[i], self.started[i] = z, 0.0, True
            return z, 0.0
        qp = self.q[i] + self.T * self.v[i]
        if z is None:
            self.q[i] = qp
            return qp, self.v[i]
        self._correct(i, z, qp)
        return (self.q[i] if self.filtered_position else z), self.v[i]

    def _correct(self, i: int, z: float, qp: float) -> None:
        raise NotImplementedError


class AlphaBeta(_Tracker):
    """Critically damped alpha-beta tracker per joint (see module docstring)."""

    name = "alpha-beta"

    def __init__(self, period: float, bandwidth: float = 50.0, n: int = 3,
                 position: str = "measured") -> None:
        super().__init__(period, bandwidth, n, position)
        p = math.exp(-TWO_PI * bandwidth * period)
        self.alpha = 1.0 - p * p
        self.beta = (1.0 - p) ** 2

    def _correct(self, i, z, qp):
        r = z - qp
        self.q[i] = qp + self.alpha * r
        self.v[i] += (self.beta / self.T) * r


class LowPassDiff(_Tracker):
    """First-order low-pass of the finite difference per joint."""

    name = "lowpass"

    def __init__(self, period: float, bandwidth: float = 50.0, n: int = 3,
                 position: str = "measured") -> None:
        super().__init__(period, bandwidth, n, position)
        self.a = 1.0 - math.exp(-TWO_PI * bandwidth * period)

    def _correct(self, i, z, qp):
        d = (z - self.q[i]) / self.T
        self.v[i] += self.a * (d - self.v[i])
        self.q[i] = z


class FiniteDiff(LowPassDiff):
    name = "diff"

    def __init__(self, period: float, bandwidth: float = 0.0, n: int = 3,
                 position: str = "measured") -> None:
        super().__init__(period, 1.0, n, position)
        self.a = 1.0
        self.bandwidth = math.inf


def _position(position: str) -> bool:
    if position not in ("measured", "filtered"):
        raise ValueError(f"position {position!r}: expected 'measured' or 'filtered'")
    return position == "filtered"


ESTIMATORS = {"alpha-beta": AlphaBeta, "lowpass": LowPassDiff, "diff": FiniteDiff}


def make_estimator(name: str, period: float, bandwidth: float = 50.0,
                   position: str = "measured", n: int = 3):
    try:
        cls = ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"velocity estimator {name!r}: expected one of "
                         + ", ".join(ESTIMATORS)) from None
    return cls(period, bandwidth, n, position)
