"""The stand-in's service side: NMT and the SDO servers of every node.

A mixin of `plant_node.PlantNode` (it uses the node's lock, drives, bench state and
`reset`): canopen calls these from its notifier thread. The object dictionary itself is
`can_bridge.wire.od`; what a read returns live (statusword, torque actual, FMU time, PDO
parameters, error history, ...) and what a write does (controlword, mode, remapping,
bench commands) is here.

canopen's SDO server sits behind `_sdo_guard`, which adds what CiA 301 asks and canopen
leaves out: no answer at all in NMT Stopped; abort 0x06090011 for a sub-index that does
not exist (canopen answers a variable's value for any sub-index); 0x06010002 for a write
to a read-only object before a segmented download starts; 0x05040001 for block transfers
(canopen answers a block upload as an expedited one).

PDO parameters of a drive (0x1400/0x1600 RPDO1, 0x1800/0x1A00 TPDO1) are writable in
pre-operational only (0x08000022 otherwise), with CiA 301's sequence: COB-ID bit 31 set
(PDO not valid), mapping sub 0 = 0, the entries, sub 0 = n, bit 31 cleared. The stand-in
honours only its one layout (`od.RPDO1_LAYOUT`, `od.TPDO1_LAYOUT`) and its predefined
COB-IDs: a different object at an entry is 0x06040041 (0x06020000 / 0x06090011 if it does
not exist), more entries 0x06040042, an incomplete layout 0x06040043, a remap while the
PDO is valid 0x06010000, another COB-ID or transmission type 0x06090030. A disabled PDO is
neither sent nor heard.
"""
from __future__ import annotations

import math
import struct

import numpy as np

from can_bridge.wire import codec
from can_bridge.wire import od as objects   # "od" is the name canopen gives its callback argument
from can_bridge.device.cia402 import State
from can_bridge.wire.settings import SetpointTiming

_PDO_OBJECTS = (objects.RPDO1_COMMUNICATION, objects.RPDO1_MAPPING,
                objects.TPDO1_COMMUNICATION, objects.TPDO1_MAPPING)


class PdoChannel:
    """RPDO1 or TPDO1 of a drive as its master configured it. The CAN id is fixed (the hot
    path listens and sends on it); `flags` holds COB-ID bits 29-31."""

    __slots__ = ("base", "layout", "flags", "type", "entries", "count", "valid")

    def __init__(self, base: int, layout: tuple, flags: int = 0) -> None:
        self.base, self.layout = base, layout
        self.flags, self.type = flags, objects.SYNC_EVERY
        self.entries, self.count = list(layout), len(layout)
        self.valid = True

    def cob_id(self, node: int) -> int:
        return self.flags | (self.base + node)

    def read(self, index: int, sub: int, node: int) -> int:
        if index in (objects.RPDO1_COMMUNICATION, objects.TPDO1_COMMUNICATION):
            return (2, self.cob_id(node), self.type)[sub]
        return self.count if sub == 0 else self.entries[sub - 1]

    def write(self, index: int, sub: int, v: int, node: int, tx: bool, exists) -> None:
        """One SDO download; SdoAbortedError with CiA 301's code if refused."""
        from canopen.sdo import SdoAbortedError

        if index in (objects.RPDO1_COMMUNICATION, objects.TPDO1_COMMUNICATION):
            if sub == 1:
                if v & 0x3FFFFFFF != self.base + node:
                    raise SdoAbortedError(objects.ABORT_VALUE_RANGE)   # 11-bit, predefined id
                if tx and not v & objects.PDO_NO_RTR:
                    raise SdoAbortedError(objects.ABORT_VALUE_RANGE)   # no remote requests
                valid = not v & objects.PDO_INVALID
                if valid and self.count != len(self.layout):
                    raise SdoAbortedError(objects.ABORT_INCOMPATIBLE)  # nothing it can send
                self.flags, self.valid = v & 0xC0000000, valid
            elif tx and v != objects.SYNC_EVERY or not tx and v > 240:
                raise SdoAbortedError(objects.ABORT_VALUE_RANGE)       # TPDO: every SYNC only
            else:
                self.type = v
            return
        if self.valid or (sub > 0 and self.count != 0):
            raise SdoAbortedError(objects.ABORT_UNSUPPORTED)   # disable, then sub 0 = 0 first
        if sub == 0:
            if v > len(self.layout):
                raise SdoAbortedError(objects.ABORT_MAP_LENGTH)
            if v and v < len(self.layout):
                raise SdoAbortedError(objects.ABORT_INCOMPATIBLE)
            if v and tuple(self.entries) != self.layout:
                raise SdoAbortedError(objects.ABORT_NOT_MAPPABLE)
            self.count = v
            return
        if v:
            code = exists(v >> 16, (v >> 8) & 0xFF)
            if code:
                raise SdoAbortedError(code)
            if v != self.layout[sub - 1]:
                raise SdoAbortedError(objects.ABORT_NOT_MAPPABLE)
        self.entries[sub - 1] = v


