"""The CiA 402 drive state machine subset of the stand-in drives (pure logic, no bus).

States and statusword 0x6041 patterns (bits 0-3, 5, 6; bit 4 "voltage enabled" is set
while the power stage is on, bit 9 "remote" always, bit 12 "drive follows the command
value" in Operation Enabled with mode 10, bit 11 "internal limit active" while the
target torque is saturated at max torque 0x6072):

    Not ready to switch on  0x0000      Switched on            0x0033 (0x23 | voltage)
    Switch on disabled      0x0040      Operation enabled      0x0037 (0x27 | voltage)
    Ready to switch on      0x0021      Quick stop active      0x0017 (0x07 | voltage)
    Fault reaction active   0x000F      Fault                  0x0008

Controlword 0x6040 commands (bit 7 = 0 unless noted):

    Shutdown           xxxx x110   2, 6, 8      -> Ready to switch on
    Switch on          xxxx 0111   3 (5)        -> Switched on (from Operation enabled:
                                                   "disable operation")
    Enable operation   xxxx 1111   4 (3+4, 16)  -> Operation enabled (also straight from
                                                   Ready to switch on, as EPOS4 does)
    Disable voltage    xxxx xx0x   7, 9, 10, 12 -> Switch on disabled
    Quick stop         xxxx x01x   7, 10, 11    -> Quick stop active from Operation enabled
    Fault reset        0 -> 1 on bit 7, 15      -> Switch on disabled (only from Fault)

Quick stop uses option code 2: the torque is zero at once and the drive passes to
Switch on disabled at the next SYNC (transition 12). A fault (RPDO or SYNC timeout,
an injected fault) passes through Fault reaction active (torque off at once) to
Fault (13, 14). Torque is applied only in Operation enabled with mode of operation
0x6060 = 10 (cyclic synchronous torque); other modes are refused by the SDO server.
"""
from __future__ import annotations

from enum import IntEnum


class State(IntEnum):
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


STATUS_PATTERN = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0021,
    State.SWITCHED_ON: 0x0033,
    State.OPERATION_ENABLED: 0x0037,
    State.QUICK_STOP_ACTIVE: 0x0017,
    State.FAULT_REACTION_ACTIVE: 0x000F,
    State.FAULT: 0x0008,
}
SW_FAULT = 1 << 3
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12

# controlword commands as the controller sends them
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080

MODE_CST = 10  # 0x6060 cyclic synchronous torque

_MASK_6F = 0x6F   # the bits that tell the states of the 0x6F patterns apart


def is_operation_enabled(sw: int) -> bool:
    """Statusword shows Operation enabled (the only state in which torque is applied)."""
    return sw & _MASK_6F == STATUS_PATTERN[State.OPERATION_ENABLED] & _MASK_6F


def is_fault(sw: int) -> bool:
    return bool(sw & SW_FAULT)


def state_from_statusword(sw: int) -> State:
    """Decode a statusword as CiA 402 does (masks 0x4F / 0x6F)."""
    if sw & 0x4F == 0x00:
        return State.NOT_READY_TO_SWITCH_ON
    if sw & 0x4F == 0x40:
        return State.SWITCH_ON_DISABLED
    if sw & 0x6F == 0x21:
        return State.READY_TO_SWITCH_ON
    if sw & 0x6F == 0x23:
        return State.SWITCHED_ON
    if sw & 0x6F == 0x27:
        return State.OPERATION_ENABLED
    if sw & 0x6F == 0x07:
        return State.QUICK_STOP_ACTIVE
    if sw & 0x4F == 0x0F:
        return State.FAULT_REACTION_ACTIVE
    if sw & 0x4F == 0x08:
        return State.FAULT
    raise ValueError(f"statusword 0x{sw:04X}: no CiA 402 state")


