"""Ports (`make_port(bus)`): the per-frame hot path of one node. `send(id, data)`,
`recv(timeout) -> (id, data) | None` and `recv_frame(timeout) -> (id, data, time) | None`
avoid constructing `can.Message` objects; on SocketCAN they talk to the bus's raw socket
directly (recvmmsg / sendmmsg, the receive timeout as SO_RCVTIMEO), which matters in
slow-syscall environments such as the UML guest (a syscall, a clock read included, costs
~25 us there; python-can's generic recv makes ~8).

Time: a received frame's time is when it reached the bus: the kernel's receive timestamp on
SocketCAN, the sender's clock on the virtual bus, both on time.time()'s clock (`stamps`
True), so the loop can tell a frame that came after its SYNC from one that came before,
whatever order it reads them in. Other interfaces stamp on their own clocks (`stamps`
False). A port counts frames in both directions and reports every frame to its hook:
`hook.raw(direction, id, data, time)` when the hook has one (no can.Message built; sent
frames are stamped once per burst, before it leaves), else `hook(msg, direction)`.
"""
from __future__ import annotations

import collections
import errno
import os
import socket
import struct
import time
from typing import Optional

import can

from can_bridge.wire.bus import (CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG, ERROR_FRAME, FrameHook,
                            VirtualBus)

_CAN_FRAME = struct.Struct("=IB3x8s")
_TIMESPEC = struct.Struct("@ll")
_CMSG_HDR = struct.Struct("@Nii")   # cmsg_len, cmsg_level, cmsg_type


class Port:
    """Hot path of one node on one bus: raw send/recv plus counters and a frame hook."""

    stamps = False   # a received frame's time is on time.time()'s clock (module docstring)
    poll_timeout = 0.0   # s a busy-waiting loop blocks per poll (VirtualPort: see there)

    def __init__(self, bus: can.BusABC, on_frame: Optional[FrameHook] = None) -> None:
        self.bus = bus
        self.on_frame = on_frame
        self.tx = 0
        self.rx = 0
        self.error_frames = 0
        self.own_ids: frozenset = frozenset()   # received but ours (the kernel sent them): "tx"

    @property
    def on_frame(self) -> Optional[FrameHook]:
        return self._hook

    @on_frame.setter
    def on_frame(self, hook: Optional[FrameHook]) -> None:
        # a hook with raw(direction, id, data) gets standard data frames without a
        # can.Message being built (~2 us a frame, ~13 frames a step)
        self._hook = hook
        self._raw = getattr(hook, "raw", None)

    # subclasses implement _send(id, data) and _recv(timeout) -> (id, data, ts) | None, where
    # a frame that is not a standard data frame comes as (ERROR_FRAME, its can.Message, ts)
    def send(self, arb_id: int, data: bytes) -> None:
        hook = self._hook
        t = time.time() if hook is not None else 0.0   # before it leaves: before any answer
        self._send(arb_id, data)
        self.tx += 1
        if self._raw is not None:
            self._raw("tx", arb_id, data, t)
        elif hook is not None:
            hook(can.Message(timestamp=t, arbitration_id=arb_id, data=data,
                             is_extended_id=False, is_rx=False), "tx")

    def send_many(self, frames) -> None:
        """Send [(id, data), ...] in order (one syscall on SocketCAN)."""
        for arb_id, data in frames:
            self.send(arb_id, data)

    def recv(self, timeout: Optional[float]) -> Optional[tuple[int, bytes]]:
        """Next frame as (id, data), or None after `timeout` s. id is ERROR_FRAME for an
        error/remote/extended frame (counted in `error_frames`, never a measurement)."""
        r = self.recv_frame(timeout)
        return None if r is None else (r[0], r[1])

    def recv_frame(self, timeout: Optional[float]) -> Optional[tuple[int, bytes, float]]:
        """Next frame as (id, data, time it reached the bus), see `recv` and `stamps`."""
        r = self._recv(timeout)
        if r is None:
            return None
        self.rx += 1
        return self.tap(r)

    def tap(self, r):
        """A received frame (id, data, time) to the hook, as `recv_frame` returns it (for a
        reader of `recv_stamped` that keeps the frame: kernel_sync)."""
        arb_id, data, ts = r
        if arb_id == ERROR_FRAME:   # rare: the frame as it was (id, flags), for the log
            self.error_frames += 1
            if self._hook is not None:
                self._hook(data, "rx")
            return arb_id, bytes(data.data), ts
        if not ts:
            ts = time.time()
        if self._raw is not None:
            self._raw("tx" if arb_id in self.own_ids else "rx", arb_id, data, ts)
        elif self._hook is not None:
            own = arb_id in self.own_ids
            self._hook(can.Message(timestamp=ts, arbitration_id=arb_id, data=data,
                                   is_extended_id=False, is_rx=not own), "tx" if own else "rx")
        return arb_id, data, ts

    def drain(self) -> int:
        """Discard everything already received (the frame hook still sees it); returns how
        many frames."""
        n = 0
        while self.recv(0.0) is not None:
            n += 1
        return n

    def recv_stamped(self, timeout: Optional[float]):
        """(id, data, receive time) or None, without the frame hook: for a caller that
        logs what it keeps. The time is the kernel's (s since the epoch) on SocketCAN; an
        odd frame comes as (ERROR_FRAME, its can.Message, time)."""
        r = self._recv(timeout)
        if r is not None:
            self.rx += 1
        return r

    def _send(self, arb_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))

    def _recv(self, timeout):
        msg = self.bus.recv(timeout)
        if msg is None:
            return None
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return (ERROR_FRAME, msg, msg.timestamp)
        return (msg.arbitration_id, bytes(msg.data), msg.timestamp)


def _odd_frame(can_id: int, dlc: int, data: bytes, ts: float, size: int = 16) -> can.Message:
    """A SocketCAN frame that is no standard data frame (extended, remote, error, or a CAN FD
    frame of `size` bytes), as a can.Message with its real id and flags."""
    extended = bool(can_id & CAN_EFF_FLAG)
    return can.Message(timestamp=ts, arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF),
                       is_extended_id=extended, is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                       is_error_frame=bool(can_id & CAN_ERR_FLAG) or size != 16,
                       dlc=min(dlc, 8), data=b"" if can_id & CAN_RTR_FLAG else data[:min(dlc, 8)],
                       is_rx=True)


class VirtualPort(Port):
    stamps = True
    # a peer in this process (a plant thread) needs the interpreter lock to answer: a busy
    # loop's poll blocks briefly instead of spinning with the lock held (an in-sender peer
    # has answered before the poll, which then returns at once)
    poll_timeout = 5e-5

    def _send(self, arb_id: int, data: bytes) -> None:
        self.bus.send_raw(arb_id, data)

    def _recv(self, timeout):
        return self.bus.recv_raw(timeout)


class _MMsg:
    """sendmmsg / recvmmsg through ctypes (Linux): many CAN frames per syscall."""

    CTRL = 32   # cmsghdr (16) + struct timespec (16): SO_TIMESTAMPNS of each frame

    def __init__(self, nmax: int, control: bool) -> None:
        import ctypes

        class iovec(ctypes.Structure):
            _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]

        class msghdr(ctypes.Structure):
            _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32),
                        ("iov", ctypes.c_void_p), ("iovlen", ctypes.c_size_t),
                        ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                        ("flags", ctypes.c_int)]

        class mmsghdr(ctypes.Structure):
            _fields_ = [("hdr", msghdr), ("len", ctypes.c_uint)]

        libc = ctypes.CDLL(None, use_errno=True)
        self.sendmmsg = libc.sendmmsg
        self.recvmmsg = libc.recvmmsg
        for f in (self.sendmmsg, self.recvmmsg):
            f.restype = ctypes.c_int
        self.sendmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
        self.recvmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int,
                                  ctypes.c_void_p]
        self.ctypes = ctypes
        self.n = nmax
        self.buf = bytearray(16 * nmax)
        self.ctrl = bytearray(self.CTRL * nmax)
        cbuf = (ctypes.c_char * len(self.buf)).from_buffer(self.buf)
        cctl = (ctypes.c_char * len(self.ctrl)).from_buffer(self.ctrl)
        self._keep = (cbuf, cctl)
        base, cbase = ctypes.addressof(cbuf), ctypes.addressof(cctl)
        self.iov = (iovec * nmax)()
        self.msgs = (mmsghdr * nmax)()
        for i in range(nmax):
            self.iov[i].base, self.iov[i].len = base + 16 * i, 16
            h = self.msgs[i].hdr
            h.iov, h.iovlen = ctypes.addressof(self.iov[i]), 1
            if control:   # receive: room for the timestamp; send: none (EINVAL otherwise)
                h.control, h.controllen = cbase + self.CTRL * i, self.CTRL
        self.msgs_p = ctypes.addressof(self.msgs)


MSG_WAITFORONE = 0x10000
SCM_TIMESTAMPNS = 35


class SocketcanPort(Port):
    """Straight on python-can's SocketCAN socket: `send_many` puts a whole burst on the
    wire with one sendmmsg, `recv` drains up to 32 frames per recvmmsg (kernel
    timestamps included); the receive timeout is SO_RCVTIMEO (set only when it changes).
    Falls back to one send/recv per frame where sendmmsg is unavailable."""

    stamps = True

    def __init__(self, bus: can.BusABC, on_frame: Optional[FrameHook] = None) -> None:
        super().__init__(bus, on_frame)
        self.sock: socket.socket = bus.socket
        self.sock.settimeout(None)          # blocking; timeouts through SO_RCVTIMEO
        self.fd = self.sock.fileno()
        self._timeout: Optional[float] = -1.0
        self._rx: list = []
        self._rx_i = 0
        try:
            self._mm_tx = _MMsg(16, control=False)
            self._mm_rx = _MMsg(32, control=True)
        except (OSError, AttributeError):
            self._mm_tx = self._mm_rx = None

    def _set_timeout(self, timeout: Optional[float]) -> None:
        t = 0.0 if timeout is None else max(timeout, 1e-6)
        sec = int(t)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                             struct.pack("@ll", sec, int((t - sec) * 1e6)))
        self._timeout = timeout

    def _send(self, arb_id: int, data: bytes) -> None:
        frame = _CAN_FRAME.pack(arb_id, len(data), data)
        for attempt in range(200):
            try:
                self.sock.send(frame)
                return
            except OSError as exc:   # ENOBUFS: tx queue full on a real interface
                if exc.errno != errno.ENOBUFS or attempt == 199:
                    raise can.CanOperationError(f"send 0x{arb_id:03X}: {exc.strerror}") from exc
                time.sleep(0.0001)

    def send_many(self, frames) -> None:
        mm = self._mm_tx
        n = len(frames)
        if mm is None or n < 2 or n > mm.n:
            for arb_id, data in frames:
                self.send(arb_id, data)
            return
        buf = mm.buf
        for i, (arb_id, data) in enumerate(frames):
            _CAN_FRAME.pack_into(buf, 16 * i, arb_id, len(data), data)
        t = time.time() if self._hook is not None else 0.0   # one stamp for the burst
        done = 0
        attempt = 0
        while done < n:
            r = mm.sendmmsg(self.fd, mm.msgs_p + done * mm.ctypes.sizeof(mm.msgs[0]), n - done, 0)
            if r < 0:
                err = mm.ctypes.get_errno()
                attempt += 1
                if err in (errno.ENOBUFS, errno.EINTR, errno.EAGAIN) and attempt < 200:
                    time.sleep(0.0001)
                    continue
                raise can.CanOperationError(f"sendmmsg: {os.strerror(err)}")
            done += r
        self.tx += n
        if self._raw is not None:
            for arb_id, data in frames:
                self._raw("tx", arb_id, data, t)
        elif self._hook is not None:
            for arb_id, data in frames:
                self._hook(can.Message(timestamp=t, arbitration_id=arb_id, data=data,
                                       is_extended_id=False, is_rx=False), "tx")

    def _recv(self, timeout):
        rx = self._rx
        if self._rx_i < len(rx):
            r = rx[self._rx_i]
            self._rx_i += 1
            return r
        mm = self._mm_rx
        if mm is None:
            return self._recv_one(timeout)
        flags = MSG_WAITFORONE
        if timeout is not None and timeout <= 0:
            flags |= socket.MSG_DONTWAIT
        elif timeout != self._timeout:
            self._set_timeout(timeout)
        while True:
            n = mm.recvmmsg(self.fd, mm.msgs_p, mm.n, flags, None)
            if n >= 0:
                break
            err = mm.ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK):
                return None
            if err == errno.EINTR:   # a signal: its Python handler runs right here
                continue
            raise can.CanOperationError(f"recvmmsg: {os.strerror(err)}")
        buf, ctrl, msgs = mm.buf, mm.ctrl, mm.msgs
        out = []
        for i in range(n):
            ts = 0.0
            h = msgs[i].hdr
            if h.controllen >= 32 and _CMSG_HDR.unpack_from(ctrl, mm.CTRL * i)[2] == SCM_TIMESTAMPNS:
                sec, nsec = _TIMESPEC.unpack_from(ctrl, mm.CTRL * i + 16)
                ts = sec + nsec * 1e-9
            h.controllen = mm.CTRL
            if msgs[i].len != 16:
                out.append((ERROR_FRAME, _odd_frame(0, 0, b"", ts, msgs[i].len), ts))
                continue
            can_id, dlc, data = _CAN_FRAME.unpack_from(buf, 16 * i)
            if can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG):
                out.append((ERROR_FRAME, _odd_frame(can_id, dlc, data, ts), ts))
            else:
                out.append((can_id, data[:dlc], ts))
        self._rx = out
        self._rx_i = 1
        return out[0]

    def take_queued(self) -> list:
        """Every frame queued now, (id, data, time) each, without the hook or counting: one
        recvmmsg unless it comes back full (PacedPort's drain)."""
        out = self._rx[self._rx_i:]
        self._rx, self._rx_i = [], 0
        while True:
            r = self._recv(0.0)
            if r is None:
                return out
            out.append(r)
            if self._mm_rx is None:
                continue
            out.extend(self._rx[self._rx_i:])
            full = len(self._rx) >= self._mm_rx.n
            self._rx, self._rx_i = [], 0
            if not full:
                return out

    def _recv_one(self, timeout):
        try:
            if timeout is not None and timeout <= 0:
                buf, ts = self._recvmsg(socket.MSG_DONTWAIT)
            else:
                if timeout != self._timeout:
                    self._set_timeout(timeout)
                buf, ts = self._recvmsg(0)
        except (BlockingIOError, socket.timeout):
            return None
        if len(buf) != 16:
            return (ERROR_FRAME, _odd_frame(0, 0, b"", ts, len(buf)), ts)
        can_id, dlc, data = _CAN_FRAME.unpack(buf)
        if can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG):
            return (ERROR_FRAME, _odd_frame(can_id, dlc, data, ts), ts)
        return (can_id, data[:dlc], ts)

    def _recvmsg(self, flags: int):
        buf, anc, _flags, _addr = self.sock.recvmsg(16, 64, flags)
        ts = 0.0
        for level, kind, cdata in anc:
            if level == socket.SOL_SOCKET and len(cdata) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(cdata)
                ts = sec + nsec * 1e-9
        return buf, ts


