"""python-can buses from a one-line spec, and the per-node hot path ("port") on them.

Specs (`open_bus(spec, filters=...)`):

    virtual[:CHANNEL]                 in-process bus (default channel "hil-oc"): python-can's
                                      virtual interface with sender-side acceptance filters
    socketcan:IFACE                   SocketCAN, e.g. socketcan:vcan0, socketcan:can0
    INTERFACE:CHANNEL                 any python-can interface, e.g. pcan:PCAN_USBBUS1,
                                      kvaser:0, slcan:/dev/ttyACM0
    config[:CONTEXT]                  python-can's own configuration: ~/.canrc (section
                                      CONTEXT or [default]), CAN_INTERFACE / CAN_CHANNEL /
                                      CAN_BITRATE / CAN_CONFIG in the environment

Any spec may end in `,key=value` pairs passed to the python-can bus as keyword arguments
(`socketcan:can0,bitrate=1000000`, `pcan:PCAN_USBBUS1,bitrate=1000000`); values parse as
int, float, true/false, else string. A real device is therefore a configuration change.
`udp_multicast` is refused: it sends beyond loopback. A malformed spec, an unknown
interface or a bus that does not open is a one-line `UserError`.

Filters: every node passes the identifiers it consumes; on SocketCAN they become kernel
filters (CAN_RAW_FILTER) so a socket never wakes for frames it does not use; on the
virtual bus the sender delivers only to buses whose filters accept the frame (the same
effect in-process); other interfaces apply them in hardware or in python-can.

Ports (`make_port(bus)`): the per-frame hot path of one node. `send(id, data)` and
`recv(timeout) -> (id, data) | None` avoid constructing `can.Message` objects; on
SocketCAN they talk to the bus's raw socket directly (one syscall per frame, the receive
timeout as SO_RCVTIMEO), which matters in slow-syscall environments such as the UML
guest (python-can's generic recv costs ~8 syscalls there). A port counts frames in both
directions and calls `on_frame(msg, direction)` ("tx"/"rx", `msg` a `can.Message` with a
timestamp in seconds since the epoch) for every frame when a hook is set; without one
nothing is built.
"""
from __future__ import annotations

import errno
import os
import queue
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Optional

import can
from can.interfaces.virtual import VirtualBus as _PyCanVirtualBus

from plants.errors import UserError

DEFAULT_VIRTUAL_CHANNEL = "hil-oc"
FrameHook = Callable[[can.Message, str], None]

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x7FF
ERROR_FRAME = -1   # id reported by a port for an error frame / an unusable frame
_CAN_FRAME = struct.Struct("=IB3x8s")
_TIMESPEC = struct.Struct("@ll")
_CMSG_HDR = struct.Struct("@Nii")   # cmsg_len, cmsg_level, cmsg_type


# ---------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class BusSpec:
    interface: str            # python-can interface name, or "config"
    channel: Optional[str]
    kwargs: dict[str, Any] = field(default_factory=dict)
    text: str = ""

    @property
    def is_socketcan(self) -> bool:
        return self.interface == "socketcan"

    @property
    def is_virtual(self) -> bool:
        return self.interface == "virtual"


_SPEC_HELP = ("expected virtual[:CHANNEL], socketcan:IFACE, INTERFACE:CHANNEL or config[:CONTEXT], "
              "optionally followed by ,key=value")


