"""Bus specs, the filtered virtual bus and the ports."""
from __future__ import annotations

import can
import pytest

from can_bridge.wire import bus as canbus
from can_bridge.host import set_scheduling
from can_bridge.wire.ports import VirtualPort, make_port
from plants.errors import UserError


@pytest.mark.parametrize("text,interface,channel,kwargs", [
    ("virtual", "virtual", "hil-oc", {}),
    ("virtual:abc", "virtual", "abc", {}),
    ("socketcan:vcan0", "socketcan", "vcan0", {}),
    ("socketcan:can0,bitrate=1000000", "socketcan", "can0", {"bitrate": 1000000}),
    ("pcan:PCAN_USBBUS1,bitrate=1000000,fd=false", "pcan", "PCAN_USBBUS1",
     {"bitrate": 1000000, "fd": False}),
    ("kvaser:0", "kvaser", "0", {}),
    ("config", "config", None, {}),
    ("config:bench", "config", "bench", {}),
])
def test_parse_spec(text, interface, channel, kwargs):
    s = canbus.parse_spec(text)
    assert (s.interface, s.channel, s.kwargs) == (interface, channel, kwargs)


@pytest.mark.parametrize("text,match", [
    ("", "empty"),
    ("flux:0", "unknown python-can interface 'flux'"),
    ("socketcan", "needs a channel"),
    ("pcan:", "needs a channel"),
    ("socketcan:vcan0,bitrate", "is not key=value"),
    ("udp_multicast:239.0.0.1", "beyond loopback"),
])
def test_bad_specs_are_one_line_user_errors(text, match):
    with pytest.raises(UserError, match=match) as exc:
        canbus.parse_spec(text)
    assert "\n" not in str(exc.value)


def test_a_bus_that_does_not_open_is_a_user_error():
    with pytest.raises(UserError, match="cannot open") as exc:
        canbus.open_bus("socketcan:nosuchcan9")
    assert "\n" not in str(exc.value)


def test_config_spec_uses_python_cans_configuration(monkeypatch, virtual_bus):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", virtual_bus)
    b = canbus.open_bus("config")
    try:
        assert b.channel_info.endswith(virtual_bus)
    finally:
        b.shutdown()
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    with pytest.raises(UserError, match="beyond loopback"):
        canbus.open_bus("config")


def test_virtual_bus_delivers_only_what_filters_accept(virtual_bus):
    a = canbus.open_bus(virtual_bus)
    b = canbus.open_bus(virtual_bus, filters=[0x181, 0x080])
    plain = can.Bus(interface="virtual", channel=virtual_bus.split(":", 1)[1])  # python-can's own
    try:
        pa, pb = make_port(a), make_port(b)
        assert isinstance(pb, VirtualPort)
        for fid in (0x181, 0x182, 0x080):
            pa.send(fid, b"\x01\x02")
        assert [pb.recv(0.1)[0] for _ in range(2)] == [0x181, 0x080]
        assert pb.recv(0.0) is None
        assert b.queue.qsize() == 0            # 0x182 was never queued for b
        got = [plain.recv(0.1).arbitration_id for _ in range(3)]
        assert got == [0x181, 0x182, 0x080]     # an unfiltered peer sees everything
        plain.send(can.Message(arbitration_id=0x182, data=b"x", is_extended_id=False))
        plain.send(can.Message(arbitration_id=0x181, data=b"y", is_extended_id=False))
        assert pb.recv(0.1) == (0x181, b"y")   # filtered on reception from a plain peer
        m = b.recv(0.0)
        assert m is None
        pa.send(0x080, b"\x05")
        m = b.recv(0.1)                         # python-can API still works
        assert isinstance(m, can.Message) and m.arbitration_id == 0x080 and bytes(m.data) == b"\x05"
    finally:
        for x in (a, b, plain):
            x.shutdown()


def test_port_counts_and_frame_hook(virtual_bus):
    seen = []
    a = canbus.open_bus(virtual_bus)
    b = canbus.open_bus(virtual_bus)
    try:
        pa = make_port(a, on_frame=lambda m, d: seen.append((d, m.arbitration_id,
                                                                     bytes(m.data))))
        pb = make_port(b, on_frame=lambda m, d: seen.append((d, m.arbitration_id,
                                                                     bytes(m.data))))
        pa.send_many([(0x201, b"\x0f\x00\x00\x00"), (0x080, b"\x01")])
        assert pb.recv(0.1) == (0x201, b"\x0f\x00\x00\x00")
        assert pb.recv(0.1) == (0x080, b"\x01")
        assert (pa.tx, pb.rx) == (2, 2)
        assert seen == [("tx", 0x201, b"\x0f\x00\x00\x00"), ("tx", 0x080, b"\x01"),
                        ("rx", 0x201, b"\x0f\x00\x00\x00"), ("rx", 0x080, b"\x01")]
        pa.send(0x080, b"\x02")
        assert pb.drain() == 1
    finally:
        a.shutdown()
        b.shutdown()


def test_scheduling_policy_names():
    set_scheduling("default")
    with pytest.raises(UserError, match="scheduling policy 'rr': expected one of default, batch, fifo"):
        set_scheduling("rr")


def test_thread_scheduling_is_the_calling_threads_and_is_restored():
    import os
    import threading

    from can_bridge.host import thread_scheduling

    seen = {}

    def worker():
        restore = thread_scheduling("batch")
        seen["during"] = os.sched_getscheduler(0)
        seen["main"] = os.sched_getscheduler(threading.main_thread().native_id)
        restore()
        seen["after"] = os.sched_getscheduler(0)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == {"during": os.SCHED_BATCH, "main": os.SCHED_OTHER, "after": os.SCHED_OTHER}