class PacedPort(Port):
    """Two SocketCAN sockets as one port, for a device that acts on SYNC: it blocks on the
    `pace` socket (SYNC) only, and whenever that wakes it, it reads what the `data` socket
    (RPDOs, heartbeats) holds, and hands everything out in wire order (by the kernel's
    receive stamps). A synchronous RPDO waits for its SYNC anyway, so the device wakes once
    a step instead of twice (in the UML guest a wake-up costs ~0.2 ms of a 1 ms step). It
    sends through the pace socket."""

    stamps = True

    def __init__(self, pace: SocketcanPort, data: SocketcanPort,
                 on_frame: Optional[FrameHook] = None) -> None:
        self.pace, self.data = pace, data
        self._ready: collections.deque = collections.deque()
        super().__init__(pace.bus, on_frame)

    @Port.on_frame.setter
    def on_frame(self, hook: Optional[FrameHook]) -> None:
        Port.on_frame.fset(self, hook)
        self.pace.on_frame = hook        # what it sends is tapped there

    @property
    def tx(self) -> int:
        return self.pace.tx

    @tx.setter
    def tx(self, v: int) -> None:
        pass                              # counted by the pace port

    def send(self, arb_id: int, data: bytes) -> None:
        self.pace.send(arb_id, data)

    def send_many(self, frames) -> None:
        self.pace.send_many(frames)

    def _recv(self, timeout):
        ready = self._ready
        if ready:
            return ready.popleft()
        r = self.pace._recv(timeout)
        frames = []
        if r is not None:
            pace = self.pace
            frames.append(r)
            frames.extend(pace._rx[pace._rx_i:])   # the rest of its batch, already read
            pace._rx_i = len(pace._rx)
        frames.extend(self.data.take_queued())
        if not frames:
            return None
        if len(frames) > 1:
            frames.sort(key=_stamp)
        ready.extend(frames[1:])
        return frames[0]


def _stamp(frame) -> float:
    return frame[2]


def make_port(bus: can.BusABC, on_frame: Optional[FrameHook] = None) -> Port:
    if isinstance(bus, VirtualBus):
        return VirtualPort(bus, on_frame)
    if type(bus).__name__ == "SocketcanBus" and isinstance(getattr(bus, "socket", None),
                                                           socket.socket):
        return SocketcanPort(bus, on_frame)
    return Port(bus, on_frame)
