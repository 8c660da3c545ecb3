"""One trial over a rig (can_bridge.rig): the frames it put on the bus, what it measured.

Every frame in both directions goes to an in-memory `FrameBuffer` (the rig's frame tap)
that the session hands to the log after the trial: a trial's frames are all those since the
previous one (connect, reset and enable included). `run_trial` resets the plant to x0
(bench only; on the robot a homing move), runs the SYNC-driven loop with the policy and
returns the record, the frames and the ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass
import collections
import time
from typing import Any

import numpy as np

from harness.log_channels import FRAME_RECORD, pack_frame


class FrameBuffer:
    """on_frame hook: every frame packed (harness.log_channels.FRAME_RECORD) and appended to a
    deque, in the tapping thread (cheap, and safe from several threads: the hot path,
    canopen's, the heartbeats'). Every frame is stamped here, on one clock (time.time_ns),
    whatever stamp the bus gave it: kernel receive times and user-space send times do not
    mix in one log."""

    def __init__(self):
        self._records: collections.deque = collections.deque()
        self._pack = FRAME_RECORD.pack

    def __call__(self, msg, direction: str) -> None:
        self._records.append(pack_frame(time.time_ns(), direction, msg.arbitration_id,
                                        bool(msg.is_extended_id), bool(msg.is_remote_frame),
                                        msg.dlc, bytes(msg.data), bool(msg.is_error_frame)))

    def raw(self, direction: str, arb_id: int, data: bytes) -> None:
        """A standard data frame straight from a port (can_bridge.ports)."""
        self._records.append(self._pack(time.time_ns(), arb_id, direction == "tx", len(data), data))

    def take(self) -> bytes:
        """The frames since the last take (FRAME_RECORDs), and forget them: exactly the ones
        counted here, whatever other threads append meanwhile."""
        d = self._records
        pop = d.popleft
        return b"".join([pop() for _ in range(len(d))])


@dataclass
class TrialData:
    record: Any              # can_bridge.controller_node.RunRecord
    frames: bytes            # FrameBuffer records since the last trial (its set-up included)
    truth: dict | None       # ground truth arrays (x (M, 6), counter) or None
    t0_ns: int
    t0_perf: float
    wall_s: float
    X: np.ndarray | None = None   # what the controller used (see completed)
    U: np.ndarray | None = None
    filled: int = 0

    def completed(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(X, U, filled) for the controller. Real time only: a step whose measurement
        missed its deadline has no estimate (NaN) and no setpoint of its own; the drive held
        its previous one. X is interpolated between the neighbouring measurements and U
        carries the held setpoint forward; `filled` counts the steps so completed."""
        X = np.array(self.record.x, float)
        U = np.array(self.record.u, float)
        bad_x = ~np.all(np.isfinite(X), axis=1)
        bad_u = ~np.all(np.isfinite(U), axis=1)
        filled = int(max(bad_x.sum(), bad_u.sum()))
        if bad_x.any() and (~bad_x).sum() >= 2:
            k = np.arange(len(X))
            for i in range(X.shape[1]):
                X[bad_x, i] = np.interp(k[bad_x], k[~bad_x], X[~bad_x, i])
        last = np.zeros(U.shape[1])
        for j in np.flatnonzero(bad_u) if bad_u.any() else ():
            U[j] = U[j - 1] if j > 0 else last
        return X, U, filled


def run_trial(rig, frames: FrameBuffer, policy, problem) -> TrialData:
    ctl = rig.ctl
    if ctl.has_bench:
        ctl.reset_plant(problem.x0)
    if rig.truth is not None:
        rig.truth.take()      # drop what came before this trial
    t0_ns, t0p = time.time_ns(), time.perf_counter()
    rec = ctl.run(policy, problem.N, x0_hint=problem.x0)
    wall = time.perf_counter() - t0p
    truth = rig.truth.take() if rig.truth is not None else None
    return TrialData(rec, frames.take(), truth, t0_ns, t0p, wall)
