"""What every CANopen node of the arm bus has: two endpoints on one bus, and a frame tap.

- the hot path: a `Port` on its own bus endpoint, filtered to the PDO identifiers the node
  consumes (kernel filters on SocketCAN), polled by the node's own loop;
- the service path: a canopen `Network` on a second endpoint, filtered to NMT, SDO,
  EMCY and heartbeats, with canopen's notifier thread;
- the tap: `on_frame(msg, direction)` sees every frame of both paths ("rx" through a
  `can.Listener` on the service network and the port's receive, "tx" on every send).
"""
from __future__ import annotations

import time
from typing import Iterable, Optional

import can

from can_bridge.wire import bus as canbus
from can_bridge.wire.bus import FrameHook
from can_bridge.wire.ports import make_port


class FrameTap(can.Listener):
    """Forwards frames received on the service path to the node's current hook. A frame of
    the node's own (`own_ids`: sent by the kernel's broadcast manager, seen through the
    bus's loopback) is reported as "tx". Frames keep their receive time where it is on
    time.time()'s clock (SocketCAN, the virtual bus), else they are stamped here."""

    def __init__(self, node: "CanNode") -> None:
        self.node = node
        self.restamp = not (node.spec.is_socketcan or node.spec.is_virtual)

    def on_message_received(self, msg: can.Message) -> None:
        hook = self.node.on_frame
        if hook is not None:
            if self.restamp or not msg.timestamp:
                msg.timestamp = time.time()
            hook(msg, "tx" if msg.arbitration_id in self.node.own_ids else "rx")


def tap_sends(bus: can.BusABC, node: "CanNode") -> None:
    """Report every frame sent on `bus` (canopen's service traffic) to the node's hook."""
    send = bus.send

    def tapped(msg, timeout=None):
        t = time.time()     # before it leaves: before its answer's receive time
        send(msg, timeout)
        hook = node.on_frame
        if hook is not None:
            hook(can.Message(timestamp=t, arbitration_id=msg.arbitration_id,
                             data=bytes(msg.data), is_extended_id=msg.is_extended_id,
                             is_remote_frame=msg.is_remote_frame, is_rx=False), "tx")

    bus.send = tapped


class CanNode:
    """Base of the plant's and the controller's ends. Subclasses fill `_setup_canopen`
    (create their canopen nodes on `self.network`, then connect it)."""

    def __init__(self, spec: str | canbus.BusSpec, hot_ids: Iterable[int], svc_ids: Iterable[int],
                 on_frame: Optional[FrameHook] = None, rcvbuf: Optional[int] = None,
                 own_ids: Iterable[int] = ()) -> None:
        import canopen

        self.spec = canbus.parse_spec(spec) if isinstance(spec, str) else spec
        self._on_frame = on_frame
        self.own_ids = frozenset(own_ids)
        self._closed = True
        self.hot_ids, self.svc_ids = tuple(hot_ids), tuple(svc_ids)
        self._hot_bus = canbus.open_bus(self.spec, hot_ids, rcvbuf=rcvbuf)
        try:
            self.port = make_port(self._hot_bus, on_frame)
            self.port.own_ids = self.own_ids
            self._svc_bus = canbus.open_bus(self.spec, svc_ids)
            tap_sends(self._svc_bus, self)
            self.network = canopen.Network(self._svc_bus)
            self.network.NOTIFIER_CYCLE = 0.1   # service-thread poll: bounds the shutdown time
            self.network.listeners.append(FrameTap(self))
            self._setup_canopen()
        except BaseException:
            self._hot_bus.shutdown()
            raise
        self._closed = False

    def _setup_canopen(self) -> None:
        raise NotImplementedError

    @property
    def on_frame(self) -> Optional[FrameHook]:
        return self._on_frame

    @on_frame.setter
    def on_frame(self, hook: Optional[FrameHook]) -> None:
        self._on_frame = hook
        self.port.on_frame = hook

    def refilter(self, hot_ids: Iterable[int], svc_ids: Iterable[int]) -> None:
        """Move identifiers between the two paths (a run takes the service path's periodic
        frames onto the hot path: its thread then does not wake for them)."""
        self._hot_bus.set_filters(canbus.exact_filters(hot_ids))
        self._svc_bus.set_filters(canbus.exact_filters(svc_ids))

    def _close_buses(self) -> None:
        try:
            self.network.disconnect()
        except Exception:
            pass
        self._hot_bus.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError
