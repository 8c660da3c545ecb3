"""The stand-in devices against an independent CANopen master: the canopen library, every
node loaded from the shipped EDS files (CiA 306). Every object is read and compared with
what the EDS says; then the abort codes of CiA 301, the services of each NMT state, the
EMCY sequence with 0x1001/0x1003, PDO remapping with CiA 301's sequence, SYNC without a
counter, canopen's BaseNode402 taking a drive to Operation enabled in mode 10 through its
PDOs, and the controller refusing a drive whose mapping it cannot use.

Each check runs on the virtual bus (plant thread, default suite) and on vcan0 with the plant
as its own process (marker `vcan`). Absence of a frame is judged deterministically: the
plant sends each SYNC's burst in order (encoders, then drives 1, 2, 3), so drive 3's TPDO
closes a burst, and frames from one socket keep their order.
"""
from __future__ import annotations

import logging
import math
import struct
import threading
import time

import canopen
import pytest
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from can_bridge.device.plant_node import PlantNode
from can_bridge.master.cia402_master import DriveError
from can_bridge.master.controller_node import ControllerNode
from can_bridge.rig import PlantProcess, start_plant_process, stop_plant_process
from can_bridge.wire import codec, od
from can_bridge.wire.settings import PlantSettings
from plants.params import X0
from support import wait_for

PERIOD = 1e-3
RPDO_TIMEOUT = 50        # SYNCs without a setpoint before a drive faults (host hiccups: long)
# drive 3's TPDO closes every burst: the stand-in here answers encoders first (its option;
# the controller takes any order, test_answer_order.py), so this master needs no timing
MARKER = codec.DRIVE_TPDO_IDS[2]


def pack(fmt: str, *v) -> bytes:
    return struct.pack(fmt, *v)


class Master:
    """The canopen library as master of every node, each loaded from the shipped EDS."""

    def __init__(self, plant=None, **bus):
        self.bus, self.plant = bus, plant
        self.net = canopen.Network()
        self.net.connect(**bus)
        self.log: list[tuple[int, bytes]] = []   # PDO, EMCY, heartbeat frames in arrival order
        self._lock = threading.Lock()
        self.nodes = {}
        for kind, dev in od.DEVICES.items():
            for n in dev.nodes:
                node = self.net.add_node(n, str(od.eds_path(kind)))
                node.sdo.RESPONSE_TIMEOUT = 1.0
                self.nodes[n] = node
        for cob in codec.DRIVE_TPDO_IDS + codec.ENCODER_IDS + codec.EMCY_IDS + codec.HEARTBEAT_IDS:
            self.net.subscribe(cob, self._record)

    def _record(self, can_id, data, timestamp) -> None:
        with self._lock:
            self.log.append((can_id, bytes(data)))

    def mark(self) -> int:
        with self._lock:
            return len(self.log)

    def since(self, mark: int) -> list[tuple[int, bytes]]:
        with self._lock:
            return self.log[mark:]

    def ready(self, timeout: float) -> None:
        """Every SDO server answers (a plant process may still be starting)."""
        log = logging.getLogger("canopen.sdo.client")
        level, end = log.level, time.monotonic() + timeout
        log.setLevel(logging.CRITICAL)
        try:
            for n, node in self.nodes.items():
                node.sdo.RESPONSE_TIMEOUT = 0.2
                while True:
                    try:
                        node.sdo.upload(od.DEVICE_TYPE, 0)
                        break
                    except (SdoCommunicationError, SdoAbortedError):
                        assert time.monotonic() < end, f"node 0x{n:02X} does not answer SDO"
                node.sdo.RESPONSE_TIMEOUT = 1.0
        finally:
            log.setLevel(level)

    def burst(self, count=None) -> list[tuple[int, bytes]]:
        """Send one SYNC (DLC 0 if `count` is None) and return the frames of its burst
        (drive 3 must be operational: its TPDO closes the burst)."""
        m0 = self.mark()
        n0 = sum(1 for c, _ in self.since(0) if c == MARKER)
        self.net.sync.transmit(count)
        assert wait_for(lambda: sum(1 for c, _ in self.since(0) if c == MARKER) > n0), \
            "no burst closed by drive 3's TPDO"
        return self.since(m0)

    def nmt(self, node: int, state: str) -> None:
        """An NMT command, taken by the plant when this returns: its service path handles
        frames in order, so an SDO answer after it means the command was handled (the hot
        path, where SYNC goes, is another socket)."""
        self.nodes[node].nmt.state = state
        self.nodes[codec.BENCH_NODE].sdo.upload(od.DEVICE_TYPE, 0)

    def reset(self, node: int, what: str = "RESET") -> None:
        """NMT reset node (or "RESET COMMUNICATION"): its boot-up message comes back."""
        mark = self.mark()
        self.nmt(node, what)
        assert wait_for(lambda: (codec.HEARTBEAT_BASE + node, b"\x00") in self.since(mark)), \
            f"node 0x{node:02X}: no boot-up message after {what}"

    def close(self) -> None:
        self.net.disconnect()


