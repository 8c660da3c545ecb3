"""FMI-LS-BUS 1.0 CAN operations in Python (the importer's side; the FMU's is fmu/lsbus.c).

An operation: OP Code u32, Length u32 (the whole operation, header included), arguments;
little-endian, unpadded, back to back in one Rx_Data / Tx_Data value.

    transmit(id, data) -> bytes          CAN Transmit (0x10), standard id, no RTR
    operations(blob) -> [(op, bytes)]    every operation, as (OP Code, the whole operation)
    frames(blob) -> [(id, data)]         the CAN Transmit operations' frames, in order
"""
from __future__ import annotations

import struct

FORMAT_ERROR, CAN_TRANSMIT, CONFIRM, BUS_ERROR, CONFIGURATION, STATUS = 0x01, 0x10, 0x20, 0x31, 0x40, 0x41
ERROR_ACTIVE, ERROR_PASSIVE, BUS_OFF = 1, 2, 3
_HEAD = struct.Struct("<II")
_TRANSMIT = struct.Struct("<IIIBBH")     # 16 bytes, then the data
_BUS_ERROR = struct.Struct("<IIIBBB")    # 15 bytes


class FormatError(ValueError):
    """Bytes that are not a sequence of operations."""


def transmit(arb_id: int, data: bytes) -> bytes:
    return _TRANSMIT.pack(CAN_TRANSMIT, 16 + len(data), arb_id, 0, 0, len(data)) + data


def bus_error(arb_id: int, code: int, primary: bool, sender: bool) -> bytes:
    return _BUS_ERROR.pack(BUS_ERROR, 15, arb_id, code, 1 if primary else 2, 1 if sender else 0)


def confirm(arb_id: int) -> bytes:
    return struct.pack("<III", CONFIRM, 12, arb_id)


def operations(blob: bytes) -> list[tuple[int, bytes]]:
    out, pos, n = [], 0, len(blob)
    while pos < n:
        if n - pos < 8:
            raise FormatError(f"{n - pos} bytes at offset {pos}: shorter than an operation header")
        op, length = _HEAD.unpack_from(blob, pos)
        if length < 8 or pos + length > n:
            raise FormatError(f"operation 0x{op:02X} at offset {pos}: Length {length} does not fit")
        out.append((op, blob[pos:pos + length]))
        pos += length
    return out


def frames(blob: bytes) -> list[tuple[int, bytes]]:
    """The frames of the CAN Transmit operations (the hot path: no list of operations)."""
    out, pos, n = [], 0, len(blob)
    unpack = _TRANSMIT.unpack_from
    while pos < n:
        op, length = _HEAD.unpack_from(blob, pos)
        if length < 8 or pos + length > n:
            raise FormatError(f"operation 0x{op:02X} at offset {pos}: Length {length} does not fit")
        if op == CAN_TRANSMIT:
            _, _, arb_id, _, _, dl = unpack(blob, pos)
            out.append((arb_id, blob[pos + 16:pos + 16 + dl]))
        pos += length
    return out
