"""Real time over SocketCAN with SYNC from the kernel: `KernelSync`, used by `sync_loop.run_loop`.

The broadcast manager (CAN_BCM; python-can's `send_periodic` on the socketcan interface is
a TX_SETUP) sends SYNC: the 240 frames with counters 1..240 cycled every `period - trim`,
n + 1 of them, then it stops by itself. Its timer re-arms from its own expiry, so a kernel
whose timers fire L late stretches every period by L; `trim` ([wire] sync_trim) takes that
off. The loop no longer paces SYNC, it waits for it: a socket of its own (SYNC and the
RPDO identifiers) sees every SYNC the kernel sent and every setpoint the controller sent in
wire order (the loopback of vcan and of echo-capable drivers is that order), each with the
kernel's receive timestamp:

- step j is timed from SYNC j's timestamp; its deadline is one interval later, before SYNC
  j + 1 can leave (the loop wakes for the plant's answer, not for SYNC: one wake-up a step);
- a drive latched at SYNC j the last of our setpoints whose echo came before SYNC j, per
  drive; setpoints not echoed by then missed their slot (SEND_LATE), whatever the user-space
  clock said;
- an RPDO that is no echo of ours is another master's: counted (bad_id) and never taken for
  ours, so the torque check still sees what it makes a drive do.

Stopping: `stop()` (TX_DELETE) whenever a run ends, aborts or raises, after the drives are
safe; if the process dies, the kernel closes the BCM socket and deletes the task with it, so
SYNC stops and the drives' SYNC watchdog faults them.
"""
from __future__ import annotations

import math
import socket
import time
from collections import deque
from typing import Callable, Optional

import can

from can_bridge import bus as canbus
from can_bridge import codec
from can_bridge.bus import ERROR_FRAME
from can_bridge.ports import make_port
from can_bridge.record import MissReason
from can_bridge.sync_loop import Abort

_RPDO = {fid: k for k, fid in enumerate(codec.DRIVE_RPDO_IDS)}


def bcm_available() -> bool:
    """True if this kernel has the CAN broadcast manager (can-bcm)."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_DGRAM, socket.CAN_BCM).close()
        return True
    except (OSError, AttributeError):
        return False


def epoch_offset() -> float:
    """time.time() - time.perf_counter(), from the tightest of a few back-to-back reads: turns
    kernel timestamps (epoch) into the loop's clock."""
    best = (math.inf, 0.0)
    for _ in range(5):
        a = time.perf_counter()
        e = time.time()
        b = time.perf_counter()
        if b - a < best[0]:
            best = (b - a, e - (a + b) / 2)
    return best[1]


