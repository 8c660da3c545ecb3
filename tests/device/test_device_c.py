"""The C stand-in (can_bridge/device/fmu/device.c) against the Python one (PlantNode), frame
for frame and state bit for bit.

Both get the same input frames at the same times: power-on, SDO reads of identity and
conformance (expedited and segmented, aborts), a PDO remap, the bench services (x0 by
segmented download, truth stream, setpoint timing, reset), the enable walk, NMT start, a
run of SYNC + RPDO1 with varying torques (saturation at 0x6072), missed setpoints up to the
RPDO timeout, an injected fault, a quick stop, fault resets, a heartbeat-consumer and a
SYNC timeout, NMT stop / pre-operational / reset node / reset communication, and time for
heartbeats. After every input every frame either sends (id, data) must match, and the
true state and torque of the last SYNC must match bit for bit.

The Python side runs without its threads, on a test clock: its hot path is called directly
(`_handle`), its service path through canopen's `Network.notify`, its watchdogs when their
deadline comes (`_watchdog`), and canopen's heartbeat task (python-can's cyclic sender)
is replaced by one on the same clock that, like python-can's, sends at once when started.
"""
from __future__ import annotations

import ctypes
import math
import shutil
import struct
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import canopen.network
import numpy as np
import pytest

from can_bridge.device import plant_node
from can_bridge.device.od_c import c_tables
from can_bridge.device.plant_node import PlantNode
from can_bridge.wire import codec
from can_bridge.wire import od
from fmus.build import c_header
from plants.params import PARAMETER_NAMES, TRUE

ROOT = Path(__file__).resolve().parents[2]
SOURCES = (ROOT / "can_bridge/device/fmu/device.c", ROOT / "plants/fmu/three_link_arm/model.c",
           ROOT / "tests/device/device_shim.c")
X0 = (0.3, -0.5, 0.8, 0.0, 0.1, -0.2)
X0_BENCH = (0.25, -0.4, 0.7, 0.05, 0.0, 0.0)
ORDER = {"arbitration": 0, "encoders-first": 1, "interleaved": 2}
SDO_RX = {codec.SDO_RX_BASE + n for n in codec.ALL_NODES}
HOT = {codec.SYNC_ID, codec.MASTER_HEARTBEAT_ID, *codec.DRIVE_RPDO_IDS}


class Config(ctypes.Structure):
    _fields_ = [("period", ctypes.c_double), ("sync_timeout", ctypes.c_double),
                ("sync_loss_cycles", ctypes.c_int), ("rpdo_timeout", ctypes.c_int),
                ("heartbeat_ms", ctypes.c_int), ("truth_stream", ctypes.c_int),
                ("delayed", ctypes.c_int), ("answer_order", ctypes.c_int),
                ("can_reset", ctypes.c_int), ("max_torque", ctypes.c_int),
                ("encoder_offsets", ctypes.c_double * 3), ("x0", ctypes.c_double * 6)]


