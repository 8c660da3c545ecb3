"""The master's side of CiA 402: walking drives to Operation enabled and back, over SDO.

`read(node, index) -> int` and `write(node, index, data: bytes)` are the caller's SDO
client (ControllerNode's), which turns aborts and time-outs into DriveError.
"""
from __future__ import annotations

import struct
import time
from typing import Callable, Iterable

from can_bridge.wire import od
from can_bridge.device.cia402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET,
                               CW_SHUTDOWN, CW_SWITCH_ON, MODE_CST, State,
                               state_from_statusword)
from plants.errors import UserError

Read = Callable[..., int]
Write = Callable[[int, int, bytes], None]


class DriveError(UserError):
    """A node that does not answer or refuses the start-up sequence."""


def controlword(cw: int) -> bytes:
    return struct.pack("<H", cw)


def command(read: Read, write: Write, node: int, cw: int, want: State, timeout: float) -> None:
    """Write a controlword and poll the statusword until the drive is in `want`."""
    write(node, od.CONTROLWORD, controlword(cw))
    deadline = time.monotonic() + timeout
    while True:
        sw = read(node, od.STATUSWORD)
        st = state_from_statusword(sw)
        if st == want:
            return
        if time.monotonic() > deadline:
            raise DriveError(f"drive {node}: controlword 0x{cw:04X} left it in {st.name} "
                             f"(statusword 0x{sw:04X}), expected {want.name}")
        time.sleep(0.001)


def check_mode(read: Read, node: int, hint: str) -> None:
    mode = read(node, od.MODES_OF_OPERATION_DISPLAY, fmt="<b")
    if mode != MODE_CST:
        raise DriveError(f"drive {node}: mode of operation display 0x6061 = {mode}, expected "
                         f"{MODE_CST}{hint}")


def enable(read: Read, write: Write, nodes: Iterable[int], timeout: float) -> None:
    """Fault reset if needed, Shutdown -> Ready to switch on, Switch on -> Switched on,
    Enable operation -> Operation enabled, for every drive in turn."""
    for n in nodes:
        st = state_from_statusword(read(n, od.STATUSWORD))
        if st in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            write(n, od.CONTROLWORD, controlword(CW_DISABLE_VOLTAGE))
            command(read, write, n, CW_FAULT_RESET, State.SWITCH_ON_DISABLED, timeout)
        if st == State.OPERATION_ENABLED:
            continue
        command(read, write, n, CW_SHUTDOWN, State.READY_TO_SWITCH_ON, timeout)
        command(read, write, n, CW_SWITCH_ON, State.SWITCHED_ON, timeout)
        command(read, write, n, CW_ENABLE_OPERATION, State.OPERATION_ENABLED, timeout)
