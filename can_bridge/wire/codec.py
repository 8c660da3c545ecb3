"""Frames of the arm bus: identifiers, scaling and a struct-based codec.

`can_bridge/arm.dbc` is the reference description of every frame; this module is
the hot path (struct packs and unpacks a 4-byte PDO in ~0.1-0.3 us, cantools in
~1-4 us). `tests/test_can_codec.py` checks every function here against the DBC
through cantools, on fixed and on hypothesis-random values.

Nodes (CANopen predefined connection set, 11-bit identifiers):

    drives    1, 2, 3          Maxon-EPOS4-like, CiA 402 cyclic synchronous torque (mode 10)
    encoders  0x11, 0x12, 0x13 one AS5045 per joint
    bench     0x20             the simulator's service node (absent on the real robot)

Scaling. Target torque 0x6071 and torque actual 0x6077 are int16 per mille of the
motor rated torque 0x6076 = RATED_TORQUE_MNM = 100 mN.m, so 1 per mille = 1e-4 N.m
and the torque box +-TORQUE_LIMIT = +-0.2 N.m is +-2000. The AS5045 angle is 12 bits,
4096 counts per revolution (COUNT = 2*pi/4096 rad).

AS5045 SSI word (18 bits, as the chip clocks it out MSB first), stored in bits 0..17
of a little-endian uint32 with the answered SYNC counter in bits 24..31:

    bit 17..6  D11..D0   angle
    bit 5      OCF       offset compensation finished (1 = ok)
    bit 4      COF       CORDIC overflow (1 = invalid)
    bit 3      LIN       linearity alarm (1 = invalid)
    bit 2      MagINC    magnet moving closer / field out of range with MagDEC
    bit 1      MagDEC    magnet moving away
    bit 0      PAR       even parity over bits 1..17

A reading is valid iff OCF = 1, COF = 0, LIN = 0 and the parity is even. MagINC and
MagDEC are reported, not judged (the datasheet allows both set in YELLOW mode).

Errors: a frame with an identifier this codec does not know or with the wrong length
raises `FrameError` (a `plants.errors.UserError`); encoding a value outside its range
raises `RangeError` (a `ValueError`): a torque outside the box is never put on the wire.
"""
from __future__ import annotations

import math
import struct
from typing import NamedTuple

from plants.errors import UserError
from plants.params import TORQUE_LIMIT

# ---------------------------------------------------------------------------- nodes, IDs
DRIVE_NODES = (1, 2, 3)
ENCODER_NODES = (0x11, 0x12, 0x13)
BENCH_NODE = 0x20
MASTER_NODE = 0x7F   # the controller's own node id: it produces a heartbeat the drives consume
N_JOINTS = 3

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
TPDO3_BASE = 0x380
SDO_TX_BASE = 0x580   # server -> client (responses)
SDO_RX_BASE = 0x600   # client -> server (requests)
HEARTBEAT_BASE = 0x700

DRIVE_TPDO_IDS = tuple(TPDO1_BASE + n for n in DRIVE_NODES)       # 0x181..0x183
DRIVE_RPDO_IDS = tuple(RPDO1_BASE + n for n in DRIVE_NODES)       # 0x201..0x203
ENCODER_IDS = tuple(TPDO1_BASE + n for n in ENCODER_NODES)        # 0x191..0x193
TRUTH_IDS = (TPDO1_BASE + BENCH_NODE, TPDO2_BASE + BENCH_NODE,     # 0x1A0, 0x2A0, 0x3A0
             TPDO3_BASE + BENCH_NODE)
ALL_NODES = DRIVE_NODES + ENCODER_NODES + (BENCH_NODE,)
SDO_NODES = DRIVE_NODES + ENCODER_NODES + (BENCH_NODE,)  # every node has an SDO server
EMCY_IDS = tuple(EMCY_BASE + n for n in ALL_NODES)
HEARTBEAT_IDS = tuple(HEARTBEAT_BASE + n for n in ALL_NODES)
MASTER_HEARTBEAT_ID = HEARTBEAT_BASE + MASTER_NODE

# NMT commands (CiA 301)
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
# NMT states as in heartbeats
NMT_BOOTUP = 0
NMT_STOPPED = 4
NMT_OPERATIONAL = 5
NMT_PREOP = 127

# ---------------------------------------------------------------------------- scaling
RATED_TORQUE_MNM = 100                     # 0x6076 motor rated torque, mN.m
TORQUE_UNIT = RATED_TORQUE_MNM * 1e-6      # N.m per per-mille step (1e-4)
TORQUE_LIMIT_PERMILLE = int(round(TORQUE_LIMIT / TORQUE_UNIT))   # 2000 for 0.2 N.m
COUNTS_PER_REV = 4096
COUNT = 2.0 * math.pi / COUNTS_PER_REV     # rad per encoder count
SYNC_COUNTER_MAX = 240                     # CiA 301 synchronous counter overflow value


def sync_counter(j: int) -> int:
    """Counter carried by the j-th SYNC of a run (j = 0, 1, ...): 1..240, wrapping."""
    return j % SYNC_COUNTER_MAX + 1


class FrameError(UserError):
    """A frame that is not what the bus description says (unknown ID, wrong length)."""


class RangeError(ValueError):
    """A value that does not fit its signal; it is never put on the wire."""


_U16 = struct.Struct("<H")
_PDO = struct.Struct("<Hh")       # controlword/statusword + torque
_U32 = struct.Struct("<I")
_FF = struct.Struct("<ff")
_EMCY = struct.Struct("<HB5s")

# Expected data length of every identifier on the bus (the DBC's lengths); SDO frames 8.
FRAME_LENGTHS: dict[int, int] = {NMT_ID: 2, SYNC_ID: 1}
for _n in ALL_NODES:
    FRAME_LENGTHS[EMCY_BASE + _n] = 8
    FRAME_LENGTHS[HEARTBEAT_BASE + _n] = 1
FRAME_LENGTHS[MASTER_HEARTBEAT_ID] = 1
for _i in DRIVE_TPDO_IDS + DRIVE_RPDO_IDS + ENCODER_IDS:
    FRAME_LENGTHS[_i] = 4
for _i in TRUTH_IDS:
    FRAME_LENGTHS[_i] = 8
for _n in SDO_NODES:
    FRAME_LENGTHS[SDO_TX_BASE + _n] = 8
    FRAME_LENGTHS[SDO_RX_BASE + _n] = 8
del _n, _i


def check_frame(arbitration_id: int, data: bytes) -> None:
    """Raise FrameError unless the identifier is on this bus and the length matches."""
    expected = FRAME_LENGTHS.get(arbitration_id)
    if expected is None:
        raise FrameError(f"CAN frame 0x{arbitration_id:03X}: identifier not on the arm bus")
    if len(data) != expected:
        raise FrameError(f"CAN frame 0x{arbitration_id:03X}: {len(data)} data bytes, "
                         f"expected {expected}")


def _length(name: str, data: bytes, n: int) -> None:
    if len(data) != n:
        raise FrameError(f"{name} frame: {len(data)} data bytes, expected {n}")


# ---------------------------------------------------------------------------- NMT, SYNC
def encode_nmt(command: int, node: int) -> bytes:
    if command not in (NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE,
                       NMT_RESET_COMMUNICATION):
        raise RangeError(f"NMT command {command!r}: not a CiA 301 command")
    if not 0 <= node <= 127:
        raise RangeError(f"NMT node id {node!r}: expected 0..127")
    return bytes((command, node))


def decode_nmt(data: bytes) -> tuple[int, int]:
    _length("NMT", data, 2)
    return data[0], data[1]


def encode_sync(counter: int) -> bytes:
    if not 1 <= counter <= SYNC_COUNTER_MAX:
        raise RangeError(f"SYNC counter {counter!r}: expected 1..{SYNC_COUNTER_MAX}")
    return bytes((counter,))


def decode_sync(data: bytes) -> int:
    _length("SYNC", data, 1)
    return data[0]


# ---------------------------------------------------------------------------- torque
def torque_to_permille(tau: float) -> int:
    """N.m -> per mille of 0x6076, rounded to nearest; refuses anything outside the box."""
    if not math.isfinite(tau):
        raise RangeError(f"torque {tau!r}: not a finite number")
    if abs(tau) > TORQUE_LIMIT * (1.0 + 1e-12):
        raise RangeError(f"torque {tau!r} N.m outside the box +-{TORQUE_LIMIT} N.m")
    p = math.floor(tau / TORQUE_UNIT + 0.5)
    # rounding can only reach the limit itself, never beyond it
    return max(-TORQUE_LIMIT_PERMILLE, min(TORQUE_LIMIT_PERMILLE, p))


def permille_to_torque(p: int) -> float:
    return p * TORQUE_UNIT


# ---------------------------------------------------------------------------- drive PDOs
def encode_rpdo(controlword: int, target_permille: int) -> bytes:
    """RPDO1 (controller -> drive): controlword 0x6040, target torque 0x6071 (per mille)."""
    if not 0 <= controlword <= 0xFFFF:
        raise RangeError(f"controlword {controlword!r}: expected 0..0xFFFF")
    if not -TORQUE_LIMIT_PERMILLE <= target_permille <= TORQUE_LIMIT_PERMILLE:
        raise RangeError(f"target torque {target_permille!r} per mille outside the box "
                         f"+-{TORQUE_LIMIT_PERMILLE}")
    return _PDO.pack(controlword, target_permille)


def decode_rpdo(data: bytes) -> tuple[int, int]:
    _length("RPDO1", data, 4)
    return _PDO.unpack(data)


def encode_tpdo(statusword: int, torque_permille: int) -> bytes:
    """TPDO1 (drive -> controller): statusword 0x6041, torque actual 0x6077 (per mille)."""
    if not 0 <= statusword <= 0xFFFF:
        raise RangeError(f"statusword {statusword!r}: expected 0..0xFFFF")
    if not -32768 <= torque_permille <= 32767:
        raise RangeError(f"torque actual {torque_permille!r}: not an int16")
    return _PDO.pack(statusword, torque_permille)


def decode_tpdo(data: bytes) -> tuple[int, int]:
    _length("TPDO1", data, 4)
    return _PDO.unpack(data)


# ---------------------------------------------------------------------------- AS5045
OCF = 1 << 5
COF = 1 << 4
LIN = 1 << 3
MAG_INC = 1 << 2
MAG_DEC = 1 << 1
PARITY = 1
WORD_MASK = (1 << 18) - 1
STATUS_MASK = OCF | COF | LIN | MAG_INC | MAG_DEC
PARITY_ERROR = 1 << 6      # flag in `EncoderReading.status` (not a bit of the SSI word)


def as5045_parity(word17: int) -> int:
    """Even-parity bit for the 17 bits D11..D0, OCF, COF, LIN, MagINC, MagDEC."""
    return word17.bit_count() & 1


def ssi_word(angle: int, ocf: bool = True, cof: bool = False, lin: bool = False,
             mag_inc: bool = False, mag_dec: bool = False) -> int:
    """The 18-bit SSI word of an AS5045 reading, parity included."""
    if not 0 <= angle < COUNTS_PER_REV:
        raise RangeError(f"AS5045 angle {angle!r}: expected 0..4095")
    w17 = (angle << 5) | (ocf << 4) | (cof << 3) | (lin << 2) | (mag_inc << 1) | int(mag_dec)
    return (w17 << 1) | as5045_parity(w17)


def ssi_parity_ok(word: int) -> bool:
    """True iff the 18-bit word has an even number of ones (bits 1..17 plus PAR)."""
    return (word & WORD_MASK).bit_count() & 1 == 0


def ssi_valid(word: int) -> bool:
    """OCF = 1, COF = 0, LIN = 0 and even parity: only then is the angle a measurement."""
    return (word & (OCF | COF | LIN)) == OCF and ssi_parity_ok(word)


def encode_encoder(word: int, counter: int) -> bytes:
    """Encoder frame: SSI word in bits 0..17, answered SYNC counter in bits 24..31."""
    if not 0 <= word <= WORD_MASK:
        raise RangeError(f"AS5045 word {word!r}: expected 18 bits")
    if not 0 <= counter <= 255:
        raise RangeError(f"SYNC counter {counter!r}: expected 0..255")
    return _U32.pack(word | (counter << 24))


def encoder_frame(angle: int, counter: int) -> bytes:
    """encode_encoder(ssi_word(angle), counter) of a good reading (OCF set, no alarm), for
    an angle already reduced to 0..4095 and a counter 0..255: the stand-in's per-SYNC path."""
    w17 = (angle << 5) | OCF >> 1
    return _U32.pack(((w17 << 1) | (w17.bit_count() & 1)) | (counter << 24))


class EncoderReading(NamedTuple):
    angle: int      # counts 0..4095
    status: int     # OCF|COF|LIN|MAG_INC|MAG_DEC bits as in the word, | PARITY_ERROR
    valid: bool
    counter: int    # SYNC counter answered


def decode_encoder(data: bytes) -> EncoderReading:
    _length("encoder", data, 4)
    return EncoderReading(*encoder_fields(data))