@pytest.fixture(scope="module")
def lib(tmp_path_factory) -> ctypes.CDLL:
    if shutil.which("gcc") is None:
        pytest.skip("no gcc on this machine")
    build = tmp_path_factory.mktemp("device_c")
    (build / "arm_params.h").write_text(c_header("{device-c-test}"))
    (build / "od_tables.h").write_text(c_tables())
    out = build / "libdevice_test.so"
    cmd = ["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-shared", "-fPIC",
           f"-I{build}", f"-I{ROOT / 'plants/fmu/three_link_arm'}",
           f"-I{ROOT / 'can_bridge/device/fmu'}", *map(str, SOURCES), "-lm", "-o", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    so = ctypes.CDLL(str(out))
    so.shim_new.restype = ctypes.c_void_p
    so.shim_new.argtypes = [ctypes.POINTER(Config), ctypes.c_void_p]
    vp, d = ctypes.c_void_p, ctypes.c_double
    for name, args in (("shim_free", [vp]), ("shim_power_on", [vp, d]), ("shim_advance", [vp, d]),
                       ("shim_fault", [vp, ctypes.c_int, ctypes.c_uint]),
                       ("shim_truth", [vp, ctypes.c_void_p, ctypes.c_void_p]),
                       ("shim_set_arm", [vp, ctypes.c_void_p]),
                       ("shim_receive", [vp, d, ctypes.c_uint, ctypes.c_int, ctypes.c_char_p]),
                       ("shim_take", [vp, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p])):
        getattr(so, name).argtypes = args
        getattr(so, name).restype = None if name != "shim_take" else ctypes.c_int
    so.shim_next_event.argtypes, so.shim_next_event.restype = [vp], d
    so.shim_plant_time.argtypes, so.shim_plant_time.restype = [vp], d
    so.shim_failed.argtypes, so.shim_failed.restype = [vp], ctypes.c_int
    assert so.shim_config_size() == ctypes.sizeof(Config)
    assert so.shim_n_params() == len(PARAMETER_NAMES)
    return so


def _params(params: dict | None):
    if not params:
        return None
    values = TRUE.with_values(**params).as_dict()
    return (ctypes.c_double * len(PARAMETER_NAMES))(*(values[n] for n in PARAMETER_NAMES))


class CDevice:
    def __init__(self, so, kw: dict, params: dict | None) -> None:
        self.so = so
        cfg = Config(period=kw["period"], sync_timeout=kw["sync_timeout"],
                     sync_loss_cycles=kw["sync_loss_cycles"], rpdo_timeout=kw["rpdo_timeout"],
                     heartbeat_ms=kw["heartbeat_ms"], truth_stream=int(kw["truth_stream"]),
                     delayed=int(kw["setpoint_timing"] == "delayed"),
                     answer_order=ORDER[kw["answer_order"]], can_reset=int(kw["reset"]),
                     max_torque=kw["max_torque"])
        cfg.encoder_offsets[:] = kw["encoder_offsets"]
        cfg.x0[:] = kw["x0"]
        self.d = so.shim_new(ctypes.byref(cfg), _params(params))
        assert self.d
        so.shim_power_on(self.d, 0.0)

    def set_params(self, params: dict) -> None:
        self.so.shim_set_arm(self.d, _params(params))

    def plant_time(self) -> float:
        assert not self.so.shim_failed(self.d)
        return self.so.shim_plant_time(self.d)

    def receive(self, t: float, fid: int, data: bytes) -> None:
        self.so.shim_receive(self.d, t, fid, len(data), bytes(data) or b"\0")

    def advance(self, t: float) -> None:
        self.so.shim_advance(self.d, t)

    def fault(self, drive: int, code: int) -> None:
        self.so.shim_fault(self.d, drive, code)

    def take(self) -> list:
        out, fid, n, data = [], ctypes.c_uint(), ctypes.c_int(), (ctypes.c_ubyte * 8)()
        while self.so.shim_take(self.d, ctypes.byref(fid), ctypes.byref(n), data):
            out.append((fid.value, bytes(data[:n.value])))
        return out

    def truth(self) -> tuple[bytes, tuple]:
        x, tau = (ctypes.c_double * 6)(), (ctypes.c_double * 3)()
        self.so.shim_truth(self.d, x, tau)
        return bytes(x), tuple(tau)

    def close(self) -> None:
        self.so.shim_free(self.d)


class _Cyclic:
    """python-can's cyclic send task on the test clock: sends at once, then every period."""

    def __init__(self, dev: "PyDevice", task) -> None:
        self.dev, self.task = dev, task
        self.node = codec.ALL_NODES.index(task.msg.arbitration_id - codec.HEARTBEAT_BASE)
        self.start, self.n, self.live = dev.t, 0, True
        dev.tasks.append(self)
        self.fire()

    def due(self) -> float:
        return self.start + self.n * self.task.period

    def fire(self) -> None:
        self.task.bus.send(self.task.msg)
        self.n += 1

    def stop(self) -> None:
        self.live = False

    def modify_data(self, msg) -> None:
        pass     # the message object is shared: the new data is already in it


class PyDevice:
    def __init__(self, monkeypatch, bus: str, kw: dict, params: dict | None) -> None:
        self.t = 0.0
        self.tasks: list[_Cyclic] = []
        self.frames: list = []
        monkeypatch.setattr(plant_node, "time", SimpleNamespace(monotonic=lambda: self.t))
        monkeypatch.setattr(canopen.network.PeriodicMessageTask, "_start",
                            lambda task: setattr(task, "_task", _Cyclic(self, task)))
        self.plant = PlantNode(bus, params=params, on_frame=self._tap, **kw)

    def _tap(self, msg, direction: str) -> None:
        if direction == "tx":
            self.frames.append((msg.arbitration_id, bytes(msg.data)))

    def advance(self, t: float) -> None:
        while True:
            live = [c for c in self.tasks if c.live]
            hb = min(live, key=lambda c: (c.due(), c.node), default=None)
            due = hb.due() if hb is not None else math.inf
            wd = self.plant._wd_at
            if due > t and wd > t:
                break
            if due <= wd:
                self.t = max(self.t, due)
                hb.fire()
            else:
                self.t = max(self.t, wd)
                self.plant._watchdog(self.t)
        self.t = max(self.t, t)

    def receive(self, t: float, fid: int, data: bytes) -> None:
        self.advance(t)
        if fid == codec.NMT_ID or fid in SDO_RX:
            self.plant.network.notify(fid, bytearray(data), t)
        elif fid in HOT:
            self.plant._handle(fid, bytes(data))
        # anything else: the plant's bus filters drop it

    def fault(self, drive: int, code: int) -> None:
        self.plant.inject_fault(drive, code)

    def set_params(self, params: dict) -> None:
        """Parameter overrides the FMU applies at its next reset (as the fault layer's)."""
        self.plant.plant.params = self.plant.plant._check_params(params)

    def plant_time(self) -> float:
        return self.plant.plant.time

    def take(self) -> list:
        out, self.frames = self.frames, []
        return out

    def truth(self) -> tuple[bytes, tuple]:
        return np.asarray(self.plant.x, dtype=np.float64).tobytes(), tuple(self.plant._tau)

    def close(self) -> None:
        self.plant.close()


class Bench:
    """Drives both stand-ins and compares what they send after every input."""

    def __init__(self, py: PyDevice, c: CDevice) -> None:
        self.py, self.c = py, c
        self.t = 0.0
        self.log: list = []
        self.sent = 0
        self.check("power-on")

    def check(self, what: str) -> list:
        pf, cf = self.py.take(), self.c.take()
        self.log.append((self.t, what, cf))
        assert cf == pf, (f"t={self.t:.6f} {what}: frames differ\n"
                          f"  python: {[(hex(i), d.hex()) for i, d in pf]}\n"
                          f"  C:      {[(hex(i), d.hex()) for i, d in cf]}")
        px, ptau = self.py.truth()
        cx, ctau = self.c.truth()
        assert cx == px and ctau == ptau, (f"t={self.t:.6f} {what}: truth differs: "
                                           f"{np.frombuffer(px)} {ptau} vs {np.frombuffer(cx)} {ctau}")
        assert self.c.plant_time() == self.py.plant_time(), f"t={self.t:.6f} {what}: plant time"
        self.sent += len(cf)
        return cf

    def frame(self, fid: int, data, what: str = "", dt: float = 1e-4) -> list:
        self.t += dt
        data = bytes(data)
        self.py.receive(self.t, fid, data)
        self.c.receive(self.t, fid, data)
        return self.check(what or f"frame 0x{fid:03X} {data.hex()}")

    def wait(self, dt: float, what: str = "wait") -> list:
        self.t += dt
        self.py.advance(self.t)
        self.c.advance(self.t)
        return self.check(what)

    def fault(self, drive: int, code: int) -> list:
        self.py.fault(drive, code)
        self.c.fault(drive, code)
        return self.check(f"fault {drive}")

    # ---- an SDO client --------------------------------------------------------------------
    def _sdo(self, node: int, data: bytes, what: str) -> bytes | None:
        out = [d for i, d in self.frame(codec.SDO_RX_BASE + node, data, what)
               if i == codec.SDO_TX_BASE + node]
        return out[-1] if out else None

    def read(self, node: int, index: int, sub: int = 0):
        """bytes, or the abort code (int); None if the node did not answer."""
        r = self._sdo(node, struct.pack("<BHB4x", 0x40, index, sub), f"read {node:#x} {index:04X}:{sub}")
        if r is None or r[0] == 0x80:
            return None if r is None else struct.unpack_from("<I", r, 4)[0]
        if r[0] & 0x02:
            return r[4:8 - ((r[0] >> 2) & 3)]
        size, buf, toggle = struct.unpack_from("<I", r, 4)[0], b"", 0
        while True:
            s = self._sdo(node, bytes([0x60 | toggle]) + bytes(7), f"segment {index:04X}")
            if s[0] == 0x80:
                return struct.unpack_from("<I", s, 4)[0]
            buf += s[1:8 - ((s[0] >> 1) & 7)]
            toggle ^= 0x10
            if s[0] & 1:
                assert len(buf) == size
                return buf

    def write(self, node: int, index: int, sub: int, data: bytes):
        """None when done, else the abort code (or "silent" if the node did not answer)."""
        if len(data) <= 4:
            r = self._sdo(node, struct.pack("<BHB", 0x23 | (4 - len(data)) << 2, index, sub)
                          + data.ljust(4, b"\0"), f"write {node:#x} {index:04X}:{sub}")
        else:
            r = self._sdo(node, struct.pack("<BHBI", 0x21, index, sub, len(data)),
                          f"write {node:#x} {index:04X}:{sub} ({len(data)} bytes)")
            toggle = 0
            while r is not None and r[0] != 0x80 and data:
                part, data = data[:7], data[7:]
                cmd = toggle | (7 - len(part)) << 1 | (0 if data else 1)
                r = self._sdo(node, bytes([cmd]) + part.ljust(7, b"\0"), f"segment {index:04X}")
                toggle ^= 0x10
        if r is None:
            return "silent"
        return struct.unpack_from("<I", r, 4)[0] if r[0] == 0x80 else None

    def write_u(self, node: int, index: int, sub: int, v: int, n: int):
        return self.write(node, index, sub, int(v).to_bytes(n, "little", signed=v < 0))


def torque(j: int, i: int) -> int:
    return int(round(2000 * math.sin(0.031 * j + 1.7 * i)))


def session(b: Bench, kw: dict) -> None:
    """The input sequence (see the module docstring); asserts a few answers on the way so
    that a stand-in that answers nothing could not pass."""
    drives, bench = codec.DRIVE_NODES, codec.BENCH_NODE
    # a segment before any transfer, a block upload, a reserved specifier: aborts
    assert b._sdo(0x13, bytes([0x60]) + bytes(7), "segment, no transfer")[0] == 0x80
    assert b._sdo(0x13, struct.pack("<BHB4x", 0xA4, 0x1000, 0), "block upload")[0] == 0x80
    assert b._sdo(0x12, struct.pack("<BHB4x", 0xE0, 0x1000, 0), "reserved")[0] == 0x80
    # canopen's server state between transfers: segments after an expedited upload find no
    # buffer (general abort); a segmented download into a number type checks its length
    b.read(0x12, 0x1000)
    assert struct.unpack_from("<I", b._sdo(0x12, bytes(8), "segment, no buffer"), 4)[0] == 0x08000000
    assert struct.unpack_from("<I", b._sdo(0x12, bytes([0x60]) + bytes(7), "upload segment, no buffer"),
                              4)[0] == 0x08000000
    b._sdo(0x12, struct.pack("<BHBI", 0x21, od.PRODUCER_HEARTBEAT, 0, 3), "segmented download")
    assert b._sdo(0x12, bytes([0x09, 1, 2, 3]) + bytes(4), "3 bytes into a u16")[0] == 0x80
    b._sdo(0x12, struct.pack("<BHBI", 0x21, od.PRODUCER_HEARTBEAT, 0, 2), "segmented download")
    assert b._sdo(0x12, bytes([0x0B, 90, 0]) + bytes(5), "2 bytes")[0] == 0x20
    # identity, strings, communication objects of every node
    for n in codec.ALL_NODES:
        for index, sub in ((0x1000, 0), (0x1001, 0), (0x1005, 0), (0x1014, 0), (0x1017, 0),
                           (0x1018, 0), (0x1018, 1), (0x1018, 2), (0x1018, 3), (0x1018, 4),
                           (0x1019, 0), (0x1800, 1), (0x1A00, 0)):
            b.read(n, index, sub)
        assert b.read(n, od.DEVICE_NAME) == od.table(od.device(n).entries)[od.DEVICE_NAME][0].default.encode()
        b.read(n, od.HARDWARE_VERSION)
        b.read(n, od.SOFTWARE_VERSION)
    for toggle in (0x00, 0x10):     # after a finished upload: one empty last segment, one abort
        b._sdo(0x12, bytes([0x60 | toggle]) + bytes(7), "segment after the end")
    assert b.read(1, 0x5555) == od.ABORT_NO_OBJECT
    assert b.read(1, 0x1018, 9) == od.ABORT_NO_SUBINDEX
    assert b.write_u(1, 0x1000, 0, 1, 4) == od.ABORT_READ_ONLY
    assert b.write_u(2, od.MODES_OF_OPERATION, 0, 5, 1) == od.ABORT_VALUE_RANGE
    assert b.write_u(2, od.CONTROLWORD, 0, 6, 1) == od.ABORT_LENGTH
    assert b.write_u(3, od.SYNC_COB_ID, 0, 0x81, 4) == od.ABORT_VALUE_RANGE
    assert b.read(1, od.ERROR_HISTORY, 1) == od.ABORT_NO_DATA
    # an upload segment with the wrong toggle, a client abort (no answer)
    b._sdo(0x11, struct.pack("<BHB4x", 0x40, od.DEVICE_NAME, 0), "upload name")
    assert b._sdo(0x11, bytes([0x70]) + bytes(7), "wrong toggle")[0] == 0x80
    assert b._sdo(0x11, struct.pack("<BHBI", 0x80, 0x1000, 0, 0x08000000), "client abort") is None
    # conformance objects of the drives
    for n in drives:
        for index, sub in ((0x6502, 0), (0x6076, 0), (0x1400, 0), (0x1400, 1), (0x1400, 2),
                           (0x1600, 0), (0x1600, 1), (0x1600, 2), (0x1800, 2), (0x1A00, 1),
                           (0x1A00, 2), (0x1006, 0), (0x1016, 0), (0x1016, 1), (0x6007, 0),
                           (0x605A, 0), (0x6060, 0), (0x6061, 0), (0x6041, 0), (0x6072, 0),
                           (0x6064, 0), (0x606C, 0), (0x6077, 0), (0x603F, 0), (0x1003, 0)):
            b.read(n, index, sub)
    for n in codec.ENCODER_NODES:
        b.read(n, od.ENCODER_WORD)
        b.read(n, od.ENCODER_COUNTER)
    for index in range(0x2000, 0x200B):
        b.read(bench, index)
    # heartbeat producer changes: restart faster on 0x12, stop on 0x13
    b.write_u(0x12, od.PRODUCER_HEARTBEAT, 0, 50, 2)
    b.write_u(0x13, od.PRODUCER_HEARTBEAT, 0, 0, 2)
    # a TPDO1 remap of drive 2 with CiA 301's sequence, and the refusals on the way
    m = od.mapping
    assert b.write_u(2, 0x1A00, 0, 0, 1) == od.ABORT_UNSUPPORTED          # PDO still valid
    assert b.write_u(2, 0x1800, 1, 0xC0000182, 4) is None
    assert b.write_u(2, 0x1A00, 1, m(0x6064, 0, 32), 4) == od.ABORT_UNSUPPORTED
    assert b.write_u(2, 0x1A00, 0, 0, 1) is None
    assert b.write_u(2, 0x1A00, 1, m(0x6064, 0, 32), 4) == od.ABORT_NOT_MAPPABLE
    assert b.write_u(2, 0x1A00, 1, m(0x7777, 0, 16), 4) == od.ABORT_NO_OBJECT
    assert b.write_u(2, 0x1800, 1, 0x40000182, 4) == od.ABORT_INCOMPATIBLE
    for k, e in enumerate(od.TPDO1_LAYOUT):
        assert b.write_u(2, 0x1A00, k + 1, e, 4) is None
    assert b.write_u(2, 0x1A00, 0, 1, 1) == od.ABORT_INCOMPATIBLE
    assert b.write_u(2, 0x1A00, 0, 3, 1) == od.ABORT_MAP_LENGTH
    assert b.write_u(2, 0x1A00, 0, 2, 1) is None
    assert b.write_u(2, 0x1800, 2, 2, 1) == od.ABORT_VALUE_RANGE
    assert b.write_u(2, 0x1800, 1, 0x40000182, 4) is None
    assert b.write_u(3, 0x1400, 2, 1, 1) is None
    # bench: x0 by segmented download, read back, truth stream, timing, reset
    x0 = struct.pack("<6d", *X0_BENCH)
    assert b.write(bench, od.BENCH_X0, 0, x0) is None
    assert b.read(bench, od.BENCH_X0) == x0
    assert b.write(bench, od.BENCH_X0, 0, x0[:4]) == od.ABORT_LENGTH
    b.write_u(bench, od.BENCH_TRUTH_STREAM, 0, int(kw["truth_stream"]), 1)
    assert b.write_u(bench, od.BENCH_SETPOINT_TIMING, 0, 2, 1) == od.ABORT_VALUE_RANGE
    b.write_u(bench, od.BENCH_SETPOINT_TIMING, 0, int(kw["setpoint_timing"] == "delayed"), 1)
    assert b.write_u(bench, od.BENCH_COMMAND, 0, 7, 1) == od.ABORT_VALUE_RANGE
    reset = b.write_u(bench, od.BENCH_COMMAND, 0, 1, 1)
    assert reset == (None if kw["reset"] else od.ABORT_DEVICE_STATE)
    b.write_u(bench, od.BENCH_COMMAND, 0, 2, 1)
    b.read(bench, od.BENCH_COMMAND)
    # the controller's configuration and enable walk (drives 1, 2 by SDO; 3 by RPDO later)
    for n in drives:
        if kw["sync_loss_cycles"]:
            b.write_u(n, od.COMMUNICATION_CYCLE, 0, int(kw["period"] * 1e6), 4)
        b.write_u(n, od.CONSUMER_HEARTBEAT, 1, codec.MASTER_NODE << 16 | 100, 4)
        assert b.write_u(n, od.MODES_OF_OPERATION, 0, 10, 1) is None
    b.write_u(3, od.MAX_TORQUE, 0, 1500, 2)
    for n in drives[:2]:
        for cw in (6, 7, 15):
            assert b.write_u(n, od.CONTROLWORD, 0, cw, 2) is None
        assert b.read(n, od.STATUSWORD) == (0x1237).to_bytes(2, "little")
    b.write_u(1, od.TARGET_TORQUE, 0, 123, 2)
    b.frame(codec.NMT_ID, [codec.NMT_START, 0], "NMT start all")
    # the run
    hb_every, last_hb = 0.02, -1.0
    hb_on = True
    counter = 0
    cw = {1: 15, 2: 15, 3: 6}
    t0 = b.t + 1e-3
    for j in range(420):
        b.t = max(b.t, t0 + j * kw["period"] - 1e-4)
        if hb_on and b.t - last_hb >= hb_every:
            b.frame(codec.MASTER_HEARTBEAT_ID, [codec.NMT_OPERATIONAL], "master HB", dt=5e-5)
            last_hb = b.t
        counter = codec.sync_counter(j)
        if j % 97 == 13:
            b.frame(codec.SYNC_ID, b"", f"SYNC {j} (no counter)")
        else:
            b.frame(codec.SYNC_ID, [counter], f"SYNC {j}")
        # events between SYNCs
        if j == 3:
            cw[3] = 15
        if j == 40:
            b.frame(codec.SYNC_ID, [1, 2], "SYNC, 2 bytes")
            b.frame(codec.DRIVE_RPDO_IDS[0], [15, 0, 0], "RPDO, 3 bytes")
            b.frame(0x123, [1], "not consumed")
        if j == 60:
            b.fault(1, codec.EMCY_INJECTED)
            cw[1] = 0x80
        if j in (61, 62):
            cw[1] = {61: 6, 62: 15}[j]
        if j == 90:
            cw[1] = 0x02                     # quick stop
        if j == 92:
            cw[1] = 6
        if j == 93:
            cw[1] = 15
        if j == 120:
            for index in (0x2004, 0x2005, 0x2006, 0x2008, 0x2009):
                b.read(bench, index)
            for n in drives:
                for index in (0x6041, 0x6077, 0x6071, 0x6064, 0x606C, 0x603F, 0x1001, 0x1003):
                    b.read(n, index)
        skip = set()
        if 200 <= j < 200 + kw["rpdo_timeout"] + 2:
            skip.add(2)                      # missed setpoints up to the RPDO timeout
        if j == 50:
            skip.add(1)
        if j == 215:
            cw[2] = 0x80
        if j == 216:
            cw[2] = 6
        if j == 217:
            cw[2] = 15
        if j == 230:
            hb_on = False                    # the master's heartbeat stops: 0x8130
        if j == 360:
            hb_on = True
            cw = {1: 0x80, 2: 0x80, 3: 0x80}
        if j == 361:
            cw = {1: 6, 2: 6, 3: 6}
        if j == 362:
            cw = {1: 15, 2: 15, 3: 15}
        for i, n in enumerate(drives):
            if n not in skip:
                data = codec.encode_rpdo(cw[n], torque(j, i))
                b.frame(codec.DRIVE_RPDO_IDS[i], data, f"RPDO{n} {j}", dt=1e-5)
        if j == 150:     # bench reset mid-run, with other physics parameters
            b.py.set_params({"b1": 2e-3, "k2": 0.05})
            b.c.set_params({"b1": 2e-3, "k2": 0.05})
            b.write_u(bench, od.BENCH_COMMAND, 0, 1, 1)
        if j == 300:
            for n in drives:
                for sub in range(4):
                    b.read(n, od.ERROR_HISTORY, sub)
            assert b.write_u(2, od.ERROR_HISTORY, 0, 1, 1) == od.ABORT_VALUE_RANGE
            assert b.write_u(2, od.ERROR_HISTORY, 0, 0, 1) is None
            assert b.write_u(1, 0x1800, 1, 0xC0000181, 4) == od.ABORT_DEVICE_STATE
    for index in (0x2004, 0x2005, 0x2006, 0x2008, 0x2009):
        b.read(bench, index)
    # SYNC stops with the drives enabled, the master's heartbeat goes on: SYNC timeout
    for _ in range(12):
        b.wait(0.01)
        b.frame(codec.MASTER_HEARTBEAT_ID, [codec.NMT_OPERATIONAL], "master HB")
    # NMT: stop an encoder (no SDO answer), pre-operational, reset node, reset communication
    b.frame(codec.NMT_ID, [codec.NMT_STOP, 0x11], "NMT stop 0x11")
    assert b.read(0x11, 0x1000) is None
    assert b.write_u(3, od.CONTROLWORD, 0, 0x80, 2) is None     # fault reset: EMCY 0x0000
    b.frame(codec.NMT_ID, [codec.NMT_STOP, 3], "NMT stop 3")
    assert b.fault(3, codec.EMCY_INJECTED) == []       # no EMCY in Stopped
    b.frame(codec.NMT_ID, [codec.NMT_PRE_OPERATIONAL, 3], "NMT pre-op 3")
    assert b.read(3, od.ERROR_HISTORY, 1) == codec.EMCY_INJECTED.to_bytes(4, "little")
    b.frame(codec.NMT_ID, [codec.NMT_PRE_OPERATIONAL, 1], "NMT pre-op 1")
    b.frame(codec.NMT_ID, [codec.NMT_RESET_NODE, 2], "NMT reset node 2")
    b.frame(codec.NMT_ID, [codec.NMT_RESET_COMMUNICATION, bench], "NMT reset comm bench")
    b.frame(codec.NMT_ID, [codec.NMT_START, 1, 0], "NMT, 3 bytes")
    for n in drives:
        b.read(n, od.COMMUNICATION_CYCLE)
        b.read(n, od.ERROR_HISTORY)
    b.frame(codec.SYNC_ID, [7], "SYNC after NMT")
    b.wait(0.7, "heartbeats")
    b.frame(codec.NMT_ID, [codec.NMT_RESET_NODE, 0], "NMT reset node all")
    b.wait(0.5, "heartbeats")


CONFIGS = {
    "ideal-arbitration": dict(setpoint_timing="ideal", answer_order="arbitration",
                              truth_stream=False, reset=True, encoder_offsets=(0.0, 0.0, 0.0),
                              period=1e-3, heartbeat_ms=200, rpdo_timeout=10),
    "delayed-interleaved-truth": dict(setpoint_timing="delayed", answer_order="interleaved",
                                      truth_stream=True, reset=True,
                                      encoder_offsets=(0.1, -0.2, 3.0), period=2e-3,
                                      heartbeat_ms=100, rpdo_timeout=4),
    "encoders-first-no-reset-lockstep": dict(setpoint_timing="ideal", answer_order="encoders-first",
                                             truth_stream=True, reset=False,
                                             encoder_offsets=(0.0, 1.0, 0.0), period=1e-3,
                                             heartbeat_ms=150, rpdo_timeout=6,
                                             sync_loss_cycles=0),
}


def _pair(monkeypatch, lib, virtual_bus, name: str, c_overrides: dict | None = None):
    kw = dict(x0=X0, sync_timeout=0.05, sync_loss_cycles=8,
              max_torque=codec.TORQUE_LIMIT_PERMILLE)
    kw.update(CONFIGS[name])
    py_kw = dict(kw)
    if not py_kw["sync_loss_cycles"]:      # lockstep: 0x1006 stays 0, sync_timeout applies
        py_kw["sync_loss_cycles"] = 8
    params = {"tau_c1": 0.0} if name.startswith("delayed") else None
    py = PyDevice(monkeypatch, virtual_bus, py_kw, params)
    c = CDevice(lib, {**py_kw, **(c_overrides or {})}, params)
    return py, c, kw


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_c_device_matches_python(monkeypatch, lib, virtual_bus, name):
    py, c, kw = _pair(monkeypatch, lib, virtual_bus, name)
    try:
        b = Bench(py, c)
        session(b, kw)
        ids = {i for _, _, frames in b.log for i, _ in frames}
        # the session saw what it is meant to: PDOs, EMCYs of every kind, heartbeats
        assert set(codec.DRIVE_TPDO_IDS) <= ids and set(codec.ENCODER_IDS) <= ids
        assert (set(codec.TRUTH_IDS) <= ids) == kw["truth_stream"]
        emcy = {struct.unpack_from("<H", d)[0] for _, _, fr in b.log for i, d in fr
                if i in codec.EMCY_IDS}
        assert {codec.EMCY_INJECTED, codec.EMCY_RPDO_TIMEOUT, codec.EMCY_HEARTBEAT,
                codec.EMCY_SYNC_TIMEOUT, 0} <= emcy
        limited = any(i == codec.DRIVE_TPDO_IDS[2] and struct.unpack_from("<H", d)[0] & 0x800
                      for _, _, fr in b.log for i, d in fr)
        assert limited                       # drive 3 saturated at 0x6072 = 1500
        assert b.sent > 3000
    finally:
        py.close()
        c.close()


def test_comparison_can_fail(monkeypatch, lib, virtual_bus):
    """A C stand-in configured one count of max torque off is caught."""
    py, c, kw = _pair(monkeypatch, lib, virtual_bus, "ideal-arbitration",
                      {"max_torque": codec.TORQUE_LIMIT_PERMILLE - 1})
    try:
        b = Bench(py, c)
        with pytest.raises(AssertionError, match="differ"):
            session(b, kw)
    finally:
        py.close()
        c.close()


def test_od_tables_cli(tmp_path):
    """python -m can_bridge.device.od_c OUT.h writes every entry of every node kind."""
    out = tmp_path / "od_tables.h"
    r = subprocess.run([sys.executable, "-m", "can_bridge.device.od_c", str(out)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert text == c_tables()
    for kind, dev in od.DEVICES.items():
        assert f"#define OD_{kind.upper()}_N {len(dev.entries)}" in text
        for e in dev.entries:
            assert f"    {{0x{e.index:04X}, {e.sub}, " in text
