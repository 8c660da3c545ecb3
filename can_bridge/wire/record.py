"""What one run of the SYNC loop measured (`RunRecord`), and why a step missed its deadline."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
import math
from typing import Optional

import numpy as np

from can_bridge.wire.settings import Sensing, Timing


class MissReason(IntEnum):
    """Why a real-time step missed its deadline (stored as uint8 in RunRecord.miss_reason),
    and whose lateness it was: the device's (NO_ANSWER, ANSWER_LATE: judged by when its
    frames reached the bus) or the controller's own (the rest)."""
    NONE = 0
    NO_ANSWER = 1          # device: frames of the answer missing at the deadline
    ANSWER_LATE = 2        # device: the answer's last frame reached the bus after the deadline
    POLICY_LATE = 3        # controller: policy returned after the deadline
    SEND_LATE = 4          # controller: setpoints sent after the deadline
    NO_TRUTH = 5           # bench truth missing at the deadline
    SYNC_LATE = 6          # controller: its SYNC left after the step's deadline (it was behind)
    READ_LATE = 7          # controller: the answer was on the bus in time, read after the deadline

    @property
    def text(self) -> str:
        return _MISS_TEXT[self]

    @property
    def device(self) -> bool:
        """The device's lateness, not the controller's."""
        return self in (MissReason.NO_ANSWER, MissReason.ANSWER_LATE, MissReason.NO_TRUTH)


_MISS_TEXT = {
    MissReason.NONE: "",
    MissReason.NO_ANSWER: "no complete answer by the deadline",
    MissReason.ANSWER_LATE: "the answer reached the bus after the deadline",
    MissReason.POLICY_LATE: "policy returned after the deadline",
    MissReason.SEND_LATE: "setpoints sent after the deadline",
    MissReason.NO_TRUTH: "bench truth missing at the deadline",
    MissReason.SYNC_LATE: "SYNC left after the deadline (the controller was behind)",
    MissReason.READ_LATE: "the answer was in time but read after the deadline",
}


