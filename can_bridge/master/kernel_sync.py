"""Real time over SocketCAN with SYNC from the kernel: `KernelSync`, used by `sync_loop.run_loop`.

The broadcast manager (CAN_BCM, a TX_SETUP of our own: `BcmTask`) sends SYNC: the 240 frames
with counters 1..240 cycled every `period - trim`, n + 1 of them, the first one interval
after the loop is ready, then it stops by itself. Its timer re-arms from its own expiry, so a kernel
whose timers fire L late stretches every period by L; `trim` ([wire] sync_trim) takes that
off. The loop does not pace SYNC, it reads it: during a run the controller's hot socket
also receives SYNC and, with CAN_RAW_RECV_OWN_MSGS, the controller's own setpoints, so one
socket holds everything in wire order (the loopback of vcan and of echo-capable drivers is
that order), each frame with the kernel's receive timestamp:

- step j starts when SYNC j is read; its time is SYNC j's timestamp, and the loop keeps its
  time on that clock (time.time(): in the UML guest it and perf_counter disagree by up to
  0.7 ms at times); its deadline is one interval later. Frames read before SYNC j (a late answer to j-1) go to the loop, which
  counts them stale; reading stops at SYNC j+1, so a step's answer is exactly what came
  between its SYNC and the next;
- a drive latched at SYNC j the last of our setpoints whose echo came before SYNC j, per
  drive; setpoints not echoed by then missed their slot (SEND_LATE), whatever the user-space
  clock said;
- an RPDO that is no echo of ours is another master's: counted (bad_id) and never taken for
  ours, so the torque check still sees what it makes a drive do.

One socket, one receive per poll: in the UML guest a syscall costs ~25 us of a 1 ms step.
Frames are logged here as the loop would (SYNC as sent by us, echoes not twice).

Stopping: `stop()` (TX_DELETE) whenever a run ends, aborts or raises, after the drives are
safe; if the process dies, the kernel closes the BCM socket and deletes the task with it, so
SYNC stops and the drives' SYNC watchdog faults them.
"""
from __future__ import annotations

import math
import socket
import struct
import time
from collections import deque
from typing import Optional

import can

from can_bridge.wire import bus as canbus
from can_bridge.wire import codec
from can_bridge.wire.record import MissReason
from can_bridge.master.sync_loop import Abort

_RPDO = {fid: k for k, fid in enumerate(codec.DRIVE_RPDO_IDS)}
STREAM_IDS = (codec.SYNC_ID,) + codec.DRIVE_RPDO_IDS   # what the hot socket adds for a run


_BCM_HEAD = struct.Struct("@3I4l2I0q")     # struct bcm_msg_head (linux/can/bcm.h)
_CAN_FRAME = struct.Struct("=IB3x8s")
TX_SETUP, TX_DELETE = 1, 2
SETTIMER, STARTTIMER = 0x0001, 0x0002


