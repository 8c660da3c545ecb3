"""CiA 402 state machine of the stand-in drives: transitions, statusword, torque gating."""
from __future__ import annotations

import pytest

from can_bridge.device.cia402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET,
                               CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, MODE_CST,
                               STATUS_PATTERN, SW_FOLLOWS_COMMAND, SW_INTERNAL_LIMIT, Drive402,
                               State, state_from_statusword)

S = State


def drive(state=S.SWITCH_ON_DISABLED, mode=MODE_CST):
    d = Drive402()
    d.mode = mode
    d.state = state
    return d


def test_power_on_reaches_switch_on_disabled():
    d = Drive402()
    assert d.state == S.SWITCH_ON_DISABLED and d.mode == 0 and not d.torque_enabled


def test_enable_sequence_2_3_4():
    d = drive()
    assert d.controlword(CW_SHUTDOWN) == [2] and d.state == S.READY_TO_SWITCH_ON
    assert d.controlword(CW_SWITCH_ON) == [3] and d.state == S.SWITCHED_ON
    assert d.controlword(CW_ENABLE_OPERATION) == [4] and d.state == S.OPERATION_ENABLED
    assert d.torque_enabled
    assert d.controlword(CW_ENABLE_OPERATION) == []          # staying enabled


def test_enable_straight_from_ready_to_switch_on():
    d = drive(S.READY_TO_SWITCH_ON)
    assert d.controlword(CW_ENABLE_OPERATION) == [3, 4]


@pytest.mark.parametrize("start,cw,trans,end", [
    (S.OPERATION_ENABLED, CW_SWITCH_ON, [5], S.SWITCHED_ON),          # disable operation
    (S.SWITCHED_ON, CW_SHUTDOWN, [6], S.READY_TO_SWITCH_ON),
    (S.READY_TO_SWITCH_ON, CW_DISABLE_VOLTAGE, [7], S.SWITCH_ON_DISABLED),
    (S.READY_TO_SWITCH_ON, CW_QUICK_STOP, [7], S.SWITCH_ON_DISABLED),
    (S.OPERATION_ENABLED, CW_SHUTDOWN, [8], S.READY_TO_SWITCH_ON),
    (S.OPERATION_ENABLED, CW_DISABLE_VOLTAGE, [9], S.SWITCH_ON_DISABLED),
    (S.SWITCHED_ON, CW_DISABLE_VOLTAGE, [10], S.SWITCH_ON_DISABLED),
    (S.SWITCHED_ON, CW_QUICK_STOP, [10], S.SWITCH_ON_DISABLED),
    (S.OPERATION_ENABLED, CW_QUICK_STOP, [11], S.QUICK_STOP_ACTIVE),
    (S.QUICK_STOP_ACTIVE, CW_DISABLE_VOLTAGE, [12], S.SWITCH_ON_DISABLED),
    (S.QUICK_STOP_ACTIVE, CW_ENABLE_OPERATION, [16], S.OPERATION_ENABLED),
    (S.SWITCH_ON_DISABLED, CW_SWITCH_ON, [], S.SWITCH_ON_DISABLED),   # no jumping ahead
    (S.SWITCH_ON_DISABLED, CW_ENABLE_OPERATION, [], S.SWITCH_ON_DISABLED),
    (S.FAULT, CW_SHUTDOWN, [], S.FAULT),                              # only fault reset
])
def test_transitions(start, cw, trans, end):
    d = drive(start)
    assert d.controlword(cw) == trans
    assert d.state == end


def test_quick_stop_completes_at_the_next_sync():
    d = drive(S.OPERATION_ENABLED)
    d.controlword(CW_QUICK_STOP)
    assert not d.torque_enabled
    assert d.on_sync() == [12] and d.state == S.SWITCH_ON_DISABLED


def test_fault_and_fault_reset_on_rising_edge():
    d = drive(S.OPERATION_ENABLED)
    assert d.fault(0x8250) == [13, 14] and d.state == S.FAULT and not d.torque_enabled
    assert d.fault_code == 0x8250 and d.statusword() & 0x08
    assert d.fault(0x8100) == []                  # already in Fault
    d.controlword(CW_FAULT_RESET)                  # rising edge of bit 7 ...
    assert d.state == S.SWITCH_ON_DISABLED and d.fault_code == 0
    d.fault(1)
    assert d.controlword(CW_FAULT_RESET) == []    # ... bit 7 still high: no edge
    assert d.state == S.FAULT
    d.controlword(0)
    assert d.controlword(CW_FAULT_RESET) == [15]


def test_torque_only_in_operation_enabled_with_mode_10():
    d = drive(S.OPERATION_ENABLED, mode=0)
    assert not d.torque_enabled
    assert not d.statusword() & SW_FOLLOWS_COMMAND
    d.mode = MODE_CST
    assert d.torque_enabled and d.statusword() & SW_FOLLOWS_COMMAND
    d.internal_limit = True
    assert d.statusword() & SW_INTERNAL_LIMIT


@pytest.mark.parametrize("state", list(S))
def test_statusword_decodes_to_its_state(state):
    d = drive(state)
    assert state_from_statusword(d.statusword()) == state
    assert state_from_statusword(STATUS_PATTERN[state]) == state


def test_garbage_statusword_is_an_error():
    with pytest.raises(ValueError):
        state_from_statusword(0x0001)