def _value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def parse_spec(spec: str) -> BusSpec:
    """Parse a bus spec; raises UserError naming the problem."""
    if not isinstance(spec, str) or not spec.strip():
        raise UserError(f"bus spec {spec!r}: empty; {_SPEC_HELP}")
    text = spec.strip()
    head, *extras = text.split(",")
    kwargs: dict[str, Any] = {}
    for item in extras:
        key, sep, val = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise UserError(f"bus spec {spec!r}: {item!r} is not key=value; {_SPEC_HELP}")
        kwargs[key] = _value(val.strip())
    interface, sep, channel = head.partition(":")
    interface = interface.strip().lower()
    channel = channel.strip()
    if interface == "virtual":
        return BusSpec("virtual", channel or DEFAULT_VIRTUAL_CHANNEL, kwargs, text)
    if interface == "config":
        return BusSpec("config", channel or None, kwargs, text)
    if interface == "udp_multicast":
        raise UserError(f"bus spec {spec!r}: udp_multicast sends beyond loopback and is refused; "
                        "use virtual or socketcan:vcan0")
    if interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(i for i in can.interfaces.VALID_INTERFACES
                                 if i != "udp_multicast"))
        raise UserError(f"bus spec {spec!r}: unknown python-can interface {interface!r} "
                        f"(known: {known}, or config)")
    if not sep or not channel:
        raise UserError(f"bus spec {spec!r}: interface {interface!r} needs a channel, "
                        f"e.g. {interface}:CHANNEL; {_SPEC_HELP}")
    return BusSpec(interface, channel, kwargs, text)


def exact_filters(ids: Iterable[int]) -> list[dict[str, Any]]:
    """python-can filters accepting exactly these standard identifiers."""
    return [{"can_id": i, "can_mask": CAN_SFF_MASK, "extended": False} for i in sorted(set(ids))]


def open_bus(spec: str | BusSpec, filters: Optional[Iterable[int]] = None,
             rcvbuf: Optional[int] = None) -> can.BusABC:
    """A python-can bus for `spec`, accepting only the standard IDs in `filters`
    (None: everything). `rcvbuf` raises the SocketCAN receive buffer (bytes)."""
    bs = parse_spec(spec) if isinstance(spec, str) else spec
    can_filters = exact_filters(filters) if filters is not None else None
    try:
        if bs.is_virtual:
            bus: can.BusABC = VirtualBus(channel=bs.channel, can_filters=can_filters, **bs.kwargs)
        elif bs.interface == "config":
            cfg = can.util.load_config(context=bs.channel)
            if cfg.get("interface") == "udp_multicast":
                raise UserError(f"bus spec {bs.text!r}: python-can configuration selects "
                                "udp_multicast, which sends beyond loopback; refused")
            bus = can.Bus(config_context=bs.channel, can_filters=can_filters, **bs.kwargs)
        else:
            bus = can.Bus(interface=bs.interface, channel=bs.channel, can_filters=can_filters,
                          **bs.kwargs)
    except UserError:
        raise
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        detail = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise UserError(f"bus {bs.text!r}: cannot open ({detail.strip()})") from None
    if rcvbuf and isinstance(getattr(bus, "socket", None), socket.socket):
        _raise_rcvbuf(bus.socket, rcvbuf)
    return bus


def _raise_rcvbuf(sock: socket.socket, size: int) -> None:
    try:   # needs CAP_NET_ADMIN; beyond net.core.rmem_max otherwise
        sock.setsockopt(socket.SOL_SOCKET, 33, size)   # SO_RCVBUFFORCE
    except OSError:
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
        except OSError:
            pass


