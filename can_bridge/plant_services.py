"""The stand-in's service side: NMT and the SDO servers of the drives and the bench node.

A mixin of `plant_node.PlantNode` (it uses the node's lock, drives, bench state and
`reset`): canopen calls these from its notifier thread. The object dictionary itself is
`can_bridge.od`; what a read returns live (statusword, torque actual, FMU time, ...) and
what a write does (controlword, mode, bench commands) is here.
"""
from __future__ import annotations

import math
import struct

import numpy as np

from can_bridge import codec
from can_bridge import od as objects   # "od" is the name canopen gives its callback argument
from can_bridge.cia402 import MODE_CST, State
from can_bridge.settings import SetpointTiming


class PlantServices:
    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) != 2:
            return
        cmd, target = data[0], data[1]
        for n, node in self.local.items():
            if target not in (0, n):
                continue
            if cmd in (codec.NMT_RESET_NODE, codec.NMT_RESET_COMMUNICATION):
                if cmd == codec.NMT_RESET_NODE and n in codec.DRIVE_NODES:
                    with self._lock:
                        d = self.drives[codec.DRIVE_NODES.index(n)]
                        d.sm.boot()
                        d.clear()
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

    def _make_read(self, n: int):
        def read(index, subindex, od, **_):
            with self._lock:
                if n in codec.DRIVE_NODES:
                    d = self.drives[codec.DRIVE_NODES.index(n)]
                    live = {
                        objects.STATUSWORD: d.sm.statusword,
                        objects.MODES_OF_OPERATION_DISPLAY: lambda: d.sm.mode,
                        objects.MODES_OF_OPERATION: lambda: d.sm.mode,
                        objects.TORQUE_ACTUAL: lambda: d.applied,
                        objects.ERROR_CODE: lambda: d.sm.fault_code,
                        objects.ERROR_REGISTER: lambda: 0x11 if d.sm.state == State.FAULT else 0,
                        objects.MAX_TORQUE: lambda: d.max_torque,
                        objects.TARGET_TORQUE: lambda: d.latched,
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
                    }.get(index)
                    return None if live is None else live()
            return None
        return read

    def _make_write(self, n: int):
        from canopen.sdo import SdoAbortedError

        def write(index, subindex, od, data, **_):
            if index == objects.PRODUCER_HEARTBEAT:
                return
            with self._lock:
                if n in codec.DRIVE_NODES:
                    i = codec.DRIVE_NODES.index(n)
                    d = self.drives[i]
                    if index == objects.CONTROLWORD:
                        self._controlword(i, struct.unpack("<H", data)[0])
                    elif index == objects.MODES_OF_OPERATION:
                        mode = struct.unpack("<b", data)[0]
                        if mode not in (0, MODE_CST):
                            raise SdoAbortedError(objects.ABORT_VALUE_RANGE)
                        d.sm.mode = mode
                    elif index == objects.TARGET_TORQUE:
                        d.latched = struct.unpack("<h", data)[0]
                    elif index == objects.MAX_TORQUE:
                        d.max_torque = struct.unpack("<H", data)[0]
                    else:
                        raise SdoAbortedError(objects.ABORT_READ_ONLY)
                elif n == codec.BENCH_NODE:
                    if index == objects.BENCH_COMMAND:
                        if data[0] == objects.BENCH_RESET:
                            self.reset()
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
                    else:
                        raise SdoAbortedError(objects.ABORT_READ_ONLY)
                else:
                    raise SdoAbortedError(objects.ABORT_READ_ONLY)
        return write