class KernelSync:
    """The kernel's SYNC task and the controller's view of the wire (module docstring).
    Per run: `start`, then `wait(j)` at every step, setpoints through `send_many`, `stop`."""

    def __init__(self, spec: canbus.BusSpec, period: float, trim: float, rcvbuf: int,
                 timeout: float, poll: bool = False) -> None:
        self.period, self.interval = period, period - trim
        self.timeout = timeout      # s: SYNC j must follow SYNC j-1 within this
        self.poll = poll            # busy-poll for SYNC instead of sleeping until the answer
        self._bus = canbus.open_bus(spec, (codec.SYNC_ID,) + codec.DRIVE_RPDO_IDS, rcvbuf=rcvbuf)
        self.port = make_port(self._bus)
        self._frames = [can.Message(arbitration_id=codec.SYNC_ID, data=codec.encode_sync(c),
                                    is_extended_id=False)
                        for c in range(1, codec.SYNC_COUNTER_MAX + 1)]
        self._task = None
        self.sent = 0
        self.deadline = math.nan
        self.latched = [0, 0, 0]

    def start(self, n: int, rec, cnt: dict, send_many: Callable, hook: Optional[Callable],
              recv: Callable) -> None:
        """Start n + 1 SYNCs (the first leaves at once). `send_many` is the hot port's,
        `recv` the hot receive path, `hook` the frame tap."""
        self.port.drain()
        self._hot = recv
        self._held: deque = deque()    # hot frames read while waiting for a SYNC
        self._send, self._hook, self._rec, self._cnt = send_many, hook, rec, cnt
        self.latched = [0, 0, 0]
        self._expect = (deque(), deque(), deque())   # our setpoints not yet seen on the wire
        self.pending = 0
        self.sent = 0
        self._offset = epoch_offset()
        self._last = time.time()
        self._t = math.nan          # SYNC j-1 on the loop's clock
        # the loop's first receive timeout (run_loop halves T until it fits the interval):
        # the same SO_RCVTIMEO for both, no setsockopt between them
        self._wait = self.period
        while self._wait > self.interval and self._wait > self.period / 64:
            self._wait *= 0.5
        self._task = self._bus.send_periodic(self._frames, self.interval,
                                             duration=(n + 1.5) * self.interval, store_task=False)

    def recv(self, timeout: Optional[float]):
        """The loop's receive: what `wait` took off the hot path first."""
        if self._held:
            return self._held.popleft()
        return self._hot(timeout)

    def wait(self, j: int) -> float:
        """SYNC j: its time on the wire, on the loop's clock; sets `deadline`. The loop does
        not wake for SYNC: it waits for the answer (which follows SYNC on the wire), then
        reads SYNC's timestamp, which is there by then."""
        c = j % codec.SYNC_COUNTER_MAX + 1
        hot, held, wait = self._hot, self._held, self._wait
        r = self._poll(j, c) if self.poll and j > 0 else None
        while r is None:        # answer first: SYNC j is on the socket by then, echoes before it
            f = hot(wait)
            if f is not None:
                held.append(f)
            r = self._scan(j, c)
            if r is None and time.time() > self._last + self.timeout:
                raise Abort(f"SYNC {j}: not on the bus within {self.timeout:g} s of the previous "
                            "one (the kernel's SYNC task stopped?)")
        data, ts = r
        self._last = ts
        self.sent += 1
        rec = self._rec
        if self.pending and j > 0 and not rec.miss[j - 1]:   # echoed after this SYNC: late
            rec.miss[j - 1], rec.miss_reason[j - 1] = True, MissReason.SEND_LATE
        if self._hook is not None:
            self._log(data, ts)
        t = self._t = ts - self._offset
        self.deadline = t + self.interval
        return t

    def _poll(self, j: int, c: int):
        """Busy-poll for SYNC j until one interval after it was due: a CPU that idles until
        the kernel's timer wakes it starts late (0.1-1 ms in the UML guest), one that polls
        does not. Each poll is a syscall, where the plant's wake-up preempts the loop."""
        now = time.perf_counter
        end = self._t + 2 * self.interval
        while True:
            r = self._scan(j, c)
            if r is not None or now() > end:
                return r

    def _scan(self, j: int, c: int):
        """What the wire socket holds, up to SYNC j: (data, time) of SYNC j, or None."""
        recv = self.port.recv_stamped
        while True:
            r = recv(0.0)
            if r is None:
                return None
            fid, data, ts = r
            if fid == codec.SYNC_ID:
                if len(data) == 1 and data[0] == c:
                    return data, ts
                raise Abort(f"SYNC {j}: a SYNC with counter {data.hex() or 'none'} on the bus, "
                            f"expected {c:02x}: another SYNC producer, or frames lost on the "
                            "controller's socket")
            k = _RPDO.get(fid)
            if k is not None:
                self._echo(j, k, fid, data)
            elif fid == ERROR_FRAME:
                self._cnt["rx_error_frames"] += 1

    def _log(self, data: bytes, ts: float) -> None:
        """The kernel's SYNC to the frame tap, as sent by us (a tap with `raw` gets no
        can.Message built)."""
        raw = getattr(self._hook, "raw", None)
        if raw is not None:
            raw("tx", codec.SYNC_ID, data)
        else:
            self._hook(can.Message(timestamp=ts, arbitration_id=codec.SYNC_ID, data=data,
                                   is_extended_id=False, is_rx=False), "tx")

    def _echo(self, j: int, k: int, fid: int, data: bytes) -> None:
        q = self._expect[k]
        if q and q[0] == data:
            q.popleft()
            self.pending -= 1
            self.latched[k] = codec.decode_rpdo(data)[1]
            return
        self._cnt["rx_bad_id"] += 1
        if len(self._rec.errors) < 50:
            self._rec.errors.append(f"SYNC {j}: RPDO 0x{fid:03X} = {data.hex()} on the bus that "
                                    "this controller did not send (another master?)")

    def send_many(self, frames) -> None:
        self._send(frames)
        for fid, data in frames:
            self._expect[_RPDO[fid]].append(data)
        self.pending += len(frames)

    def stop(self) -> list[str]:
        """TX_DELETE of this run's task (a no-op once stopped); returns the problems met."""
        task, self._task = self._task, None
        if task is None:
            return []
        try:
            task.stop()
        except Exception as exc:   # the interface went down: closing the socket deletes it
            return [f"SYNC task: TX_DELETE failed ({exc})"]
        while True:   # the SYNCs after the last step (an abort): counted, logged
            r = self.port.recv_stamped(0.0)
            if r is None:
                return []
            fid, data, ts = r
            if fid == codec.SYNC_ID:
                self.sent += 1
                if self._hook is not None:
                    self._log(data, ts)

    def close(self) -> None:
        self.stop()
        self._bus.shutdown()