def abort_code(fn) -> int | None:
    try:
        fn()
    except SdoAbortedError as exc:
        return exc.code
    return None


def variables(obj_dict):
    for index in obj_dict:
        obj = obj_dict[index]
        if isinstance(obj, ODVariable):
            yield obj
        else:
            yield from (obj[s] for s in obj)


@pytest.fixture
def virtual(virtual_bus):
    plant = PlantNode(virtual_bus, x0=X0, period=PERIOD, rpdo_timeout=RPDO_TIMEOUT,
                      answer_order="encoders-first").start()
    m = Master(plant, interface="virtual", channel=virtual_bus.split(":", 1)[1])
    try:
        m.ready(5.0)
        yield m
    finally:
        m.close()
        plant.close()


@pytest.fixture
def vcan(vcan_channel):
    proc = start_plant_process(PlantProcess(bus=f"socketcan:{vcan_channel}", period=PERIOD,
                                            x0=tuple(X0), rpdo_timeout=RPDO_TIMEOUT,
                                            plant=PlantSettings(answer_order="encoders-first")))
    m = None
    try:
        m = Master(interface="socketcan", channel=vcan_channel)
        m.ready(60.0)
        yield m
        assert proc.poll() is None, "the plant process died"
    finally:
        if m is not None:
            m.close()
        stop_plant_process(proc)


# ---- the EDS files -----------------------------------------------------------------------------

def test_shipped_eds_files_are_generated_from_od():
    assert od.stale_eds() == [], "run python -m can_bridge.wire.od"
    assert od.main(["--check"]) == 0


def test_eds_files_load_in_canopen_as_the_stand_in_dictionaries():
    """canopen's own EDS parser and the stand-in's dictionary agree object by object."""
    for kind, dev in od.DEVICES.items():
        for n in dev.nodes:
            eds = canopen.import_od(str(od.eds_path(kind)), n)
            mine = od.build(dev.entries, od.HEARTBEAT_MS, n)
            a = {(v.index, v.subindex): v for v in variables(eds)}
            b = {(v.index, v.subindex): v for v in variables(mine)}
            assert a.keys() == b.keys(), kind
            for key, v in a.items():
                w = b[key]
                assert (v.name, v.data_type, v.access_type, v.default, v.pdo_mappable) == \
                       (w.name, w.data_type, w.access_type, w.default, w.pdo_mappable), (kind, key)
            info = eds.device_information
            assert (info.nr_of_RXPDO, info.nr_of_TXPDO) == (dev.rx_pdos, dev.tx_pdos)
            assert info.product_number == eds[od.IDENTITY][2].default
    drive = canopen.import_od(str(od.eds_path("drive")), 1)
    for index in (0x1000, 0x1001, 0x1003, 0x1005, 0x1006, 0x1008, 0x1009, 0x100A, 0x1016,
                  0x1017, 0x1018, 0x1019, 0x1400, 0x1600, 0x1800, 0x1A00, 0x6007, 0x605A,
                  0x6064, 0x606C, 0x6502):
        assert index in drive, hex(index)


# ---- the checks, for both buses ----------------------------------------------------------------

def expected_value(kind: str, node: int, var):
    """What the object reads on a freshly started plant: the EDS default, except what is
    live (position from x0, the bench's x0 and period, an empty error history)."""
    key = (kind, var.index)
    if key == ("drive", od.ERROR_HISTORY) and var.subindex > 0:
        return ("abort", od.ABORT_NO_DATA)
    if key == ("drive", od.POSITION_ACTUAL):
        return math.floor(X0[node - 1] / codec.COUNT + 0.5)
    if key == ("drive", od.VELOCITY_ACTUAL):
        return math.floor(X0[2 + node] / codec.COUNT + 0.5)
    if key == ("bench", od.BENCH_X0):
        return pack("<6d", *X0)
    if key == ("bench", od.BENCH_PERIOD):
        return PERIOD
    return var.default