def encoder_fields(data: bytes) -> tuple[int, int, bool, int]:
    """decode_encoder's (angle, status, valid, counter) as a plain tuple, for a frame whose
    length the caller has checked (4): the controller's per-SYNC path. Valid: even parity,
    OCF set, COF and LIN clear."""
    (v,) = _U32.unpack(data)
    word = v & WORD_MASK
    status = word & STATUS_MASK
    parity_ok = word.bit_count() & 1 == 0
    if not parity_ok:
        status |= PARITY_ERROR
    return (word >> 6) & 0xFFF, status, parity_ok and (word & (OCF | COF | LIN)) == OCF, v >> 24


def angle_to_counts(q: float, offset: float = 0.0) -> int:
    """Joint angle (rad) -> AS5045 counts: round to nearest, modulo one turn."""
    return int(math.floor((q + offset) / COUNT + 0.5)) % COUNTS_PER_REV


# ---------------------------------------------------------------------------- bench truth
def encode_truth(q: float, qd: float) -> bytes:
    """Bench-only truth frame of one joint: q (rad), qd (rad/s) as float32 (finite)."""
    if not (math.isfinite(q) and math.isfinite(qd)):
        raise RangeError(f"truth ({q!r}, {qd!r}) is not finite")
    try:
        return _FF.pack(q, qd)
    except (OverflowError, struct.error) as exc:
        raise RangeError(f"truth ({q!r}, {qd!r}) does not fit float32") from exc


def decode_truth(data: bytes) -> tuple[float, float]:
    _length("bench truth", data, 8)
    return _FF.unpack(data)


# ---------------------------------------------------------------------------- EMCY, heartbeat
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_SYNC_TIMEOUT = 0x8100
EMCY_HEARTBEAT = 0x8130      # life guard / heartbeat consumer error
EMCY_INJECTED = 0x5000
EMCY_RESET = 0x0000


def encode_emcy(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    if not 0 <= code <= 0xFFFF or not 0 <= register <= 0xFF or len(manufacturer) > 5:
        raise RangeError(f"EMCY ({code!r}, {register!r}, {manufacturer!r}) out of range")
    return _EMCY.pack(code, register, manufacturer)


def decode_emcy(data: bytes) -> tuple[int, int, bytes]:
    _length("EMCY", data, 8)
    return _EMCY.unpack(data)


def encode_heartbeat(state: int, toggle: bool = False) -> bytes:
    if not 0 <= state <= 127:
        raise RangeError(f"NMT state {state!r}: expected 0..127")
    return bytes(((int(toggle) << 7) | state,))


def decode_heartbeat(data: bytes) -> int:
    _length("heartbeat", data, 1)
    return data[0] & 0x7F


def frame_bits(dlc: int, stuffing: bool = False) -> int:
    """Bits a CAN 2.0A data frame occupies on the bus, interframe space included:
    44 + 8 dlc + 3; with `stuffing`, the worst case of stuff bits on top."""
    bits = 47 + 8 * dlc
    if stuffing:
        bits += (34 + 8 * dlc - 1) // 4
    return bits


def step_bits(truth: bool = False, stuffing: bool = False) -> int:
    """Bus bits of one closed-loop step: SYNC, 3 encoders, 3 TPDO1, 3 RPDO1 (+ 3 truth)."""
    return (frame_bits(1, stuffing) + 9 * frame_bits(4, stuffing)
            + (3 * frame_bits(8, stuffing) if truth else 0))


def frame_name(arbitration_id: int) -> str:
    """A short human name for logs: 'SYNC', 'RPDO1[2]', 'ENC[1]', ..."""
    if arbitration_id == NMT_ID:
        return "NMT"
    if arbitration_id == SYNC_ID:
        return "SYNC"
    for kind, ids in (("TPDO1", DRIVE_TPDO_IDS), ("RPDO1", DRIVE_RPDO_IDS),
                      ("ENC", ENCODER_IDS), ("TRUTH", TRUTH_IDS)):
        if arbitration_id in ids:
            return f"{kind}[{ids.index(arbitration_id) + 1}]"
    base, node = arbitration_id & 0x780, arbitration_id & 0x7F
    names = {EMCY_BASE: "EMCY", SDO_TX_BASE: "SDO_TX", SDO_RX_BASE: "SDO_RX",
             HEARTBEAT_BASE: "HB"}
    if arbitration_id == MASTER_HEARTBEAT_ID:
        return "HB[master]"
    if base in names and node:
        return f"{names[base]}[0x{node:02X}]"
    return f"0x{arbitration_id:03X}"