@dataclass
class RunRecord:
    """Everything one run measured. j indexes SYNCs (0..n_steps), arrays of setpoints
    have n_steps rows. Times are time.perf_counter() seconds (monotonic)."""

    n_steps: int
    period: float
    timing: str
    sensing: str
    estimator: str
    x: np.ndarray              # (n+1, 6) state estimate per SYNC (NaN where not measured)
    q_meas: np.ndarray         # (n+1, 3) unwrapped measured angles [rad]
    enc_raw: np.ndarray        # (n+1, 3) AS5045 counts (-1: no reading)
    enc_status: np.ndarray     # (n+1, 3) status bits (codec.OCF.. | codec.PARITY_ERROR)
    enc_valid: np.ndarray      # (n+1, 3) bool
    statusword: np.ndarray     # (n+1, 3) uint16 (0: no TPDO)
    torque_actual: np.ndarray  # (n+1, 3) N m, as the drives report it
    truth_x: Optional[np.ndarray]  # (n+1, 6) bench truth (only with sensing="ideal")
    u_policy: np.ndarray       # (n, 3) what the policy returned
    u: np.ndarray              # (n, 3) sent: clamped to the box and quantised [N m]
    clamped: np.ndarray        # (n, 3) bool
    t_sync: np.ndarray         # (n+1,) SYNC j sent
    t_meas: np.ndarray         # (n+1,) answer to SYNC j complete, as the loop saw it (NaN: never)
    t_answer: np.ndarray       # (n+1,) its last frame reached the bus (NaN: unknown, never)
    t_sent: np.ndarray         # (n,) setpoints of step j sent (NaN: not sent)
    compute: np.ndarray        # (n,) answer complete -> setpoints ready: judge, estimate, policy [s]
    policy: np.ndarray         # (n,) the policy call alone [s]
    slack: np.ndarray          # (n,) deadline - t_sent [s] (realtime; lockstep: NaN)
    miss: np.ndarray           # (n,) bool, deadline missed (realtime)
    miss_reason: np.ndarray    # (n,) uint8, a MissReason (0: no miss)
    measured: np.ndarray       # (n+1,) bool, a complete valid answer arrived
    frames_tx: dict = field(default_factory=dict)
    frames_rx: dict = field(default_factory=dict)
    errors: list = field(default_factory=list)
    emcy: list = field(default_factory=list)
    aborted: bool = False
    abort_reason: str = ""
    exception: Optional[BaseException] = None
    steps_done: int = 0        # setpoints computed and sent (late ones included)
    t0: float = math.nan       # scheduled time of SYNC 0 (realtime; lockstep: when it left)
    sync: str = "loop"         # who sent SYNC: the loop, or the kernel (realtime on SocketCAN)
    stopped_at: int = -1       # the step at which `until` ended the run early (homing), or -1
    start_error: str = ""      # why the measured start was refused (start_check), if it was
    pause_s: float = 0.0       # the longest pause the loop saw of its own clock [s]
    pause_at: int = -1         # ... in this step

    @classmethod
    def allocate(cls, n: int, period: float, timing: str, sensing: str, estimator: str):
        m = n + 1
        nan = math.nan
        return cls(n, period, timing, sensing, estimator,
                   x=np.full((m, 6), nan), q_meas=np.full((m, 3), nan),
                   enc_raw=np.full((m, 3), -1, dtype=np.int16),
                   enc_status=np.zeros((m, 3), dtype=np.uint8),
                   enc_valid=np.zeros((m, 3), dtype=bool),
                   statusword=np.zeros((m, 3), dtype=np.uint16),
                   torque_actual=np.full((m, 3), nan),
                   truth_x=np.full((m, 6), nan) if sensing == Sensing.IDEAL else None,
                   u_policy=np.full((n, 3), nan), u=np.full((n, 3), nan),
                   clamped=np.zeros((n, 3), dtype=bool),
                   t_sync=np.full(m, nan), t_meas=np.full(m, nan), t_answer=np.full(m, nan),
                   t_sent=np.full(n, nan),
                   compute=np.full(n, nan), policy=np.full(n, nan), slack=np.full(n, nan),
                   miss=np.zeros(n, dtype=bool), miss_reason=np.zeros(n, dtype=np.uint8),
                   measured=np.zeros(m, dtype=bool))

    @property
    def ok(self) -> bool:
        return not self.aborted

    @property
    def period_error(self) -> np.ndarray:
        """SYNC interval minus the period [s], (n,) (NaN after an abort)."""
        return np.diff(self.t_sync) - self.period

    @property
    def sync_lateness(self) -> np.ndarray:
        """SYNC j sent minus scheduled t0 + j T [s], (n+1,) (realtime)."""
        return self.t_sync - (self.t0 + np.arange(len(self.t_sync)) * self.period)

    def summary(self) -> dict:
        pe = np.abs(self.period_error[np.isfinite(self.period_error)])
        comp = self.compute[np.isfinite(self.compute)]
        out = {"steps": self.n_steps, "steps_done": self.steps_done, "timing": self.timing,
               "sensing": self.sensing, "aborted": self.aborted,
               "abort_reason": self.abort_reason, "misses": int(self.miss.sum()),
               "miss_reasons": {MissReason(r).text: int(c) for r, c in
                                zip(*np.unique(self.miss_reason[self.miss], return_counts=True))},
               "frames_tx": dict(self.frames_tx), "frames_rx": dict(self.frames_rx),
               "clamped": int(self.clamped.any(axis=1).sum())}
        if len(pe) and self.timing == Timing.REALTIME:
            out["sync_period_error_us"] = {k: float(np.percentile(pe, p) * 1e6)
                                           for k, p in (("p50", 50), ("p99", 99))}
            out["sync_period_error_us"]["max"] = float(pe.max() * 1e6)
        if len(comp):
            out["compute_us_p50"] = float(np.median(comp) * 1e6)
        lat = (self.t_answer - self.t_sync)[np.isfinite(self.t_answer)]
        if len(lat):
            out["answer_latency_us"] = {k: float(np.percentile(lat, p) * 1e6)
                                        for k, p in (("p50", 50), ("p99", 99), ("max", 100))}
        if self.pause_s > 0:
            out["longest_pause_ms"] = self.pause_s * 1e3
        wall = self.t_sync[np.isfinite(self.t_sync)]
        if len(wall) > 1:
            out["steps_per_s"] = float((len(wall) - 1) / (wall[-1] - wall[0]))
        return out