def check_every_object(m: Master) -> int:
    count = 0
    for kind, dev in od.DEVICES.items():
        for n in dev.nodes:
            node = m.nodes[n]
            for var in variables(node.object_dictionary):
                assert var.readable
                sdo = node.sdo[var.index]
                sdo = sdo if isinstance(var.parent, canopen.ObjectDictionary) else sdo[var.subindex]
                try:
                    got = sdo.raw
                except SdoAbortedError as exc:
                    got = ("abort", exc.code)
                assert got == expected_value(kind, n, var), \
                    f"node 0x{n:02X} 0x{var.index:04X}:{var.subindex} {var.name}"
                count += 1
    return count


ABORTS = [   # node, index, sub, data to write (None: read), CiA 301 abort code
    (1, od.STATUSWORD, 1, None, od.ABORT_NO_SUBINDEX),
    (1, od.CONSUMER_HEARTBEAT, 2, None, od.ABORT_NO_SUBINDEX),
    (1, od.IDENTITY, 5, None, od.ABORT_NO_SUBINDEX),
    (1, od.TPDO1_MAPPING, 3, None, od.ABORT_NO_SUBINDEX),
    (1, 0x7000, 0, None, od.ABORT_NO_OBJECT),
    (0x11, od.STATUSWORD, 0, None, od.ABORT_NO_OBJECT),
    (0x20, od.ERROR_HISTORY, 0, None, od.ABORT_NO_OBJECT),
    (1, od.STATUSWORD, 0, pack("<H", 0), od.ABORT_READ_ONLY),
    (1, od.STATUSWORD, 1, pack("<H", 0), od.ABORT_NO_SUBINDEX),
    (1, od.DEVICE_NAME, 0, b"renamed by the master", od.ABORT_READ_ONLY),
    (1, od.IDENTITY, 1, pack("<I", 0xFB), od.ABORT_READ_ONLY),
    (1, od.ERROR_HISTORY, 1, pack("<I", 0), od.ABORT_READ_ONLY),
    (1, od.SYNC_OVERFLOW, 0, pack("<B", 0), od.ABORT_READ_ONLY),
    (0x11, od.TPDO1_MAPPING, 0, pack("<B", 0), od.ABORT_READ_ONLY),
    (1, od.MODES_OF_OPERATION, 0, pack("<b", 3), od.ABORT_VALUE_RANGE),
    (1, od.ABORT_CONNECTION_OPTION, 0, pack("<h", 2), od.ABORT_VALUE_RANGE),
    (1, od.QUICK_STOP_OPTION, 0, pack("<h", 6), od.ABORT_VALUE_RANGE),
    (1, od.SYNC_COB_ID, 0, pack("<I", 0x40000080), od.ABORT_VALUE_RANGE),
    (0x12, od.SYNC_COB_ID, 0, pack("<I", 0x81), od.ABORT_VALUE_RANGE),
    (1, od.ERROR_HISTORY, 0, pack("<B", 1), od.ABORT_VALUE_RANGE),
    (1, od.CONTROLWORD, 0, b"\x06", od.ABORT_LENGTH),
    (0x20, od.BENCH_X0, 0, bytes(8), od.ABORT_LENGTH),
]


def check_aborts(m: Master) -> None:
    for n, index, sub, data, code in ABORTS:
        sdo = m.nodes[n].sdo
        fn = (lambda: sdo.upload(index, sub)) if data is None else (lambda: sdo.download(index, sub, data))
        got = abort_code(fn)
        assert got == code, f"node 0x{n:02X} 0x{index:04X}:{sub}: abort {got and hex(got)}, expected 0x{code:08X}"
    # the same objects with what they accept
    sdo = m.nodes[1].sdo
    for index, data in ((od.ABORT_CONNECTION_OPTION, pack("<h", 1)), (od.QUICK_STOP_OPTION, pack("<h", 2)),
                        (od.SYNC_COB_ID, pack("<I", 0x80)), (od.MODES_OF_OPERATION, pack("<b", 10))):
        sdo.download(index, 0, data)
        assert sdo.upload(index, 0) == data
    # block transfers: not supported, said so (canopen's client speaks them)
    for n, index in ((1, od.DEVICE_NAME), (0x11, od.IDENTITY), (0x20, od.BENCH_X0)):
        def block_read():
            with m.nodes[n].sdo.open(index, 1 if index == od.IDENTITY else 0, "rb",
                                     block_transfer=True) as f:
                f.read()
        assert abort_code(block_read) == od.ABORT_COMMAND

    def block_write():
        with m.nodes[0x20].sdo.open(od.BENCH_X0, 0, "wb", size=48, block_transfer=True) as f:
            f.write(pack("<6d", *X0))
    assert abort_code(block_write) == od.ABORT_COMMAND
    # the server still answers normally afterwards
    assert m.nodes[1].sdo[od.DEVICE_TYPE].raw == od.DEVICE_TYPE_DRIVE