class PlantServices:
    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) != 2:
            return
        cmd, target = data[0], data[1]
        for n, node in self.local.items():
            if target not in (0, n):
                continue
            if cmd in (codec.NMT_RESET_NODE, codec.NMT_RESET_COMMUNICATION):
                if n in codec.DRIVE_NODES:
                    with self._lock:
                        d = self.drives[codec.DRIVE_NODES.index(n)]
                        if cmd == codec.NMT_RESET_NODE:
                            d.sm.boot()
                            d.clear()
                        d.boot_communication()   # CiA 301: both resets restore 0x1000-0x1FFF
                        self._arm_watchdogs()
                node.nmt.send_command(codec.NMT_RESET_NODE)      # boot-up message
                node.nmt.send_command(codec.NMT_PRE_OPERATIONAL)
            self.nmt_state[n] = node.nmt._state
            if n in codec.DRIVE_NODES and self.nmt_state[n] != codec.NMT_OPERATIONAL:
                # PDOs stop: a drive that can no longer hear RPDOs disables (abort
                # connection option: disable voltage), never keeps pushing a torque
                with self._lock:
                    i = codec.DRIVE_NODES.index(n)
                    if self.drives[i].sm.state == State.OPERATION_ENABLED:
                        self._controlword(i, 0x0000)
                    self.drives[i].latched = self.drives[i].pending = 0

    # ------------------------------------------------------------------ SDO server
    def _serve(self, n: int, node) -> None:
        """Put node `n`'s SDO server behind `_sdo_guard` and give it the live objects."""
        if not hasattr(self, "_objects"):
            self._objects: dict[int, dict] = {}    # node -> od.table(): what exists
        self._objects[n] = objects.table(objects.device(n).entries)
        node.add_read_callback(self._make_read(n))
        node.add_write_callback(self._make_write(n))
        self.network.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
        self.network.subscribe(node.sdo.rx_cobid, self._sdo_guard(n, node))

    def _exists(self, n: int, index: int, sub: int) -> int:
        """0, or the abort code for an object of node `n` that does not exist."""
        subs = self._objects[n].get(index)
        if subs is None:
            return objects.ABORT_NO_OBJECT
        return 0 if sub in subs else objects.ABORT_NO_SUBINDEX

    def _sdo_guard(self, n: int, node):
        server = node.sdo

        def abort(index: int, sub: int, code: int) -> None:
            server.send_response(struct.pack("<BHBL", 0x80, index, sub, code))

        def on_request(can_id, data, timestamp):
            if node.nmt._state == codec.NMT_STOPPED or len(data) != 8:
                return                          # CiA 301: no SDO service in Stopped
            ccs = data[0] >> 5
            index, sub = struct.unpack_from("<HB", data, 1)
            if ccs in (1, 2):                   # initiate download / upload
                code = self._exists(n, index, sub)
                if not code and ccs == 1 and self._objects[n][index][sub].access in ("ro", "const"):
                    code = objects.ABORT_READ_ONLY
                if code:
                    abort(index, sub, code)
                    return
            elif ccs not in (0, 3, 4) or (ccs != 4 and server._index is None):
                # block transfers, reserved specifiers, a segment of no transfer
                abort(index if ccs in (5, 6) else 0, sub if ccs in (5, 6) else 0,
                      objects.ABORT_COMMAND)
                return
            server.on_request(can_id, data, timestamp)
        return on_request

    def _make_read(self, n: int):
        from canopen.sdo import SdoAbortedError

        def history(d, sub: int) -> int:
            if sub == 0:
                return len(d.history)
            if sub > len(d.history):
                raise SdoAbortedError(objects.ABORT_NO_DATA)
            return d.history[sub - 1]

        def read(index, subindex, od, **_):
            with self._lock:
                if n in codec.DRIVE_NODES:
                    i = codec.DRIVE_NODES.index(n)
                    d = self.drives[i]
                    if index in _PDO_OBJECTS:
                        pdo = d.rpdo if index < objects.TPDO1_COMMUNICATION else d.tpdo
                        return pdo.read(index, subindex, n)
                    live = {
                        objects.ERROR_HISTORY: lambda: history(d, subindex),
                        # counts as the AS5045 rounds them, but multi-turn
                        objects.POSITION_ACTUAL: lambda: math.floor(self.x[i] / codec.COUNT + 0.5),
                        objects.VELOCITY_ACTUAL:
                            lambda: math.floor(self.x[3 + i] / codec.COUNT + 0.5),
                        objects.STATUSWORD: d.sm.statusword,
                        objects.MODES_OF_OPERATION_DISPLAY: lambda: d.sm.mode,
                        objects.MODES_OF_OPERATION: lambda: d.sm.mode,
                        objects.TORQUE_ACTUAL: lambda: d.applied,
                        objects.ERROR_CODE: lambda: d.sm.fault_code,
                        objects.ERROR_REGISTER: lambda: objects.error_register(d.sm.fault_code)
                            if d.sm.state == State.FAULT else 0,
                        objects.MAX_TORQUE: lambda: d.max_torque,
                        objects.TARGET_TORQUE: lambda: d.latched,
                        objects.COMMUNICATION_CYCLE: lambda: d.cycle_us,
                        objects.CONSUMER_HEARTBEAT:
                            lambda: (d.hb_node << 16 | d.hb_ms) if subindex == 1 else 1,
                    }.get(index)
                    return None if live is None else live()
                if n == codec.BENCH_NODE:
                    live = {
                        objects.BENCH_X0: lambda: struct.pack(
                            "<6d", *(self.x0 if self.x0 is not None else self._x_reset)),
                        objects.BENCH_TRUTH_STREAM: lambda: int(self.truth_stream),
                        objects.BENCH_SETPOINT_TIMING: lambda: list(SetpointTiming).index(self.setpoint_timing),
                        objects.BENCH_FMU_TIME: lambda: float(self.plant.time),
                        objects.BENCH_STEPS: lambda: self._k,
                        objects.BENCH_MISSED_SETPOINTS: lambda: sum(x.missed for x in self.drives),
                        objects.BENCH_PERIOD: lambda: self.period,
                        objects.BENCH_SETPOINTS_RECEIVED: lambda: self.stats["rpdo"],
                        objects.BENCH_BAD_FRAMES: lambda: self.stats["bad_frames"],
                        objects.BENCH_RESET_AVAILABLE: lambda: int(self.can_reset),
                    }.get(index)
                    return None if live is None else live()
                if n in codec.ENCODER_NODES and index in (objects.ENCODER_WORD,
                                                          objects.ENCODER_COUNTER):
                    # the reading of the last SYNC (0 before the first, or if it was dropped)
                    frame = self._enc_frames[codec.ENCODER_NODES.index(n)]
                    if frame is None:
                        return 0
                    return (int.from_bytes(frame[:3], "little") if index == objects.ENCODER_WORD
                            else frame[3])
            return None
        return read

    def _make_write(self, n: int):
        from canopen.sdo import SdoAbortedError

        def write(index, subindex, od, data, **_):
            entry = self._objects[n][index][subindex]
            if entry.accepts is not None and od.decode_raw(data) not in entry.accepts:
                raise SdoAbortedError(objects.ABORT_VALUE_RANGE)   # a value it cannot honour
            if index == objects.PRODUCER_HEARTBEAT:
                return
            with self._lock:
                if n in codec.DRIVE_NODES:
                    i = codec.DRIVE_NODES.index(n)
                    d = self.drives[i]
                    if index in _PDO_OBJECTS:
                        if self.local[n].nmt._state == codec.NMT_OPERATIONAL:
                            raise SdoAbortedError(objects.ABORT_DEVICE_STATE)
                        tx = index >= objects.TPDO1_COMMUNICATION
                        (d.tpdo if tx else d.rpdo).write(index, subindex, od.decode_raw(data), n, tx,
                                                         lambda x, y: self._exists(n, x, y))
                    elif index == objects.ERROR_HISTORY:     # sub 0; the entries are read-only
                        if data[0] != 0:
                            raise SdoAbortedError(objects.ABORT_VALUE_RANGE)
                        d.history.clear()
                    elif index == objects.CONTROLWORD:
                        self._controlword(i, struct.unpack("<H", data)[0])
                    elif index == objects.MODES_OF_OPERATION:
                        d.sm.mode = struct.unpack("<b", data)[0]
                    elif index == objects.TARGET_TORQUE:
                        d.latched = struct.unpack("<h", data)[0]
                    elif index == objects.MAX_TORQUE:
                        d.max_torque = struct.unpack("<H", data)[0]
                    elif index == objects.COMMUNICATION_CYCLE:
                        d.cycle_us = struct.unpack("<I", data)[0]
                        self._arm_watchdogs()
                    elif index == objects.CONSUMER_HEARTBEAT and subindex == 1:
                        v = struct.unpack("<I", data)[0]
                        d.hb_node, d.hb_ms = (v >> 16) & 0x7F, v & 0xFFFF
                        self._arm_watchdogs()
                    # else: nothing live behind it (0x1005, 0x6007, 0x605A): canopen stores it
                elif n == codec.BENCH_NODE:
                    if index == objects.BENCH_COMMAND:
                        if data[0] == objects.BENCH_RESET:
                            if not self.can_reset:   # a robot: the arm stays where it is
                                raise SdoAbortedError(objects.ABORT_DEVICE_STATE)
                            self.reset()
                        elif data[0] == objects.BENCH_MARK:
                            self.mark_trial()
                        elif data[0] != 0:
                            raise SdoAbortedError(objects.ABORT_VALUE_RANGE)
                    elif index == objects.BENCH_X0:
                        if len(data) != 48:
                            raise SdoAbortedError(objects.ABORT_LENGTH)
                        x0 = struct.unpack("<6d", bytes(data))
                        if not all(math.isfinite(v) for v in x0):
                            raise SdoAbortedError(objects.ABORT_VALUE_RANGE)
                        self.x0 = np.array(x0)
                    elif index == objects.BENCH_TRUTH_STREAM:
                        self.truth_stream = bool(data[0])
                    elif index == objects.BENCH_SETPOINT_TIMING:
                        if data[0] >= len(SetpointTiming):
                            raise SdoAbortedError(objects.ABORT_VALUE_RANGE)
                        self.setpoint_timing = list(SetpointTiming)[data[0]]
            if self._emcy_queue:     # e.g. EMCY 0x0000 of a fault reset, before the answer
                self._flush_emcy()
        return write
