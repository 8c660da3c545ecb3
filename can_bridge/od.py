"""The object dictionaries of the arm's nodes: one table of named indices for both ends.

The stand-in devices (`plant_node`) build their dictionaries from `DRIVE`, `ENCODER` and
`BENCH`; the controller (`controller_node`) reads and writes the same names. Indices are
CiA 301 (communication) and CiA 402 (drive profile); 0x2000.. are the simulator's bench
services (node 0x20 only, absent on the real robot; see plant_node).
"""
from __future__ import annotations

from dataclasses import dataclass

from can_bridge import codec

# CiA 301 communication objects
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
PRODUCER_HEARTBEAT = 0x1017

# CiA 402 drive objects
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
MOTOR_RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077

# bench services of the simulator (node 0x20)
BENCH_COMMAND = 0x2000      # write 1: reset the FMU to x0
BENCH_X0 = 0x2001           # six float64
BENCH_TRUTH_STREAM = 0x2002
BENCH_SETPOINT_TIMING = 0x2003
BENCH_FMU_TIME = 0x2004
BENCH_STEPS = 0x2005
BENCH_MISSED_SETPOINTS = 0x2006
BENCH_PERIOD = 0x2007
BENCH_SETPOINTS_RECEIVED = 0x2008
BENCH_BAD_FRAMES = 0x2009

BENCH_RESET = 1             # value of BENCH_COMMAND

DEVICE_TYPE_DRIVE = 0x00020192      # CiA 402 drive, servo
DEVICE_TYPE_ENCODER = 0x00010196    # CiA 406 encoder, single turn
DEVICE_TYPE_BENCH = 0

# CiA 301 SDO abort codes used here
ABORT_READ_ONLY = 0x06010002
ABORT_LENGTH = 0x06070010
ABORT_VALUE_RANGE = 0x06090030


@dataclass(frozen=True)
class Entry:
    index: int
    name: str
    data_type: str      # canopen.objectdictionary.datatypes name, e.g. "UNSIGNED16"
    access: str
    default: object = None


_COMMON = (
    Entry(ERROR_REGISTER, "Error register", "UNSIGNED8", "ro", 0),
)

DRIVE = (
    Entry(DEVICE_TYPE, "Device type", "UNSIGNED32", "ro", DEVICE_TYPE_DRIVE),
    *_COMMON,
    Entry(ERROR_CODE, "Error code", "UNSIGNED16", "ro", 0),
    Entry(CONTROLWORD, "Controlword", "UNSIGNED16", "rw", 0),
    Entry(STATUSWORD, "Statusword", "UNSIGNED16", "ro", 0),
    Entry(MODES_OF_OPERATION, "Modes of operation", "INTEGER8", "rw", 0),
    Entry(MODES_OF_OPERATION_DISPLAY, "Modes of operation display", "INTEGER8", "ro", 0),
    Entry(TARGET_TORQUE, "Target torque", "INTEGER16", "rw", 0),
    Entry(MAX_TORQUE, "Max torque", "UNSIGNED16", "rw", codec.TORQUE_LIMIT_PERMILLE),
    Entry(MOTOR_RATED_TORQUE, "Motor rated torque", "UNSIGNED32", "ro", codec.RATED_TORQUE_MNM),
    Entry(TORQUE_ACTUAL, "Torque actual value", "INTEGER16", "ro", 0),
)

ENCODER = (
    Entry(DEVICE_TYPE, "Device type", "UNSIGNED32", "ro", DEVICE_TYPE_ENCODER),
    *_COMMON,
)

BENCH = (
    Entry(DEVICE_TYPE, "Device type", "UNSIGNED32", "ro", DEVICE_TYPE_BENCH),
    *_COMMON,
    Entry(BENCH_COMMAND, "Bench command", "UNSIGNED8", "rw", 0),
    Entry(BENCH_X0, "Start state x0", "DOMAIN", "rw"),
    Entry(BENCH_TRUTH_STREAM, "Truth stream", "UNSIGNED8", "rw", 0),
    Entry(BENCH_SETPOINT_TIMING, "Setpoint timing", "UNSIGNED8", "rw", 0),
    Entry(BENCH_FMU_TIME, "FMU time", "REAL64", "ro", 0.0),
    Entry(BENCH_STEPS, "Steps since reset", "UNSIGNED32", "ro", 0),
    Entry(BENCH_MISSED_SETPOINTS, "Missed setpoints", "UNSIGNED32", "ro", 0),
    Entry(BENCH_PERIOD, "Control period", "REAL64", "ro", 0.0),
    Entry(BENCH_SETPOINTS_RECEIVED, "Setpoints received", "UNSIGNED32", "ro", 0),
    Entry(BENCH_BAD_FRAMES, "Bad frames", "UNSIGNED32", "ro", 0),
)


def build(entries, heartbeat_ms: int):
    """A canopen ObjectDictionary of `entries` plus the producer heartbeat time."""
    from canopen import objectdictionary as odm
    from canopen.objectdictionary import datatypes

    od = odm.ObjectDictionary()
    for e in (*entries, Entry(PRODUCER_HEARTBEAT, "Producer heartbeat time", "UNSIGNED16", "rw",
                              heartbeat_ms)):
        v = odm.ODVariable(e.name, e.index, 0)
        v.data_type, v.access_type = getattr(datatypes, e.data_type), e.access
        if e.default is not None:
            v.default = e.default
        od.add_object(v)
    return od
