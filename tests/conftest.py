"""Shared test configuration: the `vcan` marker's skip rule and fixtures of the wire.

Tests marked `vcan` need a real SocketCAN vcan0. This kernel has none; run them inside
the User-Mode-Linux guest:

    ../shared/uml-vcan/run-in-uml-vcan.sh .venv/bin/python -m pytest --color=no -m vcan tests/

Elsewhere they are skipped with that reason.
"""
from __future__ import annotations

import itertools
import os

import pytest
from hypothesis import settings

# The same examples on every run: CI must not turn red on a machine's luck.
settings.register_profile("hil", derandomize=True, deadline=None, database=None)
settings.load_profile("hil")

_VCAN = os.environ.get("HIL_VCAN", "vcan0")
_counter = itertools.count()


def _vcan_reason() -> str | None:
    from can_bridge.wire.bus import vcan_available

    if vcan_available(_VCAN):
        return None
    return (f"no SocketCAN interface {_VCAN} on this machine; run inside "
            "../shared/uml-vcan/run-in-uml-vcan.sh")


def pytest_collection_modifyitems(config, items):
    vcan_items = [i for i in items if i.get_closest_marker("vcan")]
    if not vcan_items:
        return
    reason = _vcan_reason()
    if reason is None:
        return
    skip = pytest.mark.skip(reason=reason)
    for item in vcan_items:
        item.add_marker(skip)


@pytest.fixture
def vcan_channel() -> str:
    return _VCAN


@pytest.fixture
def virtual_bus() -> str:
    """A virtual bus spec of its own for each test (no cross-talk between tests)."""
    return f"virtual:test-{os.getpid()}-{next(_counter)}"


@pytest.fixture
def wire(virtual_bus):
    """A stand-in plant (thread) and a connected controller on a private virtual bus,
    the FMU reset to the demo's x0. Yields (plant, controller, bus spec)."""
    from can_bridge.master.controller_node import ControllerNode
    from plants.params import X0
    from can_bridge.device.plant_node import PlantNode

    plant = PlantNode(virtual_bus, x0=X0).start()
    ctl = ControllerNode(virtual_bus)
    try:
        ctl.connect(timeout=5.0)
        ctl.reset_plant(X0)
        yield plant, ctl, virtual_bus
    finally:
        ctl.close()
        plant.close()


def known_device_state(ctl) -> None:
    """Every drive in Switch on disabled, no fault, before a test uses a shared stand-in
    (a test that aborts or raises must not leave the next one a drive in Operation enabled
    or in Fault): fault reset where needed, then Disable voltage, checked by SDO."""
    from can_bridge.wire import od
    from can_bridge.device.cia402 import State, state_from_statusword
    from can_bridge.master.cia402_master import controlword

    for n in (1, 2, 3):
        if state_from_statusword(ctl.sdo_read(n, od.STATUSWORD)) == State.FAULT:
            ctl.sdo_write(n, od.CONTROLWORD, controlword(0x80))
    ctl.disable(safe=True)
    states = [state_from_statusword(ctl.sdo_read(n, od.STATUSWORD)) for n in (1, 2, 3)]
    assert states == [State.SWITCH_ON_DISABLED] * 3, states


@pytest.fixture
def device_state():
    """known_device_state, for fixtures that share a stand-in across tests."""
    return known_device_state



@pytest.fixture(autouse=True)
def _scheduling_restored():
    """`hil plant` and `hil loop` set their own process's scheduling (SCHED_FIFO where
    permitted), and a test that runs them in-process would leave the test process's main
    thread there: every later test that busy-waits then starves the host (a whole run hung
    so). Restored after each test."""
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):
        yield
        return
    yield
    try:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != old:
            os.sched_setscheduler(0, *old)
    except OSError:
        pass
