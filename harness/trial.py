"""One trial over a rig (can_bridge.rig): the frames it put on the bus, what it measured.

Every frame in both directions goes to an in-memory `FrameBuffer` (the rig's frame tap)
that the session hands to the log after the trial: a trial's frames are all those since the
previous one (connect, reset or homing, and enable included). `run_trial` runs the
SYNC-driven loop with the policy from x0 (reached by harness.homing.prepare_start, checked
at SYNC 0) and returns the record, the frames and the ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass
import collections
import threading
import time
from typing import Any

import numpy as np

from harness.log.channels import FRAME_RECORD, pack_frame


class FrameBuffer:
    """on_frame hook: every frame packed (harness.log.channels.FRAME_RECORD). One clock per
    log, time.time()'s: a received frame keeps the time it reached the bus (the kernel's
    receive stamp on SocketCAN, the sender's on the virtual bus; `can_bridge.wire.node`
    re-stamps frames of interfaces with clocks of their own), a sent one the time just
    before it left. No clock is read here per frame (in the UML guest a clock read is a
    syscall of ~25 us, at ~13 frames a step), and the hot path's frames (`raw`, from the
    thread that owns the buffer: the loop's) go into a buffer allocated and touched once,
    kept across trials: a trial's frames cost no allocation and no page fault (a fault is
    a ~0.1 ms trap in the UML guest). Frames from other threads (canopen's service path, a
    heartbeat thread) are appended to a deque (atomic); `take` merges both."""

    RECORD = FRAME_RECORD.size

    def __init__(self, capacity: int = 1 << 16):
        self._records: collections.deque = collections.deque()
        self._pack = FRAME_RECORD.pack
        self._pack_into = FRAME_RECORD.pack_into
        self._buf = bytearray(self.RECORD * capacity)
        self._n = 0
        self._owner: int | None = None

    def __call__(self, msg, direction: str) -> None:
        t = msg.timestamp
        self._records.append(pack_frame(int(t * 1e9) if t else time.time_ns(), direction,
                                        msg.arbitration_id, bool(msg.is_extended_id),
                                        bool(msg.is_remote_frame), msg.dlc, bytes(msg.data),
                                        bool(msg.is_error_frame)))

    def raw(self, direction: str, arb_id: int, data: bytes, t: float | None = None) -> None:
        """A standard data frame straight from a port (can_bridge.wire.ports), `t` its time [s]."""
        t_ns = int(t * 1e9) if t else time.time_ns()
        me = threading.get_ident()
        if self._owner is None:
            self._owner = me
        if me != self._owner:
            self._records.append(self._pack(t_ns, arb_id, direction == "tx", len(data), data))
            return
        i = self._n
        size = self.RECORD
        if (i + 1) * size > len(self._buf):
            self._buf.extend(bytes(len(self._buf)))     # rare: doubles, stays for the next trial
        self._pack_into(self._buf, i * size, t_ns, arb_id, direction == "tx", len(data), data)
        self._n = i + 1

    def take(self) -> bytes:
        """The frames since the last take (FRAME_RECORDs), and forget them: exactly the ones
        counted here, whatever other threads append meanwhile."""
        n, self._n = self._n, 0
        d = self._records
        pop = d.popleft
        return bytes(self._buf[:n * self.RECORD]) + b"".join([pop() for _ in range(len(d))])


@dataclass
class TrialData:
    record: Any              # can_bridge.master.controller_node.RunRecord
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


def run_trial(rig, frames: FrameBuffer, policy, problem, start_check=None) -> TrialData:
    """The trial, the arm already at x0 (harness.homing.prepare_start); `start_check`
    refuses a measured start that is not (harness.homing.start_check)."""
    ctl = rig.ctl
    if rig.truth is not None:
        rig.truth.take()      # drop what came before this trial (a homing run's)
    t0_ns, t0p = time.time_ns(), time.perf_counter()
    rec = ctl.run(policy, problem.N, x0_hint=problem.x0, start_check=start_check)
    wall = time.perf_counter() - t0p
    truth = rig.truth.take() if rig.truth is not None else None
    return TrialData(rec, frames.take(), truth, t0_ns, t0p, wall)
