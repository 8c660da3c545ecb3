"""The object dictionaries of the arm's nodes: one table for the stand-ins, the controller
and the EDS files.

The stand-in devices (`plant_node`) build their dictionaries from `DRIVE`, `ENCODER` and
`BENCH` (`build`); the controller (`controller_node`, `conformance`) reads and writes the
same names; the EDS files beside this module (CiA 306: `drive.eds`, `encoder.eds`,
`bench.eds`, loadable by any CANopen master, e.g. `network.add_node(1, eds_path("drive"))`)
are generated from the same tables (`eds_text`). Indices are CiA 301 (communication), CiA
402 (drive profile); 0x2000.. are manufacturer objects: the simulator's bench services (node
0x20 only, absent on the real robot) and the encoder board's mapped reading.

    python -m can_bridge.wire.od            # rewrite the EDS files from these tables
    python -m can_bridge.wire.od --check    # exit 1 if a shipped EDS file is not up to date
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from can_bridge.wire import codec
from can_bridge.device.cia402 import MODE_CST, STATUS_PATTERN, SW_REMOTE, State

# CiA 301 communication objects
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
ERROR_HISTORY = 0x1003           # sub 0: number of errors (write 0: clear), sub 1: newest code
SYNC_COB_ID = 0x1005
COMMUNICATION_CYCLE = 0x1006     # us; SYNC and RPDO monitoring (0: SYNC not periodic)
DEVICE_NAME = 0x1008
HARDWARE_VERSION = 0x1009
SOFTWARE_VERSION = 0x100A
EMCY_COB_ID = 0x1014
CONSUMER_HEARTBEAT = 0x1016      # sub 1: (node id << 16) | time in ms (0: not monitored)
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018                # sub 1 vendor id, 2 product code, 3 revision, 4 serial number
SYNC_OVERFLOW = 0x1019           # SYNC counter overflow value
RPDO1_COMMUNICATION = 0x1400     # sub 1 COB-ID (bit 31: PDO not valid), sub 2 transmission type
RPDO1_MAPPING = 0x1600           # sub 0 number of mapped objects, sub n index << 16 | sub << 8 | bits
TPDO1_COMMUNICATION = 0x1800
TPDO1_MAPPING = 0x1A00

# CiA 402 drive objects
ABORT_CONNECTION_OPTION = 0x6007
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064         # the joint angle in encoder counts (2 pi / 4096 rad), multi-turn
VELOCITY_ACTUAL = 0x606C         # the joint velocity in counts per second
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
MOTOR_RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
SUPPORTED_DRIVE_MODES = 0x6502   # bit 9: cyclic synchronous torque

# the encoder board's reading, mapped into its TPDO1 (manufacturer objects)
ENCODER_WORD = 0x2100            # the AS5045's 18-bit SSI word of the last sample (codec)
ENCODER_COUNTER = 0x2101         # the SYNC counter that sample answered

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
BENCH_RESET_AVAILABLE = 0x200A   # 1: the bench resets the FMU (0x2000); 0: it refuses (a robot)

BENCH_RESET = 1             # value of BENCH_COMMAND: reset the FMU to x0 (a trial starts)
BENCH_MARK = 2              # ... a trial starts where the arm is (no reset; homed by the controller)

DEVICE_TYPE_DRIVE = 0x00020192      # CiA 402 drive, servo
DEVICE_TYPE_ENCODER = 0x00010196    # CiA 406 encoder, single turn
DEVICE_TYPE_BENCH = 0
PROFILE_DRIVE = 402                 # low 16 bits of 0x1000

# identity 0x1018: no CiA-assigned vendor id, so the stand-ins impersonate no manufacturer
VENDOR_ID = 0x00000000
VENDOR_NAME = "hil-oc (simulated devices)"
PRODUCT_DRIVE = 0x00000402
PRODUCT_ENCODER = 0x00005045
PRODUCT_BENCH = 0x00000020
REVISION = 0x00010000               # major 1, minor 0
SERIAL_BASE = 0x00010000            # serial number = SERIAL_BASE + node id
SOFTWARE_VERSION_TEXT = "hil-oc can_bridge 1.0"
HEARTBEAT_MS = 200                  # 0x1017 default (PlantNode's heartbeat_ms default)

# PDO COB-ID bits (CiA 301)
PDO_INVALID = 1 << 31
PDO_NO_RTR = 1 << 30
PDO_EXTENDED = 1 << 29
SUPPORTED_CST = 1 << 9              # 0x6502 bit of mode 10
ERROR_HISTORY_DEPTH = 8


def mapping(index: int, sub: int, bits: int) -> int:
    """A PDO mapping entry (CiA 301): index << 16 | sub-index << 8 | length in bits."""
    return index << 16 | sub << 8 | bits


# The only layouts the stand-ins can honour (the hot path's struct codec, codec.py).
RPDO1_LAYOUT = (mapping(CONTROLWORD, 0, 16), mapping(TARGET_TORQUE, 0, 16))
TPDO1_LAYOUT = (mapping(STATUSWORD, 0, 16), mapping(TORQUE_ACTUAL, 0, 16))
ENCODER_TPDO1_LAYOUT = (mapping(ENCODER_WORD, 0, 24), mapping(ENCODER_COUNTER, 0, 8))
SYNC_EVERY = 1                      # transmission type: synchronous, every SYNC

# CiA 301 SDO abort codes
ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001          # client command specifier unknown (block transfers)
ABORT_UNSUPPORTED = 0x06010000      # unsupported access (remap while the PDO is valid)
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_MAP_LENGTH = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE_RANGE = 0x06090030
ABORT_GENERAL = 0x08000000
ABORT_DEVICE_STATE = 0x08000022
ABORT_NO_DATA = 0x08000024


def error_register(code: int) -> int:
    """0x1001 (and the EMCY register byte) while the error `code` is active: generic
    error, plus communication error for the 0x81xx/0x82xx monitoring codes."""
    if code == 0:
        return 0
    return 0x01 | (0x10 if code >> 12 == 0x8 else 0)


@dataclass(frozen=True)
class Entry:
    """One variable: an object of its own (`group` None) or one sub-index of an ARRAY or
    RECORD (`group` = (name of that object, "ARRAY" | "RECORD"); its sub 0 is a member too)."""
    index: int
    name: str
    data_type: str      # canopen.objectdictionary.datatypes name, e.g. "UNSIGNED16"
    access: str         # CiA 306 AccessType: "ro", "rw", "const"
    default: object = None
    sub: int = 0
    group: Optional[tuple] = None
    pdo: bool = False                 # PDO-mappable (EDS PDOMapping)
    node_relative: bool = False       # the default is $NODEID + `default`
    accepts: Optional[tuple] = None   # the only values a write may set (else 0x06090030)

    def value(self, node_id: int):
        """The default on node `node_id`."""
        return self.default + node_id if self.node_relative else self.default


def _var(index, name, data_type, access, default=None, **kw) -> tuple:
    return (Entry(index, name, data_type, access, default, **kw),)


def _group(index, name, kind, *subs) -> tuple:
    """An ARRAY or RECORD; `subs` are (name, data_type, access, default[, options]) from sub 0."""
    return tuple(Entry(index, s[0], s[1], s[2], s[3], sub=k, group=(name, kind),
                       **(s[4] if len(s) > 4 else {}))
                 for k, s in enumerate(subs))


def _communication(device_type: int, product: int, name: str) -> tuple:
    """What every node here has: CiA 301 device type, error register, SYNC consumer,
    strings, EMCY, heartbeat producer, identity."""
    return (
        *_var(DEVICE_TYPE, "Device type", "UNSIGNED32", "ro", device_type),
        *_var(ERROR_REGISTER, "Error register", "UNSIGNED8", "ro", 0),
        *_var(SYNC_COB_ID, "COB-ID SYNC", "UNSIGNED32", "rw", codec.SYNC_ID,
              accepts=(codec.SYNC_ID,)),
        *_var(DEVICE_NAME, "Manufacturer device name", "VISIBLE_STRING", "const", name),
        *_var(HARDWARE_VERSION, "Manufacturer hardware version", "VISIBLE_STRING", "const",
              "simulated"),
        *_var(SOFTWARE_VERSION, "Manufacturer software version", "VISIBLE_STRING", "const",
              SOFTWARE_VERSION_TEXT),
        *_var(EMCY_COB_ID, "COB-ID EMCY", "UNSIGNED32", "ro", codec.EMCY_BASE, node_relative=True),
        *_var(PRODUCER_HEARTBEAT, "Producer heartbeat time", "UNSIGNED16", "rw", HEARTBEAT_MS),
        *_group(IDENTITY, "Identity object", "RECORD",
                ("Highest sub-index supported", "UNSIGNED8", "ro", 4),
                ("Vendor-ID", "UNSIGNED32", "ro", VENDOR_ID),
                ("Product code", "UNSIGNED32", "ro", product),
                ("Revision number", "UNSIGNED32", "ro", REVISION),
                ("Serial number", "UNSIGNED32", "ro", SERIAL_BASE, {"node_relative": True})),
        *_var(SYNC_OVERFLOW, "Synchronous counter overflow value", "UNSIGNED8", "ro",
              codec.SYNC_COUNTER_MAX),
    )


def _pdo(index: int, what: str, cob: int, access: str) -> tuple:
    return _group(index, f"{what} communication parameter", "RECORD",
                  ("Highest sub-index supported", "UNSIGNED8", "ro", 2),
                  (f"COB-ID used by {what[:4]}", "UNSIGNED32", access, cob, {"node_relative": True}),
                  ("Transmission type", "UNSIGNED8", access, SYNC_EVERY))


def _map(index: int, what: str, layout: tuple, access: str) -> tuple:
    return _group(index, f"{what} mapping parameter", "RECORD",
                  ("Number of mapped objects", "UNSIGNED8", access, len(layout)),
                  *((f"Mapped object {k + 1}", "UNSIGNED32", access, m) for k, m in enumerate(layout)))


def _sorted(*entries) -> tuple:
    return tuple(sorted(entries, key=lambda e: (e.index, e.sub)))


# statusword after power-on: Switch on disabled (reached on its own), remote
_STATUSWORD_BOOT = STATUS_PATTERN[State.SWITCH_ON_DISABLED] | SW_REMOTE

DRIVE = _sorted(
    *_communication(DEVICE_TYPE_DRIVE, PRODUCT_DRIVE, "hil-oc CiA 402 drive (EPOS4-like stand-in)"),
    *_group(ERROR_HISTORY, "Pre-defined error field", "ARRAY",
            ("Number of errors", "UNSIGNED8", "rw", 0),
            *((f"Standard error field {k}", "UNSIGNED32", "ro", 0)
              for k in range(1, ERROR_HISTORY_DEPTH + 1))),
    *_var(COMMUNICATION_CYCLE, "Communication cycle period", "UNSIGNED32", "rw", 0),
    *_group(CONSUMER_HEARTBEAT, "Consumer heartbeat time", "ARRAY",
            ("Highest sub-index supported", "UNSIGNED8", "ro", 1),
            ("Consumer heartbeat time 1", "UNSIGNED32", "rw", 0)),
    *_pdo(RPDO1_COMMUNICATION, "RPDO1", codec.RPDO1_BASE, "rw"),
    *_map(RPDO1_MAPPING, "RPDO1", RPDO1_LAYOUT, "rw"),
    *_pdo(TPDO1_COMMUNICATION, "TPDO1", PDO_NO_RTR | codec.TPDO1_BASE, "rw"),
    *_map(TPDO1_MAPPING, "TPDO1", TPDO1_LAYOUT, "rw"),
    *_var(ABORT_CONNECTION_OPTION, "Abort connection option code", "INTEGER16", "rw", 1,
          accepts=(1,)),                       # 1: fault, what the watchdogs do
    *_var(ERROR_CODE, "Error code", "UNSIGNED16", "ro", 0),
    *_var(CONTROLWORD, "Controlword", "UNSIGNED16", "rw", 0, pdo=True),
    *_var(STATUSWORD, "Statusword", "UNSIGNED16", "ro", _STATUSWORD_BOOT, pdo=True),
    *_var(QUICK_STOP_OPTION, "Quick stop option code", "INTEGER16", "rw", 2, accepts=(2,)),
    *_var(MODES_OF_OPERATION, "Modes of operation", "INTEGER8", "rw", 0,
          accepts=(0, MODE_CST)),
    *_var(MODES_OF_OPERATION_DISPLAY, "Modes of operation display", "INTEGER8", "ro", 0),
    *_var(POSITION_ACTUAL, "Position actual value", "INTEGER32", "ro", 0),
    *_var(VELOCITY_ACTUAL, "Velocity actual value", "INTEGER32", "ro", 0),
    *_var(TARGET_TORQUE, "Target torque", "INTEGER16", "rw", 0, pdo=True),
    *_var(MAX_TORQUE, "Max torque", "UNSIGNED16", "rw", codec.TORQUE_LIMIT_PERMILLE),
    *_var(MOTOR_RATED_TORQUE, "Motor rated torque", "UNSIGNED32", "ro", codec.RATED_TORQUE_MNM),
    *_var(TORQUE_ACTUAL, "Torque actual value", "INTEGER16", "ro", 0, pdo=True),
    *_var(SUPPORTED_DRIVE_MODES, "Supported drive modes", "UNSIGNED32", "ro", SUPPORTED_CST),
)

ENCODER = _sorted(
    *_communication(DEVICE_TYPE_ENCODER, PRODUCT_ENCODER, "hil-oc AS5045 encoder board (stand-in)"),
    *_pdo(TPDO1_COMMUNICATION, "TPDO1", PDO_NO_RTR | codec.TPDO1_BASE, "ro"),
    *_map(TPDO1_MAPPING, "TPDO1", ENCODER_TPDO1_LAYOUT, "ro"),   # fixed firmware
    *_var(ENCODER_WORD, "AS5045 SSI word", "UNSIGNED24", "ro", 0, pdo=True),
    *_var(ENCODER_COUNTER, "SYNC counter answered", "UNSIGNED8", "ro", 0, pdo=True),
)

BENCH = _sorted(
    *_communication(DEVICE_TYPE_BENCH, PRODUCT_BENCH, "hil-oc bench node (simulator services)"),
    *_var(BENCH_COMMAND, "Bench command", "UNSIGNED8", "rw", 0),
    *_var(BENCH_X0, "Start state x0", "DOMAIN", "rw"),
    *_var(BENCH_TRUTH_STREAM, "Truth stream", "UNSIGNED8", "rw", 0),
    *_var(BENCH_SETPOINT_TIMING, "Setpoint timing", "UNSIGNED8", "rw", 0),
    *_var(BENCH_FMU_TIME, "FMU time", "REAL64", "ro", 0.0),
    *_var(BENCH_STEPS, "Steps since reset", "UNSIGNED32", "ro", 0),
    *_var(BENCH_MISSED_SETPOINTS, "Missed setpoints", "UNSIGNED32", "ro", 0),
    *_var(BENCH_PERIOD, "Control period", "REAL64", "ro", 0.0),
    *_var(BENCH_SETPOINTS_RECEIVED, "Setpoints received", "UNSIGNED32", "ro", 0),
    *_var(BENCH_BAD_FRAMES, "Bad frames", "UNSIGNED32", "ro", 0),
    *_var(BENCH_RESET_AVAILABLE, "Reset available", "UNSIGNED8", "ro", 1),
)


@dataclass(frozen=True)
class Device:
    """One kind of node: its dictionary and what its EDS file says about it."""
    kind: str              # "drive", "encoder", "bench": also the EDS file's stem
    entries: tuple
    product_name: str
    nodes: tuple
    rx_pdos: int
    tx_pdos: int
    granularity: int       # CiA 306: 0 = mapping fixed, 8 = remappable in whole bytes
    notes: tuple = ()

    @property
    def eds_file(self) -> str:
        return f"{self.kind}.eds"


DEVICES = {
    "drive": Device("drive", DRIVE, "hil-oc CiA 402 drive (stand-in)", codec.DRIVE_NODES, 1, 1, 8, (
        "Cyclic synchronous torque (mode 10) only; RPDO1 = controlword 0x6040 + target torque",
        "0x6071, TPDO1 = statusword 0x6041 + torque actual 0x6077 (16 bits each); other",
        "mappings are refused. 0x6064: joint angle in AS5045 counts (2 pi / 4096 rad),",
        "multi-turn; 0x606C: joint velocity in counts per second. Torque unit: per mille",
        "of 0x6076 = 100 mN m.")),
    "encoder": Device("encoder", ENCODER, "hil-oc AS5045 encoder board (stand-in)",
                      codec.ENCODER_NODES, 0, 1, 0, (
        "TPDO1 on every SYNC: 0x2100 the AS5045 18-bit SSI word (bits 0-17, D11 first),",
        "0x2101 the SYNC counter answered (a SYNC without a counter: the board counts on",
        "from the last counter it heard, 1..0x1019).",)),
    "bench": Device("bench", BENCH, "hil-oc bench node (simulator only)", (codec.BENCH_NODE,),
                    0, 0, 0, ("The simulator's services (docs/can.md); absent on the real robot.",)),
}


def device(node: int) -> Device:
    """The kind of device at node id `node`."""
    for d in DEVICES.values():
        if node in d.nodes:
            return d
    raise KeyError(f"node 0x{node:02X}: no device of the arm bus has this node id")


def table(entries) -> dict[int, dict[int, Entry]]:
    """{index: {sub-index: Entry}}: what exists (the SDO server answers nothing else)."""
    out: dict[int, dict[int, Entry]] = {}
    for e in entries:
        out.setdefault(e.index, {})[e.sub] = e
    return out


def build(entries, heartbeat_ms: int = HEARTBEAT_MS, node_id: int = 0):
    """A canopen ObjectDictionary of `entries` on node `node_id` (producer heartbeat time
    `heartbeat_ms`)."""
    from canopen import objectdictionary as odm
    from canopen.objectdictionary import datatypes

    od = odm.ObjectDictionary()
    groups: dict[int, object] = {}
    for e in entries:
        v = odm.ODVariable(e.name, e.index, e.sub)
        v.data_type, v.access_type = getattr(datatypes, e.data_type), e.access
        v.pdo_mappable = e.pdo
        default = heartbeat_ms if e.index == PRODUCER_HEARTBEAT else e.value(node_id)
        if default is not None:
            v.default = default
        if e.group is None:
            od.add_object(v)
            continue
        g = groups.get(e.index)
        if g is None:
            name, kind = e.group
            g = groups[e.index] = (odm.ODArray if kind == "ARRAY" else odm.ODRecord)(name, e.index)
            od.add_object(g)
        g.add_member(v)
    return od


# ---------------------------------------------------------------------------- EDS (CiA 306)
_EDS_DATE = "12-15-2026"      # mm-dd-yyyy; fixed, so the files regenerate byte for byte
_EDS_TIME = "12:00PM"
_WIDTH = {"UNSIGNED8": 2, "UNSIGNED16": 4, "UNSIGNED24": 6, "UNSIGNED32": 8}


def _eds_default(e: Entry) -> Optional[str]:
    if e.default is None:
        return None
    if e.data_type == "VISIBLE_STRING":
        return str(e.default)
    if e.data_type.startswith("REAL"):
        return repr(float(e.default))
    if e.node_relative:
        return f"$NODEID+0x{e.default:X}"
    if e.data_type.startswith("INTEGER"):
        return str(int(e.default))
    return f"0x{int(e.default):0{_WIDTH.get(e.data_type, 2)}X}"


def _eds_variable(e: Entry, section: str) -> list:
    from canopen.objectdictionary import datatypes

    items = [("ParameterName", e.name), ("ObjectType", "0x7"),
             ("DataType", f"0x{getattr(datatypes, e.data_type):04X}"), ("AccessType", e.access)]
    default = _eds_default(e)
    if default is not None:
        items.append(("DefaultValue", default))
    items.append(("PDOMapping", "1" if e.pdo else "0"))
    return [(section, items)]


def eds_text(kind: str) -> str:
    """The EDS file (CiA 306) of the device `kind` ("drive", "encoder", "bench")."""
    dev = DEVICES[kind]
    sections: list = [
        ("FileInfo", [("FileName", dev.eds_file), ("FileVersion", "1"), ("FileRevision", "0"),
                      ("EDSVersion", "4.0"),
                      ("Description", f"{dev.product_name}, generated by python -m can_bridge.wire.od"),
                      ("CreationTime", _EDS_TIME), ("CreationDate", _EDS_DATE),
                      ("CreatedBy", "hil-oc"), ("ModificationTime", _EDS_TIME),
                      ("ModificationDate", _EDS_DATE), ("ModifiedBy", "hil-oc")]),
        ("DeviceInfo", [("VendorName", VENDOR_NAME), ("VendorNumber", f"0x{VENDOR_ID:08X}"),
                        ("ProductName", dev.product_name),
                        ("ProductNumber", f"0x{table(dev.entries)[IDENTITY][2].default:08X}"),
                        ("RevisionNumber", f"0x{REVISION:08X}"), ("OrderCode", f"hil-oc-{kind}"),
                        *((f"BaudRate_{r}", "1" if r == 1000 else "0")
                          for r in (10, 20, 50, 125, 250, 500, 800, 1000)),
                        ("SimpleBootUpMaster", "0"), ("SimpleBootUpSlave", "1"),
                        ("Granularity", str(dev.granularity)), ("DynamicChannelsSupported", "0"),
                        ("GroupMessaging", "0"), ("NrOfRXPDO", str(dev.rx_pdos)),
                        ("NrOfTXPDO", str(dev.tx_pdos)), ("LSS_Supported", "0")]),
        ("DummyUsage", [(f"Dummy{i:04d}", "0") for i in range(1, 8)]),
        ("Comments", [("Lines", str(len(dev.notes) + 1)),
                      ("Line1", "Generated from can_bridge/wire/od.py (python -m can_bridge.wire.od): do not edit."),
                      *((f"Line{i + 2}", line) for i, line in enumerate(dev.notes))]),
    ]
    objects = table(dev.entries)
    mandatory = [i for i in objects if i in (DEVICE_TYPE, ERROR_REGISTER, IDENTITY)]
    manufacturer = [i for i in objects if 0x2000 <= i < 0x6000]
    optional = [i for i in objects if i not in mandatory and i not in manufacturer]
    for title, indices in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                           ("ManufacturerObjects", manufacturer)):
        sections.append((title, [("SupportedObjects", str(len(indices))),
                                 *((str(k + 1), f"0x{i:04X}") for k, i in enumerate(indices))]))
        for i in indices:
            subs = objects[i]
            first = subs[min(subs)]
            if first.group is None:
                sections += _eds_variable(first, f"{i:04X}")
                continue
            name, group_kind = first.group
            sections.append((f"{i:04X}", [("ParameterName", name),
                                          ("ObjectType", "0x8" if group_kind == "ARRAY" else "0x9"),
                                          ("SubNumber", f"0x{len(subs):X}")]))
            for s in sorted(subs):
                sections += _eds_variable(subs[s], f"{i:04X}sub{s:X}")
    return "".join(f"[{name}]\n" + "".join(f"{k}={v}\n" for k, v in items) + "\n"
                   for name, items in sections)


def eds_path(kind: str) -> Path:
    """The shipped EDS file of the device `kind` (beside arm.dbc, in can_bridge/)."""
    return Path(__file__).resolve().parent.parent / DEVICES[kind].eds_file


def stale_eds() -> list[str]:
    """The shipped EDS files that differ from what these tables generate."""
    return [d.eds_file for kind, d in DEVICES.items()
            if not eds_path(kind).is_file() or eds_path(kind).read_text() != eds_text(kind)]


def main(argv: Optional[list] = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args not in ([], ["--check"]):
        print("usage: python -m can_bridge.wire.od [--check]", file=sys.stderr)
        return 2
    if args == ["--check"]:
        stale = stale_eds()
        for name in stale:
            print(f"can_bridge/{name}: not up to date with can_bridge/wire/od.py "
                  "(run python -m can_bridge.wire.od)", file=sys.stderr)
        return 1 if stale else 0
    for kind in DEVICES:
        eds_path(kind).write_text(eds_text(kind))
        print(eds_path(kind))
    return 0


if __name__ == "__main__":
    sys.exit(main())