def check_remap(m: Master) -> None:
    node, sdo = m.nodes[2], m.nodes[2].sdo
    node.tpdo.read()
    node.rpdo.read()
    t, r = node.tpdo[1], node.rpdo[1]
    assert [(v.index, v.length) for v in t] == [(od.STATUSWORD, 16), (od.TORQUE_ACTUAL, 16)]
    assert [(v.index, v.length) for v in r] == [(od.CONTROLWORD, 16), (od.TARGET_TORQUE, 16)]
    assert (t.cob_id, t.enabled, t.rtr_allowed, t.trans_type) == (0x182, True, False, 1)
    assert (r.cob_id, r.enabled, r.trans_type) == (0x202, True, 1)
    t.save()                      # canopen's disable-remap-enable sequence, same layout
    r.save()
    assert sdo[od.TPDO1_COMMUNICATION][1].raw == od.PDO_NO_RTR | 0x182
    # a layout the stand-in cannot honour: refused at the entry
    t.clear()
    t.add_variable(od.STATUSWORD)
    t.add_variable(od.POSITION_ACTUAL)
    assert abort_code(t.save) == od.ABORT_NOT_MAPPABLE
    # what the sequence left: the PDO disabled, its mapping empty
    assert sdo[od.TPDO1_COMMUNICATION][1].raw == od.PDO_INVALID | od.PDO_NO_RTR | 0x182
    assert sdo[od.TPDO1_MAPPING][0].raw == 0
    steps = [   # (index, sub, value, abort code or None), in this order
        (od.TPDO1_MAPPING, 2, od.mapping(0x7000, 0, 16), od.ABORT_NO_OBJECT),
        (od.TPDO1_MAPPING, 2, od.mapping(od.STATUSWORD, 1, 16), od.ABORT_NO_SUBINDEX),
        (od.TPDO1_MAPPING, 2, od.mapping(od.TORQUE_ACTUAL, 0, 8), od.ABORT_NOT_MAPPABLE),
        (od.TPDO1_MAPPING, 3, od.mapping(od.TORQUE_ACTUAL, 0, 16), od.ABORT_NO_SUBINDEX),
        (od.TPDO1_MAPPING, 0, 3, od.ABORT_MAP_LENGTH),
        (od.TPDO1_MAPPING, 0, 1, od.ABORT_INCOMPATIBLE),
        (od.TPDO1_COMMUNICATION, 1, od.PDO_NO_RTR | 0x182, od.ABORT_INCOMPATIBLE),  # empty
        (od.TPDO1_MAPPING, 2, od.mapping(od.TORQUE_ACTUAL, 0, 16), None),
        (od.TPDO1_MAPPING, 0, 2, None),
        (od.TPDO1_MAPPING, 1, od.mapping(od.STATUSWORD, 0, 16), od.ABORT_UNSUPPORTED),  # sub 0 != 0
        (od.TPDO1_COMMUNICATION, 1, od.PDO_INVALID | od.PDO_NO_RTR | 0x190, od.ABORT_VALUE_RANGE),
        (od.TPDO1_COMMUNICATION, 1, od.PDO_INVALID | od.PDO_EXTENDED | od.PDO_NO_RTR | 0x182,
         od.ABORT_VALUE_RANGE),
        (od.TPDO1_COMMUNICATION, 1, od.PDO_INVALID | 0x182, od.ABORT_VALUE_RANGE),    # RTR
        (od.TPDO1_COMMUNICATION, 2, 2, od.ABORT_VALUE_RANGE),      # every 2nd SYNC
        (od.TPDO1_COMMUNICATION, 2, 0xFF, od.ABORT_VALUE_RANGE),   # event-driven
        (od.TPDO1_COMMUNICATION, 1, od.PDO_NO_RTR | 0x182, None),  # re-enabled
        (od.TPDO1_MAPPING, 0, 0, od.ABORT_UNSUPPORTED),            # while valid
        (od.TPDO1_MAPPING, 1, od.mapping(od.STATUSWORD, 0, 16), od.ABORT_UNSUPPORTED),
        (od.RPDO1_COMMUNICATION, 2, 0xFF, od.ABORT_VALUE_RANGE),
        (od.RPDO1_COMMUNICATION, 2, 0, None),                      # synchronous, acyclic
        (od.RPDO1_COMMUNICATION, 2, 1, None),
        (od.RPDO1_COMMUNICATION, 1, od.PDO_INVALID | 0x203, od.ABORT_VALUE_RANGE),
    ]
    for index, sub, value, code in steps:
        fmt = "<B" if sub == 0 or (sub == 2 and index in (od.RPDO1_COMMUNICATION,
                                                          od.TPDO1_COMMUNICATION)) else "<I"
        got = abort_code(lambda: sdo.download(index, sub, pack(fmt, value)))
        assert got == code, f"0x{index:04X}:{sub} = 0x{value:X}: abort {got and hex(got)}"
    node.tpdo.read()
    assert [v.index for v in node.tpdo[1]] == [od.STATUSWORD, od.TORQUE_ACTUAL]
    # no remapping in Operational
    m.nmt(2, "OPERATIONAL")
    assert abort_code(lambda: sdo.download(od.TPDO1_COMMUNICATION, 1, pack(
        "<I", od.PDO_INVALID | od.PDO_NO_RTR | 0x182))) == od.ABORT_DEVICE_STATE
    assert abort_code(lambda: sdo.download(od.RPDO1_MAPPING, 0, b"\x00")) == od.ABORT_DEVICE_STATE
    # a disabled PDO is neither sent nor heard
    m.nmt(2, "PRE-OPERATIONAL")
    sdo.download(od.TPDO1_COMMUNICATION, 1, pack("<I", od.PDO_INVALID | od.PDO_NO_RTR | 0x182))
    sdo.download(od.RPDO1_COMMUNICATION, 1, pack("<I", od.PDO_INVALID | 0x202))
    for n in codec.DRIVE_NODES:
        m.nmt(n, "OPERATIONAL")
    for fid in codec.DRIVE_RPDO_IDS:      # shutdown, to all three; the SYNC follows them
        m.net.send_message(fid, codec.encode_rpdo(0x0006, 0))
    ids = [c for c, _ in m.burst()]
    assert codec.DRIVE_TPDO_IDS[0] in ids and codec.DRIVE_TPDO_IDS[1] not in ids
    assert m.nodes[1].sdo[od.STATUSWORD].raw & 0x6F == 0x21       # heard: Ready to switch on
    assert sdo[od.STATUSWORD].raw == 0x0240                        # not heard
    # reset communication restores the predefined PDOs
    m.reset(2, "RESET COMMUNICATION")
    assert sdo[od.TPDO1_COMMUNICATION][1].raw == od.PDO_NO_RTR | 0x182
    assert sdo[od.RPDO1_COMMUNICATION][1].raw == 0x202