class Drive402:
    """One drive's state machine. `controlword()` and `fault()` return the transition
    numbers taken (CiA 402 numbering), which tests and logs use."""

    def __init__(self) -> None:
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.mode = 0            # 0x6060 (written by SDO)
        self.fault_code = 0      # 0x603F
        self._bit7 = False
        self.internal_limit = False
        self.boot()

    def boot(self) -> list[int]:
        """Power-on / NMT reset node: Not ready to switch on -> Switch on disabled (1)."""
        self.state = State.SWITCH_ON_DISABLED
        self.mode = 0
        self.fault_code = 0
        self._bit7 = False
        self.internal_limit = False
        return [0, 1]

    @property
    def torque_enabled(self) -> bool:
        return self.state == State.OPERATION_ENABLED and self.mode == MODE_CST

    def statusword(self) -> int:
        sw = STATUS_PATTERN[self.state] | SW_REMOTE
        if self.torque_enabled:
            sw |= SW_FOLLOWS_COMMAND
            if self.internal_limit:
                sw |= SW_INTERNAL_LIMIT
        return sw

    def holds(self, cw: int) -> bool:
        """True if `cw` changes nothing: the enable operation a CST master sends every
        cycle while enabled (the plant's per-RPDO fast path)."""
        return cw == CW_ENABLE_OPERATION and self.state == State.OPERATION_ENABLED and not self._bit7

    def controlword(self, cw: int) -> list[int]:
        """Apply one controlword; returns the transitions taken ([] if none)."""
        rising7 = bool(cw & 0x80) and not self._bit7
        self._bit7 = bool(cw & 0x80)
        s = self.state
        if cw & 0x80:
            if rising7 and s == State.FAULT:
                self.state = State.SWITCH_ON_DISABLED
                self.fault_code = 0
                return [15]
            return []
        if s in (State.FAULT, State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
            return []
        if cw & 0x02 == 0:                       # disable voltage
            if s in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
                     State.QUICK_STOP_ACTIVE):
                self.state = State.SWITCH_ON_DISABLED
                return [{State.READY_TO_SWITCH_ON: 7, State.SWITCHED_ON: 10,
                         State.OPERATION_ENABLED: 9, State.QUICK_STOP_ACTIVE: 12}[s]]
            return []
        if cw & 0x06 == 0x02:                    # quick stop
            if s in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON):
                self.state = State.SWITCH_ON_DISABLED
                return [7 if s == State.READY_TO_SWITCH_ON else 10]
            if s == State.OPERATION_ENABLED:
                self.state = State.QUICK_STOP_ACTIVE
                return [11]
            return []
        if cw & 0x07 == 0x06:                    # shutdown
            if s in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON, State.OPERATION_ENABLED):
                self.state = State.READY_TO_SWITCH_ON
                return [{State.SWITCH_ON_DISABLED: 2, State.SWITCHED_ON: 6,
                         State.OPERATION_ENABLED: 8}[s]]
            return []
        if cw & 0x0F == 0x07:                    # switch on / disable operation
            if s == State.READY_TO_SWITCH_ON:
                self.state = State.SWITCHED_ON
                return [3]
            if s == State.OPERATION_ENABLED:
                self.state = State.SWITCHED_ON
                return [5]
            return []
        if cw & 0x0F == 0x0F:                    # enable operation
            if s == State.READY_TO_SWITCH_ON:
                self.state = State.OPERATION_ENABLED
                return [3, 4]
            if s == State.SWITCHED_ON:
                self.state = State.OPERATION_ENABLED
                return [4]
            if s == State.QUICK_STOP_ACTIVE:
                self.state = State.OPERATION_ENABLED
                return [16]
            return []
        return []

    def fault(self, code: int) -> list[int]:
        """A fault: torque off at once, Fault reaction active -> Fault (13, 14)."""
        if self.state == State.FAULT:
            return []
        self.fault_code = code
        self.state = State.FAULT
        return [13, 14]

    def on_sync(self) -> list[int]:
        """Per-SYNC housekeeping: a quick stop completes (12)."""
        if self.state == State.QUICK_STOP_ACTIVE:
            self.state = State.SWITCH_ON_DISABLED
            return [12]
        return []
