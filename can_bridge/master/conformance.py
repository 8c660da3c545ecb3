"""What the controller checks of each drive at connect(), through the standard objects, so
a real drive that is mis-configured is refused before the first trial:

    0x1000      device type: a CiA 402 device (low 16 bits 402)
    0x1018      identity (mandatory in CiA 301): vendor id and, if present, product code,
                revision and serial number, returned for the session's records
    0x6502      supported drive modes: cyclic synchronous torque (bit 9)
    0x1400:1/2  RPDO1 valid, on CAN id 0x200 + node, synchronous or event-driven
    0x1600      RPDO1 mapping = controlword 0x6040 + target torque 0x6071 (16 bits each)
    0x1800:1/2  TPDO1 valid, on CAN id 0x180 + node, transmission type 1 (every SYNC:
                the drives' frames close each step's burst)
    0x1A00      TPDO1 mapping = statusword 0x6041 + torque actual 0x6077 (16 bits each)

Nothing is written here: a drive whose mapping the controller cannot use is refused with
a `DriveError` naming the object, never silently reconfigured.
"""
from __future__ import annotations

from typing import Callable, Iterable, NamedTuple

from can_bridge.wire import codec, od
from can_bridge.master.cia402_master import DriveError

Read = Callable[..., int]   # ControllerNode.sdo_read(node, index, sub, fmt=...)


class Identity(NamedTuple):
    """0x1018 of one device (None: a sub-index the device does not have)."""
    vendor: int
    product: int | None
    revision: int | None
    serial: int | None


def _layout(entries: tuple) -> str:
    if not entries:
        return "nothing"
    return " + ".join(f"0x{e >> 16:04X}:{e >> 8 & 0xFF:02X} ({e & 0xFF} bits)" for e in entries)


def _check_pdo(read: Read, node: int, what: str, comm: int, mapping: int, can_id: int,
               layout: tuple, tx: bool) -> None:
    cob = read(node, comm, 1, fmt="<I")
    if cob & od.PDO_INVALID:
        raise DriveError(f"drive {node}: {what} COB-ID 0x{comm:04X}:1 = 0x{cob:08X} is not valid "
                         "(bit 31): expected the PDO enabled")
    if cob & 0x3FFFFFFF != can_id:
        raise DriveError(f"drive {node}: {what} COB-ID 0x{comm:04X}:1 = 0x{cob:08X}, expected CAN "
                         f"id 0x{can_id:03X} (11-bit, predefined connection set)")
    ttype = read(node, comm, 2, fmt="<B")
    if tx and ttype != od.SYNC_EVERY:
        raise DriveError(f"drive {node}: {what} transmission type 0x{comm:04X}:2 = {ttype}, "
                         "expected 1 (synchronous, every SYNC)")
    if not tx and 240 < ttype < 254:
        raise DriveError(f"drive {node}: {what} transmission type 0x{comm:04X}:2 = {ttype}, "
                         "expected 0-240 (synchronous) or 254/255 (event-driven)")
    n = read(node, mapping, 0, fmt="<B")
    entries = tuple(read(node, mapping, k, fmt="<I") for k in range(1, n + 1))
    if entries != layout:
        raise DriveError(f"drive {node}: {what} mapping 0x{mapping:04X} = {_layout(entries)}, "
                         f"expected {_layout(layout)}")


def check_drive(read: Read, node: int) -> Identity:
    """Check one drive (see the module docstring); its identity, or DriveError."""
    device_type = read(node, od.DEVICE_TYPE, fmt="<I")
    if device_type & 0xFFFF != od.PROFILE_DRIVE:
        raise DriveError(f"drive {node}: device type 0x1000 = 0x{device_type:08X}, expected a "
                         f"CiA {od.PROFILE_DRIVE} drive (low 16 bits 0x{od.PROFILE_DRIVE:04X})")
    n = read(node, od.IDENTITY, 0, fmt="<B")
    if n < 1:
        raise DriveError(f"drive {node}: identity 0x1018:0 = {n}, expected at least the vendor "
                         "id (sub-index 1)")
    ident = Identity(*(read(node, od.IDENTITY, k, fmt="<I") if k <= n else None
                       for k in range(1, 5)))
    modes = read(node, od.SUPPORTED_DRIVE_MODES, fmt="<I")
    if not modes & od.SUPPORTED_CST:
        raise DriveError(f"drive {node}: supported drive modes 0x6502 = 0x{modes:08X}, expected "
                         "cyclic synchronous torque (bit 9)")
    _check_pdo(read, node, "RPDO1", od.RPDO1_COMMUNICATION, od.RPDO1_MAPPING,
               codec.RPDO1_BASE + node, od.RPDO1_LAYOUT, tx=False)
    _check_pdo(read, node, "TPDO1", od.TPDO1_COMMUNICATION, od.TPDO1_MAPPING,
               codec.TPDO1_BASE + node, od.TPDO1_LAYOUT, tx=True)
    return ident


def check_drives(read: Read, nodes: Iterable[int]) -> dict[int, Identity]:
    """check_drive for every node: {node: identity}."""
    return {n: check_drive(read, n) for n in nodes}