class BcmTask:
    """A broadcast-manager transmit task of our own (the kernel ABI, linux/can/bcm.h):
    `count` frames of `frames`, cycled, one every `interval`, the first one interval after
    the start (no TX_ANNOUNCE: the loop is reading before SYNC 0 leaves), then none. The
    kernel deletes it with the socket if this process dies."""

    def __init__(self, channel: str, can_id: int, frames: list[bytes], interval: float,
                 count: int) -> None:
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_DGRAM, socket.CAN_BCM)
        try:
            self.sock.connect((channel,))
            sec = int(interval)
            usec = int(round((interval - sec) * 1e6))
            head = _BCM_HEAD.pack(TX_SETUP, SETTIMER | STARTTIMER, count, sec, usec, 0, 0,
                                  can_id, len(frames))
            self.sock.send(head + b"".join(_CAN_FRAME.pack(can_id, len(d), d) for d in frames))
        except OSError:
            self.sock.close()
            raise
        self.can_id = can_id

    def stop(self) -> None:
        try:
            self.sock.send(_BCM_HEAD.pack(TX_DELETE, 0, 0, 0, 0, 0, 0, self.can_id, 0))
        except OSError:
            pass      # already over (count frames sent): nothing to delete
        finally:
            self.sock.close()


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
    Per run: `start`, `go`, then `wait(j)` at every step, frames through `recv`, setpoints
    through `send_many`, `stop`."""

    def __init__(self, spec: canbus.BusSpec, period: float, trim: float, rcvbuf: int,
                 timeout: float, poll: bool = False) -> None:
        self.period, self.interval = period, period - trim
        self.timeout = timeout      # s: SYNC j must follow SYNC j-1 within this
        self.poll = poll            # (kept for the settings; the stream is polled when busy)
        self.channel = spec.channel
        self._frames = [codec.encode_sync(c) for c in range(1, codec.SYNC_COUNTER_MAX + 1)]
        self._task = None
        self.port = None
        self.sent = 0
        self.deadline = math.nan
        self.latched = [0, 0, 0]

    def start(self, n: int, rec, cnt: dict, port, first=(), busy: bool = False) -> None:
        """Start n + 1 SYNCs (the first leaves at once). `port`: the controller's hot
        SocketcanPort (its filter already takes SYNC and the RPDO ids: ControllerNode);
        `first`: setpoints sent before SYNC 0; `busy`: poll, never sleep."""
        self.port = port
        self._own_msgs(1)
        self.busy = busy
        self._recv = port.recv_stamped
        self._rec, self._cnt = rec, cnt
        self._held: deque = deque()    # frames for the loop, read while looking for a SYNC
        self._syncs: deque = deque()   # SYNCs read, not yet taken by wait()
        self.latched = [0, 0, 0]
        self._expect = (deque(), deque(), deque())   # our setpoints not yet seen on the wire
        self.pending = 0
        self.sent = 0
        self._stopping = False
        self._last = time.time()
        self._j = -1
        self._wait = self.period    # the blocking receive's timeout (not busy)
        while self._wait > self.interval and self._wait > self.period / 64:
            self._wait *= 0.5
        port.drain()
        if first:
            self.send_many(list(first))
        self._n = n

    def go(self) -> None:
        """SYNC 0 leaves one interval from now (the loop calls this when it is ready to read
        it: a task that starts earlier leaves the loop behind from its first step,
        milliseconds in the UML guest, where a drive that sees no setpoint for 10 SYNCs
        faults)."""
        self._last = time.time() + self.interval
        try:
            self._task = BcmTask(self.channel, codec.SYNC_ID, self._frames, self.interval,
                                 self._n + 1)
        except OSError as exc:
            raise Abort(f"the kernel's SYNC task could not start on {self.channel}: "
                        f"{exc.strerror or exc}") from None

    def _own_msgs(self, on: int) -> None:
        """Our own frames back on the hot socket, in wire order (SocketCAN; a virtual bus
        in the tests is opened with receive_own_messages)."""
        sock = getattr(self.port, "sock", None)
        if sock is not None:
            sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_RECV_OWN_MSGS, on)

    # ---- the stream
    def _take(self, timeout: Optional[float]):
        """The next frame for the loop (id, data, time), or None: our echoes are accounted
        for (the latch), a SYNC is kept for wait() (and ends the step's frames)."""
        while True:
            r = self._recv(timeout)
            if r is None:
                return None
            fid, data, ts = r
            if fid == codec.SYNC_ID:
                self._syncs.append((data, ts))
                return None
            k = _RPDO.get(fid)
            if k is not None:
                self._echo(k, fid, data, ts)
                timeout = 0.0
                continue
            return self.port.tap(r)         # the answer, or a stranger: logged as received

    def recv(self, timeout: Optional[float]):
        """The loop's receive: what this step's SYNC brought, up to the next SYNC."""
        if self._held:
            return self._held.popleft()
        if self._syncs:
            return None       # the next step has begun: its frames wait for it
        return self._take(timeout)

    def over(self) -> Optional[float]:
        """The time of the next SYNC if it has been read (the current step's period is
        over), else None."""
        return self._syncs[0][1] if self._syncs else None

    def wait(self, j: int) -> tuple[float, float]:
        """SYNC j: its time on the wire (the kernel's clock, CLOCK_REALTIME, which the loop
        runs on with this SYNC), twice (the loop's clock, the frames'); sets `deadline`.
        Frames read before it go to the loop (stale there)."""
        c = j % codec.SYNC_COUNTER_MAX + 1
        held, k = self._held, 0
        tmo = 0.0 if self.busy else self._wait
        while not self._syncs:
            f = self._take(tmo)
            if f is not None:
                held.append(f)
                continue
            k += 1
            if (not self.busy or k % 64 == 0) and time.time() > self._last + self.timeout:
                raise Abort(f"SYNC {j}: not on the bus within {self.timeout:g} s of the previous "
                            "one (the kernel's SYNC task stopped?)")
        data, ts = self._syncs.popleft()
        if len(data) != 1 or data[0] != c:
            raise Abort(f"SYNC {j}: a SYNC with counter {data.hex() or 'none'} on the bus, "
                        f"expected {c:02x}: another SYNC producer, or frames lost on the "
                        "controller's socket")
        self._last = ts
        self.sent += 1
        self._j = j
        rec = self._rec
        if self.pending and j > 0 and not rec.miss[j - 1]:   # echoed after this SYNC: late
            rec.miss[j - 1], rec.miss_reason[j - 1] = True, MissReason.SEND_LATE
        self._log(data, ts)
        self.deadline = ts + self.interval
        return ts, ts

    def _log(self, data: bytes, ts: float) -> None:
        """The kernel's SYNC to the frame tap, as sent by us."""
        port = self.port
        if port._raw is not None:
            port._raw("tx", codec.SYNC_ID, data, ts)
        elif port._hook is not None:
            port._hook(can.Message(timestamp=ts, arbitration_id=codec.SYNC_ID, data=data,
                                   is_extended_id=False, is_rx=False), "tx")

    def _echo(self, k: int, fid: int, data: bytes, ts: float) -> None:
        q = self._expect[k]
        if q and q[0] == data:
            q.popleft()
            self.pending -= 1
            self.latched[k] = codec.decode_rpdo(data)[1]
            return
        if self._stopping:      # the run is over: our disable frames (logged when sent)
            return
        self._cnt["rx_bad_id"] += 1
        port = self.port
        if port._raw is not None:      # another master's: on the bus, so in the log
            port._raw("rx", fid, data, ts)
        if len(self._rec.errors) < 50:
            self._rec.errors.append(f"SYNC {self._j}: RPDO 0x{fid:03X} = {data.hex()} on the bus "
                                    "that this controller did not send (another master?)")

    def send_many(self, frames) -> None:
        self.port.send_many(frames)
        for fid, data in frames:
            self._expect[_RPDO[fid]].append(data)
        self.pending += len(frames)

    def stop(self) -> list[str]:
        """TX_DELETE of this run's task (a no-op once stopped); returns the problems met.
        The SYNCs after the last step (an abort) are counted and logged."""
        task, self._task = self._task, None
        if task is None:
            return []
        problems = []
        self._stopping = True
        try:
            task.stop()
        except Exception as exc:   # the interface went down: closing the socket deletes it
            problems.append(f"SYNC task: TX_DELETE failed ({exc})")
        try:
            for data, ts in self._syncs:
                self.sent += 1
                self._log(data, ts)
            self._syncs.clear()
            while self._take(0.0) is not None or self._syncs:
                while self._syncs:
                    data, ts = self._syncs.popleft()
                    self.sent += 1
                    self._log(data, ts)
            self._own_msgs(0)
        except OSError as exc:
            problems.append(f"SYNC task: {exc}")
        return problems

    def close(self) -> None:
        self.stop()
