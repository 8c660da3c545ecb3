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

The per-node hot path on these buses is `can_bridge.wire.ports`.
"""
from __future__ import annotations

import logging
import queue
import socket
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


# python-can's VirtualBus also takes rx_queue_size and protocol: a bounded queue would block
# our sender (VirtualBus.send puts without a timeout), and protocol is an enum, not a word
VIRTUAL_OPTIONS = ("receive_own_messages", "preserve_timestamps")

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
        for key, val in kwargs.items():
            if key not in VIRTUAL_OPTIONS:
                raise UserError(f"bus spec {spec!r}: unknown virtual bus option {key!r}; "
                                f"accepted: {', '.join(VIRTUAL_OPTIONS)}")
            if not isinstance(val, bool):
                raise UserError(f"bus spec {spec!r}: {key} expects true or false, got {val!r}")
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
    with _CanWarnings() as captured:
        try:
            bus = _construct(bs, can_filters)
        except UserError:
            raise
        except Exception as exc:  # noqa: BLE001 - interfaces raise anything (kvaser: NameError)
            detail = getattr(exc, "strerror", None) or str(exc).strip()
            if not isinstance(exc, (can.CanError, OSError, ValueError, ImportError, TypeError)):
                detail = f"{type(exc).__name__}: {detail}" if detail else type(exc).__name__
            parts = [m for m in captured.messages if m not in detail] + [detail or type(exc).__name__]
            raise UserError(f"bus {bs.text!r}: cannot open ({'; '.join(parts)})") from None
    if rcvbuf and isinstance(getattr(bus, "socket", None), socket.socket):
        _raise_rcvbuf(bus.socket, rcvbuf)
    if filters is not None and not can_filters:
        _receive_nothing(bus)
    return bus


def _receive_nothing(bus: can.BusABC) -> None:
    """A bus that only sends (python-can reads an empty filter list as "everything": a
    socket that is never read would take a copy of every frame on the bus)."""
    if isinstance(bus, VirtualBus):
        bus.queue.accept, bus.queue.masks = frozenset(), None
        _bump_routes()
    elif isinstance(getattr(bus, "socket", None), socket.socket):
        bus.socket.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, b"")
    else:
        bus.set_filters([{"can_id": 0x7FF, "can_mask": 0x7FF, "extended": True}])   # none we use


def _construct(bs: BusSpec, can_filters) -> can.BusABC:
    if bs.is_virtual:
        return VirtualBus(channel=bs.channel, can_filters=can_filters, **bs.kwargs)
    if bs.interface == "config":
        cfg = can.util.load_config(context=bs.channel)
        if cfg.get("interface") == "udp_multicast":
            raise UserError(f"bus spec {bs.text!r}: python-can configuration selects "
                            "udp_multicast, which sends beyond loopback; refused")
        return can.Bus(config_context=bs.channel, can_filters=can_filters, **bs.kwargs)
    return can.Bus(interface=bs.interface, channel=bs.channel, can_filters=can_filters, **bs.kwargs)


class _CanWarnings(logging.Handler):
    """python-can's warnings while a bus opens ("Kvaser canlib is unavailable."): part of
    the one-line error if it does not open, passed on as usual if it does."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []
        self.logger = logging.getLogger("can")

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    @property
    def messages(self) -> list[str]:
        return [r.getMessage().strip().rstrip(".") for r in self.records]

    def __enter__(self) -> "_CanWarnings":
        self.logger.addHandler(self)
        return self

    def __exit__(self, exc_type, *_) -> None:
        self.logger.removeHandler(self)
        if exc_type is None:
            for r in self.records:
                if self.logger.isEnabledFor(r.levelno):
                    self.logger.handle(r)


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
class _Queue(queue.SimpleQueue):
    """Receive queue of a filtered virtual bus: knows what its owner accepts. Unbounded
    (rx_queue_size is refused) and C-implemented: a put and a get cost ~0.1 us, a
    queue.Queue's ~1.2 us, at about 13 frames per lockstep step."""

    accept: Optional[frozenset] = None       # exact standard IDs, or None (see masks)
    masks: Optional[list] = None              # [(id, mask, extended)] for general filters
    on_put: Optional[Callable[[], None]] = None   # see VirtualBus.deliver_in_sender

    def accepts(self, arb_id: int, extended: bool = False) -> bool:
        if self.accept is not None:
            return not extended and arb_id in self.accept
        if self.masks is None:
            return True
        for fid, mask, ext in self.masks:
            if ext == extended and (arb_id & mask) == (fid & mask):
                return True
        return False


_routes_generation = [0]   # bumped when one of our buses joins, leaves or changes filters


def _bump_routes() -> None:
    _routes_generation[0] += 1