def heartbeat_state(node, want: str, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if node.nmt.wait_for_heartbeat(1.0) == want:
            return True
    return False


def check_nmt_services(m: Master) -> None:
    """SDO, PDO, EMCY, heartbeat in pre-operational, operational and stopped, for a drive
    (1) and an encoder (0x11); drive 3 operational as the burst's end marker."""
    for n in (1, 0x11, 3):
        m.nodes[n].sdo.download(od.PRODUCER_HEARTBEAT, 0, pack("<H", 20))   # faster states
    m.nmt(3, "OPERATIONAL")
    counter = 10
    for state in ("PRE-OPERATIONAL", "OPERATIONAL", "STOPPED", "PRE-OPERATIONAL"):
        for n in (1, 0x11):
            m.nmt(n, state)
            assert heartbeat_state(m.nodes[n], state), f"node 0x{n:02X}: heartbeat in {state}"
        counter += 1
        frames = m.burst(counter)
        ids = [c for c, _ in frames]
        operational = state == "OPERATIONAL"
        assert (codec.DRIVE_TPDO_IDS[0] in ids) == operational, state
        assert (codec.ENCODER_IDS[0] in ids) == operational, state
        assert all(d[3] == counter for c, d in frames if c in codec.ENCODER_IDS)
        for n in (1, 0x11):
            sdo = m.nodes[n].sdo
            if state == "STOPPED":
                sdo.RESPONSE_TIMEOUT = 0.3
                with pytest.raises(SdoCommunicationError):
                    sdo.upload(od.DEVICE_TYPE, 0)        # no answer at all
                sdo.RESPONSE_TIMEOUT = 1.0
            else:
                assert struct.unpack("<I", sdo.upload(od.DEVICE_TYPE, 0))[0] in (
                    od.DEVICE_TYPE_DRIVE, od.DEVICE_TYPE_ENCODER)
        if state == "STOPPED" and m.plant is not None:
            # EMCY: none in Stopped, but the error is kept; drive 2 (pre-op) sends its own
            # afterwards on the same socket, so drive 1's would have come first
            mark = m.mark()
            m.plant.inject_fault(1)
            m.plant.inject_fault(2)
            assert wait_for(lambda: any(c == codec.EMCY_BASE + 2 for c, _ in m.since(mark)))
            assert not any(c == codec.EMCY_BASE + 1 for c, _ in m.since(mark))
    if m.plant is not None:
        sdo = m.nodes[1].sdo
        assert sdo[od.ERROR_HISTORY][0].raw == 1
        assert sdo[od.ERROR_HISTORY][1].raw == codec.EMCY_INJECTED
        assert sdo[od.ERROR_REGISTER].raw == od.error_register(codec.EMCY_INJECTED)
    # reset node: boot-up, then pre-operational with the power-on values
    m.reset(1)
    assert heartbeat_state(m.nodes[1], "PRE-OPERATIONAL")
    assert m.nodes[1].sdo[od.STATUSWORD].raw == 0x0240
    assert m.nodes[1].sdo[od.ERROR_HISTORY][0].raw == 0


def emcy(node, code: int):
    """The node's EMCY with `code` (canopen's consumer log), waited for."""
    wait_for(lambda: any(e.code == code for e in node.emcy.log))
    return next((e for e in node.emcy.log if e.code == code), None)


def enable(m: Master, n: int) -> None:
    """The CiA 402 walk over SDO, drive `n` operational."""
    sdo = m.nodes[n].sdo
    sdo[od.MODES_OF_OPERATION].raw = 10
    m.nmt(n, "OPERATIONAL")
    for cw in (0x06, 0x07, 0x0F):
        sdo[od.CONTROLWORD].raw = cw
    assert sdo[od.STATUSWORD].raw & 0x6F == 0x27


def check_emcy_sequence(m: Master) -> None:
    node, sdo = m.nodes[1], m.nodes[1].sdo
    for n in codec.DRIVE_NODES[1:]:
        m.nmt(n, "OPERATIONAL")              # drive 3 closes the bursts
    enable(m, 1)
    node.rpdo.read()
    rpdo = node.rpdo[1]
    rpdo[od.CONTROLWORD].raw = 0x0F
    rpdo[od.TARGET_TORQUE].raw = 0
    rpdo.transmit()                          # one setpoint arms the RPDO watchdog ...
    for _ in range(RPDO_TIMEOUT + 1):        # ... then SYNCs without one
        m.burst()
    err = emcy(node, codec.EMCY_RPDO_TIMEOUT)
    assert err is not None and err.register == od.error_register(codec.EMCY_RPDO_TIMEOUT) == 0x11
    assert sdo[od.ERROR_REGISTER].raw == 0x11
    assert sdo[od.ERROR_CODE].raw == codec.EMCY_RPDO_TIMEOUT
    assert (sdo[od.ERROR_HISTORY][0].raw, sdo[od.ERROR_HISTORY][1].raw) == (1, codec.EMCY_RPDO_TIMEOUT)
    assert sdo[od.STATUSWORD].raw & 0x4F == 0x08
    assert [e.code for e in node.emcy.active] == [codec.EMCY_RPDO_TIMEOUT]
    # fault reset: EMCY 0x0000 (error reset), 0x1001 clear, the history kept
    sdo[od.CONTROLWORD].raw = 0x00
    sdo[od.CONTROLWORD].raw = 0x80
    reset = emcy(node, 0x0000)
    assert reset is not None and reset.register == 0
    assert node.emcy.active == []
    assert sdo[od.ERROR_REGISTER].raw == 0
    assert sdo[od.ERROR_CODE].raw == 0
    assert sdo[od.ERROR_HISTORY][0].raw == 1
    # a second fault, SYNC loss (0x1006 = 1 ms, no SYNC for 8 cycles): newest at sub 1
    sdo[od.COMMUNICATION_CYCLE].raw = 1000
    enable(m, 1)
    m.burst()                                # the first SYNC since enabling arms it
    err = emcy(node, codec.EMCY_SYNC_TIMEOUT)
    assert err is not None and err.register == 0x11
    assert [sdo[od.ERROR_HISTORY][k].raw for k in range(3)] == [
        2, codec.EMCY_SYNC_TIMEOUT, codec.EMCY_RPDO_TIMEOUT]
    assert abort_code(lambda: sdo[od.ERROR_HISTORY][3].raw) == od.ABORT_NO_DATA
    # writing 0 to sub 0 clears the history (and nothing else)
    sdo[od.ERROR_HISTORY][0].raw = 0
    assert sdo[od.ERROR_HISTORY][0].raw == 0
    assert abort_code(lambda: sdo[od.ERROR_HISTORY][1].raw) == od.ABORT_NO_DATA
    assert sdo[od.ERROR_REGISTER].raw == 0x11     # still in Fault
    codes = [e.code for e in node.emcy.log]
    assert codes == [codec.EMCY_RPDO_TIMEOUT, 0, codec.EMCY_SYNC_TIMEOUT]


def check_sync_without_counter(m: Master) -> None:
    for n in codec.ALL_NODES:
        m.nmt(n, "OPERATIONAL")
    enc = m.nodes[0x11]
    enc.tpdo.read()                          # the encoder's mapping, from the device
    assert [(v.index, v.length) for v in enc.tpdo[1]] == [(od.ENCODER_WORD, 24), (od.ENCODER_COUNTER, 8)]
    # counters 7, then three SYNCs without one, then 240 and one without: wraps to 1
    for count, want in ((7, 7), (None, 8), (None, 9), (None, 10), (240, 240), (None, 1)):
        frames = m.burst(count)
        ids = [c for c, _ in frames]
        assert all(fid in ids for fid in codec.DRIVE_TPDO_IDS), "a SYNC went unanswered"
        got = [d[3] for c, d in frames if c in codec.ENCODER_IDS]
        assert got == [want] * 3, (count, got)
    assert wait_for(lambda: enc.tpdo[1][od.ENCODER_COUNTER].raw == 1)
    # the encoder's angle agrees with drive 1's position actual (same joint, same x)
    word = enc.tpdo[1][od.ENCODER_WORD].raw
    assert word == m.nodes[0x11].sdo[od.ENCODER_WORD].raw
    assert (word >> 6) & 0xFFF == m.nodes[1].sdo[od.POSITION_ACTUAL].raw % codec.COUNTS_PER_REV


def check_base_node_402(m: Master, torque: int = 500) -> canopen.BaseNode402:
    """canopen's CiA 402 node, loaded with the shipped EDS, on its own bus endpoint: its
    PDOs read from the drive, Operation enabled in mode 10, a torque through RPDO1."""
    net = canopen.Network()
    net.connect(**m.bus)
    node = canopen.BaseNode402(1, str(od.eds_path("drive")))
    for name in ("TIMEOUT_RESET_FAULT", "TIMEOUT_SWITCH_OP_MODE", "TIMEOUT_SWITCH_STATE_FINAL",
                 "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO"):
        setattr(node, name, 5.0)     # about the protocol, not the host's punctuality
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    try:
        node.nmt.state = "PRE-OPERATIONAL"
        node.setup_402_state_machine()           # tpdo.read(), rpdo.read() over SDO
        assert [v.index for v in node.tpdo[1]] == [od.STATUSWORD, od.TORQUE_ACTUAL]
        assert [v.index for v in node.rpdo[1]] == [od.CONTROLWORD, od.TARGET_TORQUE]
        node.nmt.state = "OPERATIONAL"
        net.sync.start(0.01)                     # SYNC without a counter
        node.rpdo[1].start(0.005)
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        node.rpdo[1][od.TARGET_TORQUE].raw = torque
        assert wait_for(lambda: node.tpdo_values.get(od.TORQUE_ACTUAL) == torque)
        assert node.statusword & 0x1000          # following the command value (mode 10)
        if m.plant is not None:
            assert wait_for(lambda: m.plant.applied_torque[0] == pytest.approx(torque * codec.TORQUE_UNIT))
        node.rpdo[1][od.TARGET_TORQUE].raw = 0
        assert wait_for(lambda: node.tpdo_values.get(od.TORQUE_ACTUAL) == 0)
        node.state = "SWITCH ON DISABLED"
        assert node.state == "SWITCH ON DISABLED"
        return node
    finally:
        node.rpdo[1].stop()
        net.sync.stop()
        net.disconnect()


# ---- virtual bus (default suite) ---------------------------------------------------------------

def test_every_object_reads_as_its_eds_says(virtual):
    assert check_every_object(virtual) > 90


def test_abort_codes(virtual):
    check_aborts(virtual)


def test_pdo_remapping_with_the_standard_sequence(virtual):
    check_remap(virtual)


def test_services_in_each_nmt_state(virtual):
    check_nmt_services(virtual)


def test_emcy_sequence_and_error_history(virtual):
    check_emcy_sequence(virtual)


def test_sync_with_and_without_a_counter(virtual):
    check_sync_without_counter(virtual)


def test_base_node_402_enables_a_drive_and_commands_torque(virtual):
    check_base_node_402(virtual)
    assert all(d.sm.state.name == "SWITCH_ON_DISABLED" for d in virtual.plant.drives)


def test_the_controller_reads_identity_and_refuses_a_drive_it_cannot_use(virtual, virtual_bus):
    m = virtual
    # a drive left with its TPDO1 disabled
    m.nodes[2].sdo.download(od.TPDO1_COMMUNICATION, 1, pack("<I", od.PDO_INVALID | od.PDO_NO_RTR | 0x182))
    with ControllerNode(virtual_bus) as ctl:
        with pytest.raises(DriveError, match=r"^drive 2: TPDO1 COB-ID 0x1800:1 = 0xC0000182 is not "
                                             r"valid \(bit 31\)"):
            ctl.connect(timeout=2.0)
    m.reset(2, "RESET COMMUNICATION")
    # a drive mapped for another master (the stand-in refuses such a mapping over SDO, so it
    # is put in place the way a mis-configured real drive would have it)
    m.plant.drives[0].tpdo.entries[1] = od.mapping(od.POSITION_ACTUAL, 0, 32)
    with ControllerNode(virtual_bus) as ctl:
        with pytest.raises(DriveError, match=r"^drive 1: TPDO1 mapping 0x1A00 = 0x6041:00 \(16 bits\) "
                                             r"\+ 0x6064:00 \(32 bits\), expected 0x6041:00"):
            ctl.connect(timeout=2.0)
    m.plant.drives[0].tpdo.entries[1] = od.TPDO1_LAYOUT[1]
    m.plant.drives[2].rpdo.type = 250         # reserved
    with ControllerNode(virtual_bus) as ctl:
        with pytest.raises(DriveError, match=r"^drive 3: RPDO1 transmission type 0x1400:2 = 250"):
            ctl.connect(timeout=2.0)
    m.plant.drives[2].rpdo.type = 1
    with ControllerNode(virtual_bus) as ctl:
        ctl.connect(timeout=2.0)
        for n in codec.DRIVE_NODES:
            ident = canopen.import_od(str(od.eds_path("drive")), n)[od.IDENTITY]
            assert tuple(ctl.identity[n]) == tuple(ident[k].default for k in range(1, 5))


# ---- vcan0, the plant as its own process --------------------------------------------------------

@pytest.mark.vcan
def test_vcan_every_object_reads_as_its_eds_says(vcan):
    assert check_every_object(vcan) > 90


@pytest.mark.vcan
def test_vcan_abort_codes(vcan):
    check_aborts(vcan)


@pytest.mark.vcan
def test_vcan_pdo_remapping_with_the_standard_sequence(vcan):
    check_remap(vcan)


@pytest.mark.vcan
def test_vcan_services_in_each_nmt_state(vcan):
    check_nmt_services(vcan)


@pytest.mark.vcan
def test_vcan_emcy_sequence_and_error_history(vcan):
    check_emcy_sequence(vcan)


@pytest.mark.vcan
def test_vcan_sync_with_and_without_a_counter(vcan):
    check_sync_without_counter(vcan)


@pytest.mark.vcan
def test_vcan_base_node_402_enables_a_drive_and_commands_torque(vcan):
    check_base_node_402(vcan)