def vcan_available(channel: str = "vcan0") -> bool:
    """True if a SocketCAN interface of that name exists and can be bound."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        s.bind((channel,))
        return True
    except OSError:
        return False
    finally:
        s.close()


# ---------------------------------------------------------------------------- virtual bus
class _Queue(queue.Queue):
    """Receive queue of a filtered virtual bus: knows what its owner accepts."""

    accept: Optional[frozenset] = None       # exact standard IDs, or None (see masks)
    masks: Optional[list] = None              # [(id, mask, extended)] for general filters

    def accepts(self, arb_id: int, extended: bool = False) -> bool:
        if self.accept is not None:
            return not extended and arb_id in self.accept
        if self.masks is None:
            return True
        for fid, mask, ext in self.masks:
            if ext == extended and (arb_id & mask) == (fid & mask):
                return True
        return False


class VirtualBus(_PyCanVirtualBus):
    """python-can's in-process virtual bus with kernel-like filtering: a frame is
    delivered only to the buses whose filters accept it (python-can's own virtual
    bus copies every frame to every bus and filters on reception). Interoperates with
    plain python-can VirtualBus instances on the same channel."""

    def __init__(self, channel: Any = DEFAULT_VIRTUAL_CHANNEL, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        with can.interfaces.virtual.channels_lock:
            self.channel.remove(self.queue)
            self.queue = _Queue(self.queue.maxsize)
            self.channel.append(self.queue)
        self._apply_filters(self._filters)

    def _apply_filters(self, filters) -> None:  # called by BusABC.set_filters
        q = getattr(self, "queue", None)
        if not isinstance(q, _Queue):
            return
        if not filters:
            q.accept, q.masks = None, None
        elif all(f.get("can_mask", 0) == CAN_SFF_MASK and not f.get("extended", False)
                 for f in filters):
            q.accept, q.masks = frozenset(f["can_id"] for f in filters), None
        else:
            q.accept = None
            q.masks = [(f["can_id"], f["can_mask"], bool(f.get("extended", False)))
                       for f in filters]
        self._is_filtered = True

    def send_raw(self, arb_id: int, data: bytes) -> None:
        self._check_if_open()
        ts = time.time()
        item = None
        for q in self.channel:
            if q is self.queue and not self.receive_own_messages:
                continue
            if isinstance(q, _Queue):
                if q.accepts(arb_id):
                    q.put((arb_id, data, ts))
            else:
                if item is None:
                    item = can.Message(timestamp=ts, arbitration_id=arb_id, data=data,
                                       is_extended_id=False, channel=self.channel_id)
                q.put(item)

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        self._check_if_open()
        ts = msg.timestamp if self.preserve_timestamps else time.time()
        data = bytes(msg.data)
        for q in self.channel:
            if q is self.queue and not self.receive_own_messages:
                continue
            if isinstance(q, _Queue):
                if not q.accepts(msg.arbitration_id, msg.is_extended_id):
                    continue
                if not msg.is_extended_id and not msg.is_remote_frame and not msg.is_error_frame:
                    q.put((msg.arbitration_id, data, ts))
                    continue
            copy = can.Message(timestamp=ts, arbitration_id=msg.arbitration_id, data=data,
                               is_extended_id=msg.is_extended_id,
                               is_remote_frame=msg.is_remote_frame,
                               is_error_frame=msg.is_error_frame, dlc=msg.dlc,
                               channel=self.channel_id, is_rx=q is not self.queue)
            q.put(copy)

    def _get(self, timeout: Optional[float]):
        """Next accepted item (tuple or Message) or None on timeout."""
        q = self.queue
        while True:
            try:
                if timeout is None:
                    item = q.get()
                elif timeout <= 0:
                    item = q.get_nowait()
                else:
                    item = q.get(timeout=timeout)
            except queue.Empty:
                return None
            if type(item) is tuple or q.accepts(item.arbitration_id, item.is_extended_id):
                return item
            # a frame from an unfiltered python-can VirtualBus peer that we do not accept:
            # drop it and keep waiting (the remaining timeout is not shortened: rare path)

    def _recv_internal(self, timeout: Optional[float]):
        self._check_if_open()
        item = self._get(timeout)
        if item is None:
            return None, True
        if type(item) is tuple:
            arb_id, data, ts = item
            item = can.Message(timestamp=ts, arbitration_id=arb_id, data=data,
                               is_extended_id=False, channel=self.channel_id, is_rx=True)
        return item, True

    def recv_raw(self, timeout: Optional[float]):
        item = self._get(timeout)
        if item is None or type(item) is tuple:
            return item
        if item.is_extended_id or item.is_remote_frame or item.is_error_frame:
            return (ERROR_FRAME, bytes(item.data), item.timestamp)
        return (item.arbitration_id, bytes(item.data), item.timestamp)


# ---------------------------------------------------------------------------- ports
class Port:
    """Hot path of one node on one bus: raw send/recv plus counters and a frame hook."""

    def __init__(self, bus: can.BusABC, on_frame: Optional[FrameHook] = None) -> None:
        self.bus = bus
        self.on_frame = on_frame
        self.tx = 0
        self.rx = 0
        self.error_frames = 0

    # subclasses implement _send(id, data) and _recv(timeout) -> (id, data, ts) | None
    def send(self, arb_id: int, data: bytes) -> None:
        self._send(arb_id, data)
        self.tx += 1
        if self.on_frame is not None:
            self.on_frame(can.Message(timestamp=time.time(), arbitration_id=arb_id, data=data,
                                      is_extended_id=False, is_rx=False), "tx")

    def send_many(self, frames) -> None:
        """Send [(id, data), ...] in order (one syscall on SocketCAN)."""
        for arb_id, data in frames:
            self.send(arb_id, data)

    def recv(self, timeout: Optional[float]) -> Optional[tuple[int, bytes]]:
        """Next frame as (id, data), or None after `timeout` s. id is ERROR_FRAME for an
        error/remote/extended frame (counted in `error_frames`, never a measurement)."""
        r = self._recv(timeout)
        if r is None:
            return None
        self.rx += 1
        arb_id, data, ts = r
        if arb_id == ERROR_FRAME:
            self.error_frames += 1
        if self.on_frame is not None:
            self.on_frame(can.Message(timestamp=ts or time.time(),
                                      arbitration_id=max(arb_id, 0), data=data,
                                      is_extended_id=False, is_rx=True,
                                      is_error_frame=arb_id == ERROR_FRAME), "rx")
        return arb_id, data

    def drain(self) -> int:
        """Discard everything already received; returns how many frames."""
        n = 0
        while self._recv(0.0) is not None:
            n += 1
        return n

    def _send(self, arb_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))

    def _recv(self, timeout):
        msg = self.bus.recv(timeout)
        if msg is None:
            return None
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return (ERROR_FRAME, bytes(msg.data), msg.timestamp)
        return (msg.arbitration_id, bytes(msg.data), msg.timestamp)


class VirtualPort(Port):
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
        if self.on_frame is not None:
            ts = time.time()
            for arb_id, data in frames:
                self.on_frame(can.Message(timestamp=ts, arbitration_id=arb_id, data=data,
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
                out.append((ERROR_FRAME, b"", ts))
                continue
            can_id, dlc, data = _CAN_FRAME.unpack_from(buf, 16 * i)
            if can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG):
                out.append((ERROR_FRAME, data[:min(dlc, 8)], ts))
            else:
                out.append((can_id, data[:dlc], ts))
        self._rx = out
        self._rx_i = 1
        return out[0]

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
            return (ERROR_FRAME, b"", ts)
        can_id, dlc, data = _CAN_FRAME.unpack(buf)
        if can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG):
            return (ERROR_FRAME, data[:min(dlc, 8)], ts)
        return (can_id, data[:dlc], ts)

    def _recvmsg(self, flags: int):
        buf, anc, _flags, _addr = self.sock.recvmsg(16, 64, flags)
        ts = 0.0
        for level, kind, cdata in anc:
            if level == socket.SOL_SOCKET and len(cdata) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(cdata)
                ts = sec + nsec * 1e-9
        return buf, ts


def make_port(bus: can.BusABC, on_frame: Optional[FrameHook] = None) -> Port:
    if isinstance(bus, VirtualBus):
        return VirtualPort(bus, on_frame)
    if type(bus).__name__ == "SocketcanBus" and isinstance(getattr(bus, "socket", None),
                                                           socket.socket):
        return SocketcanPort(bus, on_frame)
    return Port(bus, on_frame)


SCHED_POLICIES = ("default", "batch")


def set_scheduling(policy: str) -> None:
    """Scheduling policy of this process (inherited by processes it starts).

    "default" leaves it alone. "batch" selects SCHED_BATCH: a task woken by a frame does
    not preempt the running one, so a burst sent with one sendmmsg is received with one
    recvmmsg instead of a context switch per frame. It pays on a single CPU (the UML
    guest: ~400 -> ~280 us per lockstep step) and costs wake-up latency on a loaded
    multi-core host; real-time deployments would rather use SCHED_FIFO and isolated CPUs
    (not done here: the real-time SYNC loop spins, which would starve a FIFO plant on
    the same CPU)."""
    if policy == "default":
        return
    if policy != "batch":
        raise UserError(f"scheduling policy {policy!r}: expected one of {', '.join(SCHED_POLICIES)}")
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError) as exc:
        raise UserError(f"cannot select SCHED_BATCH: {exc}") from None