class VirtualBus(_PyCanVirtualBus):
    """python-can's in-process virtual bus with kernel-like filtering: a frame is
    delivered only to the buses whose filters accept it (python-can's own virtual
    bus copies every frame to every bus and filters on reception). Interoperates with
    plain python-can VirtualBus instances on the same channel."""

    def __init__(self, channel: Any = DEFAULT_VIRTUAL_CHANNEL, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        with can.interfaces.virtual.channels_lock:
            self.channel.remove(self.queue)
            self.queue = _Queue()
            self.channel.append(self.queue)
            _bump_routes()
        self._route_key = None
        self._routes: dict = {}
        self._apply_filters(self._filters)

    def shutdown(self) -> None:
        with can.interfaces.virtual.channels_lock:
            super().shutdown()
            _bump_routes()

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
        _bump_routes()

    def _route(self, arb_id: int):
        """(queues that accept a standard data frame `arb_id`, their in-sender handlers),
        or None when a plain python-can VirtualBus shares the channel (no caching then)."""
        queues, direct = [], []
        for q in self.channel:
            if q is self.queue and not self.receive_own_messages:
                continue
            if not isinstance(q, _Queue):
                return None
            if q.accepts(arb_id):
                queues.append(q)
                if q.on_put is not None:
                    direct.append(q.on_put)
        return tuple(queues), tuple(direct)

    def send_raw(self, arb_id: int, data: bytes) -> None:
        self._check_if_open()
        ts = time.time()
        # the hot path: who receives `arb_id`, cached until a bus joins, leaves or refilters
        key = (_routes_generation[0], len(self.channel))
        if key != self._route_key:
            self._routes, self._route_key = {}, key
        route = self._routes.get(arb_id)
        if route is None:
            route = self._route(arb_id)
            if route is not None:
                self._routes[arb_id] = route
        if route is not None:
            item = (arb_id, data, ts)
            for q in route[0]:
                q.put(item)
            for handler in route[1]:   # after every bus has the frame (see below)
                handler()
            return
        item = None
        direct = None
        for q in self.channel:
            if q is self.queue and not self.receive_own_messages:
                continue
            if isinstance(q, _Queue):
                if q.accepts(arb_id):
                    q.put((arb_id, data, ts))
                    if q.on_put is not None:
                        direct = (direct or []) + [q.on_put]
            else:
                if item is None:
                    item = can.Message(timestamp=ts, arbitration_id=arb_id, data=data,
                                       is_extended_id=False, channel=self.channel_id)
                q.put(item)
        if direct is not None:   # after every bus has the frame: no one sees an answer first
            for handler in direct:
                handler()

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        self._check_if_open()
        ts = msg.timestamp if self.preserve_timestamps else time.time()
        data = bytes(msg.data)
        direct = None
        for q in self.channel:
            if q is self.queue and not self.receive_own_messages:
                continue
            if isinstance(q, _Queue):
                if not q.accepts(msg.arbitration_id, msg.is_extended_id):
                    continue
                if not msg.is_extended_id and not msg.is_remote_frame and not msg.is_error_frame:
                    q.put((msg.arbitration_id, data, ts))
                    if q.on_put is not None:
                        direct = (direct or []) + [q.on_put]
                    continue
            copy = can.Message(timestamp=ts, arbitration_id=msg.arbitration_id, data=data,
                               is_extended_id=msg.is_extended_id,
                               is_remote_frame=msg.is_remote_frame,
                               is_error_frame=msg.is_error_frame, dlc=msg.dlc,
                               channel=self.channel_id, is_rx=q is not self.queue)
            q.put(copy)
            if isinstance(q, _Queue) and q.on_put is not None:
                direct = (direct or []) + [q.on_put]
        if direct is not None:
            for handler in direct:
                handler()

    def deliver_in_sender(self, handler: Optional[Callable[[], None]]) -> None:
        """After a frame is queued for this bus, call `handler()` in the sending thread
        (None: back to waking a receiver). In lockstep the stand-in plant consumes its
        frames this way: the controller's SYNC burst is answered before its send returns,
        and no thread has to wake and win the interpreter lock for it (two hand-overs
        per step, ~50 us each on this machine)."""
        self.queue.on_put = handler
        _bump_routes()

    def _get(self, timeout: Optional[float]):
        """Next accepted item (tuple or Message) or None on timeout."""
        q = self.queue
        while True:
            try:
                if timeout is None:
                    item = q.get()
                elif timeout <= 0:
                    if q.empty():     # the common end of a drain: no exception raised
                        return None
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
            return (ERROR_FRAME, item, item.timestamp)
        return (item.arbitration_id, bytes(item.data), item.timestamp)
