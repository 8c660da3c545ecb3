"""The three per-step channels of a session log in protobuf, encoded and decoded in bulk.

    /can/frames        hil_oc.CanFrames: the frames of one SYNC cycle (a batch starts at each
                       SYNC the controller sent; at most MAX_BATCH frames): per frame its time
                       (ns, one clock), identifier, flags (FLAG_*), DLC, and the data bytes of
                       all of them concatenated (DLC bytes each, at most 8; none if remote)
    /controller/step   hil_oc.ControllerStep: one step of the controller
    /plant/truth       hil_oc.PlantTruth: GROUND TRUTH from the FMU, never seen by the
                       controller (analysis only)

Foxglove and any protobuf reader decode them with the FileDescriptorSet stored as each
channel's schema (`file_descriptor_set()`). A trial is 4000 steps, ~40000 frames: encoded
one message at a time from Python that is about 1 s, so the encoding here is bulk. The
step and truth messages have a fixed layout (every field present, fixed-width types,
packed arrays of fixed length), so a whole trial is one numpy structured array whose rows
are the messages' bytes; the frame batches are a few joins each. Reading is the reverse
(`decode_fixed`, `decode_frames`); a message in any other valid protobuf layout (another
writer) is decoded by the protobuf library instead.
"""
from __future__ import annotations

from functools import lru_cache
import struct

import numpy as np

from can_bridge.wire.codec import SYNC_ID

PACKAGE = "hil_oc"
MAX_BATCH = 256

FLAG_TX, FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR = 1, 2, 4, 8

# (name, field number, protobuf type, count): count > 1 is a packed repeated field of that
# fixed length; the message layouts below depend on every field being fixed-width
STEP_FIELDS = (
    ("trial", 1, "fixed32", 1), ("j", 2, "fixed32", 1),
    ("x", 3, "double", 6),          # the controller's estimate (NaN: no measurement)
    ("dx", 4, "double", 6),         # x - the reference the policy tracked
    ("du", 5, "double", 3),         # the policy's update of the reference controls
    ("u", 6, "double", 3),          # the policy's output
    ("u_sent", 7, "double", 3),     # the setpoint sent, after the box (N m)
    ("compute_us", 8, "double", 1), # answer complete -> setpoints ready
    ("slack_us", 9, "double", 1),   # real time: deadline - sent
    ("policy_us", 10, "double", 1), # the policy call alone
    ("miss", 11, "bool", 1), ("enc_raw", 12, "sfixed32", 3), ("enc_valid", 13, "bool", 3),
    ("final", 14, "bool", 1),       # the step after the last setpoint (its state only)
)
TRUTH_FIELDS = (
    ("trial", 1, "fixed32", 1), ("j", 2, "fixed32", 1), ("q", 3, "double", 3),
    ("qd", 4, "double", 3), ("x_E", 5, "double", 1), ("y_E", 6, "double", 1),
)
FRAME_FIELDS = (   # variable lengths: not a fixed layout
    ("trial", 1, "fixed32", 1), ("t_ns", 2, "fixed64", 0), ("id", 3, "fixed32", 0),
    ("flags", 4, "uint32", 0), ("dlc", 5, "uint32", 0), ("data", 6, "bytes", 1),
)
MESSAGES = {"ControllerStep": STEP_FIELDS, "PlantTruth": TRUTH_FIELDS, "CanFrames": FRAME_FIELDS}
TOPICS = {"/can/frames": "CanFrames", "/controller/step": "ControllerStep",
          "/plant/truth": "PlantTruth"}

_NUMPY = {"double": "<f8", "fixed32": "<u4", "sfixed32": "<i4", "fixed64": "<u8", "bool": "u1"}
_WIRE = {"double": 1, "fixed64": 1, "fixed32": 5, "sfixed32": 5, "bool": 0, "uint32": 0, "bytes": 2}


# ---- schemas -------------------------------------------------------------------------------

@lru_cache(maxsize=1)
def file_descriptor_set() -> bytes:
    """The FileDescriptorSet of all three messages (the MCAP schema of each channel)."""
    from google.protobuf import descriptor_pb2 as d

    f = d.FileDescriptorProto(name="hil_oc.proto", package=PACKAGE, syntax="proto3")
    for name, fields in MESSAGES.items():
        m = f.message_type.add(name=name)
        for fname, number, ptype, count in fields:
            m.field.add(name=fname, number=number, json_name=fname,
                        type=getattr(d.FieldDescriptorProto, f"TYPE_{ptype.upper()}"),
                        label=(d.FieldDescriptorProto.LABEL_REPEATED if count != 1
                               else d.FieldDescriptorProto.LABEL_OPTIONAL))
    return d.FileDescriptorSet(file=[f]).SerializeToString()


def message_class(name: str):
    """The protobuf class of hil_oc.<name>, built from a FileDescriptorSet (by default ours;
    a log's own schema gives the class its writer declared)."""
    return _classes(file_descriptor_set())[name]


@lru_cache(maxsize=8)
def _classes(fds: bytes) -> dict:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(fds).file:
        pool.Add(f)
    return {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{n}"))
            for n in MESSAGES}


def message_trial(name: str, data: bytes) -> int:
    """The trial field of an encoded message (field 1, fixed32, in all three)."""
    if len(data) >= 5 and data[0] == 0x0D:
        return int.from_bytes(data[1:5], "little")
    return int(message_class(name).FromString(data).trial)


# ---- fixed layouts -----------------------------------------------------------------------------

def _tag(number: int, wire: int) -> int:
    t = number << 3 | wire
    if t >= 128:
        raise ValueError(f"field {number}: a one-byte tag is expected")
    return t


@lru_cache(maxsize=None)
def layout(name: str) -> tuple[np.dtype, dict]:
    """(row dtype, constant bytes) of a fixed-layout message: per field a tag byte, for an
    array a length byte, then the value(s); each row is one message exactly as protobuf
    encodes it."""
    cols, const = [], {}
    for fname, number, ptype, count in MESSAGES[name]:
        if count == 1:
            cols.append((f"_t{number}", "u1"))
            const[f"_t{number}"] = _tag(number, _WIRE[ptype])
            cols.append((fname, _NUMPY[ptype]))
        else:
            cols.append((f"_t{number}", "u1"))
            const[f"_t{number}"] = _tag(number, 2)
            cols.append((f"_n{number}", "u1"))
            const[f"_n{number}"] = count * np.dtype(_NUMPY[ptype]).itemsize
            cols.append((fname, _NUMPY[ptype], (count,)))
    return np.dtype(cols), const


def encode_fixed(name: str, columns: dict) -> list[bytes]:
    """The messages of `columns` (field -> array with one row per message)."""
    dt, const = layout(name)
    n = len(next(iter(columns.values())))
    rows = np.empty(n, dt)
    for k, v in const.items():
        rows[k] = v
    for k, v in columns.items():
        rows[k] = v
    buf = rows.tobytes()
    s = dt.itemsize
    return [buf[i:i + s] for i in range(0, n * s, s)]


def decode_fixed(name: str, datas: list[bytes], fds: bytes | None = None) -> np.ndarray:
    """Messages of one fixed-layout type as rows of `layout(name)`'s dtype; any message not
    in that layout (another writer's field order, omitted defaults) through protobuf."""
    dt, const = layout(name)
    s = dt.itemsize
    if datas and all(len(d) == s for d in datas):
        rows = np.frombuffer(b"".join(datas), dt)
        if all((rows[k] == v).all() for k, v in const.items()):
            return rows
    rows = np.zeros(len(datas), dt)
    cls = _classes(fds or file_descriptor_set())[name]
    for i, d in enumerate(datas):
        m = cls.FromString(d)
        r = rows[i]
        for fname, _, _, count in MESSAGES[name]:
            v = getattr(m, fname)
            if count == 1:
                r[fname] = v
            elif len(v):
                r[fname][: len(v)] = list(v)
    return rows


# ---- frame batches ------------------------------------------------------------------------------

def _varint_of(v: int) -> bytes:
    out = bytearray()
    while v >= 0x80:
        out.append(v & 0x7F | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


_VARINTS = [_varint_of(v) for v in range(8 * MAX_BATCH + 1)]   # every length a batch field has


def _varint(v: int) -> bytes:
    return _VARINTS[v] if v < len(_VARINTS) else _varint_of(v)


# A tapped frame as harness.trial.FrameBuffer packs it: 24 bytes, so a trial's frames become
# columns with one np.frombuffer (a list of 40000 tuples took 30 ms to transpose)
FRAME_RECORD = struct.Struct("<QIBB8s2x")
RECORD_DTYPE = np.dtype([("t_ns", "<u8"), ("id", "<u4"), ("flags", "u1"), ("dlc", "u1"),
                         ("data", "u1", (8,)), ("_pad", "V2")])


def pack_frame(t_ns: int, direction: str, arb_id: int, extended: bool, remote: bool, dlc: int,
               data: bytes, error: bool) -> bytes:
    """One FRAME_RECORD: the data of a remote frame is not kept, at most 8 bytes otherwise."""
    flags = (direction == "tx") | extended << 1 | remote << 2 | error << 3
    return FRAME_RECORD.pack(t_ns, arb_id, flags, min(dlc, 15), b"" if remote else bytes(data[:8]))


def frame_records(frames) -> np.ndarray:
    """Tapped frames as RECORD_DTYPE rows in time order: FrameBuffer's packed bytes, or
    tuples (t_ns, dir, id, extended, remote, dlc, data, error)."""
    if isinstance(frames, (list, tuple)):
        frames = b"".join(pack_frame(*f) for f in frames)
    rec = np.frombuffer(frames, RECORD_DTYPE) if not isinstance(frames, np.ndarray) else frames
    return rec[np.argsort(rec["t_ns"], kind="stable")]   # two threads tap: restore time order


def frame_tuples(frames) -> list[tuple]:
    """Tapped frames (see frame_records) as (t_ns, dir, id, extended, remote, dlc, data, error)."""
    rec = frame_records(frames)
    out = []
    for t, fid, fl, dlc, data in zip(rec["t_ns"].tolist(), rec["id"].tolist(), rec["flags"].tolist(),
                                     rec["dlc"].tolist(), rec["data"]):
        n = 0 if fl & FLAG_REMOTE else min(dlc, 8)
        out.append((t, "tx" if fl & FLAG_TX else "rx", fid, bool(fl & FLAG_EXTENDED),
                    bool(fl & FLAG_REMOTE), dlc, data[:n].tobytes(), bool(fl & FLAG_ERROR)))
    return out


def frame_batches(rec: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each batch of frames (records in time order): a batch starts at each
    SYNC the controller sent, and holds at most MAX_BATCH frames."""

    n = len(rec)
    sync = (rec["id"] == SYNC_ID) & (rec["flags"] & (FLAG_TX | FLAG_EXTENDED) == FLAG_TX)
    starts = np.union1d([0], np.flatnonzero(sync)) if n else np.zeros(0, np.int64)
    out = []
    for a, b in zip(starts.tolist(), starts[1:].tolist() + [n]):
        for c in range(a, b, MAX_BATCH):
            out.append((c, min(c + MAX_BATCH, b)))
    return out


def encode_frames(trial: int, frames) -> list[tuple[int, bytes]]:
    """(log time, message) of each batch of a trial's frames (see frame_records)."""
    rec = frame_records(frames)
    if not len(rec):
        return []
    # each frame's data: DLC bytes (at most 8), none for a remote frame; all joined
    length = np.where(rec["flags"] & FLAG_REMOTE, 0, np.minimum(rec["dlc"], 8))
    data = rec["data"][np.arange(8) < length[:, None]].tobytes()
    off = np.zeros(len(rec) + 1, np.int64)
    np.cumsum(length, out=off[1:])
    off = off.tolist()
    tb, ib = np.ascontiguousarray(rec["t_ns"]).tobytes(), np.ascontiguousarray(rec["id"]).tobytes()
    fb, db = rec["flags"].tobytes(), rec["dlc"].tobytes()
    t0s = rec["t_ns"].tolist()
    head = b"\x0d" + int(trial).to_bytes(4, "little")
    out = []
    v = _VARINTS
    for a, b in frame_batches(rec):
        n = b - a
        d = data[off[a]:off[b]]
        out.append((t0s[a], b"".join((
            head, b"\x12", v[8 * n], tb[8 * a:8 * b], b"\x1a", v[4 * n], ib[4 * a:4 * b],
            b"\x22", v[n], fb[a:b], b"\x2a", v[n], db[a:b], b"\x32", v[len(d)], d))))
    return out


FRAME_DTYPE = np.dtype([("trial", "<u4"), ("t_ns", "<u8"), ("id", "<u4"), ("flags", "u1"),
                        ("dlc", "u1"), ("data", "u1", (8,))])


def _read_varint(b: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        if c < 0x80:
            return v, i
        shift += 7


def _parse_frames(d: bytes):
    """(trial, t, id, flags, dlc, data) of a CanFrames message in this module's field order,
    or None if it is in any other layout."""
    try:
        if d[0] != 0x0D or d[5] != 0x12:
            return None
        parts = []
        i = 6
        for tag in (0, 0x1A, 0x22, 0x2A, 0x32):
            if tag:
                if d[i] != tag:
                    return None
                i += 1
            n = d[i]                      # a varint: one byte below 128, else two here
            if n < 0x80:
                i += 1
            else:
                n, i = _read_varint(d, i)
            parts.append(d[i:i + n])
            i += n
        if i != len(d):
            return None
        return (int.from_bytes(d[1:5], "little"), *parts)
    except IndexError:
        return None


def decode_frames(datas: list[bytes], fds: bytes | None = None, data: bool = True) -> np.ndarray:
    """The frames of CanFrames messages as rows of FRAME_DTYPE (data zero-padded to 8;
    data=False: left zero, faster, for counting)."""
    trials, counts = [], []
    t_parts, id_parts, flag_parts, dlc_parts, data_parts = [], [], [], [], []
    cls = None
    for d in datas:
        p = _parse_frames(d)
        if p is None:    # another layout: the protobuf library
            cls = cls or _classes(fds or file_descriptor_set())["CanFrames"]
            m = cls.FromString(d)
            p = (m.trial, np.asarray(m.t_ns, "<u8").tobytes(), np.asarray(m.id, "<u4").tobytes(),
                 bytes(m.flags), bytes(m.dlc), m.data)
        trial, t, ids, flags, dlc, payload = p
        n = len(flags)
        if len(t) != 8 * n or len(ids) != 4 * n or len(dlc) != n:
            raise ValueError("a CanFrames message with fields of different lengths")
        trials.append(trial)
        counts.append(n)
        t_parts.append(t)
        id_parts.append(ids)
        flag_parts.append(flags)
        dlc_parts.append(dlc)
        data_parts.append(payload)
    total = sum(counts)
    out = np.zeros(total, FRAME_DTYPE)
    if not total:
        return out
    out["trial"] = np.repeat(np.asarray(trials, "<u4"), counts)
    out["t_ns"] = np.frombuffer(b"".join(t_parts), "<u8")
    out["id"] = np.frombuffer(b"".join(id_parts), "<u4")
    out["flags"] = np.frombuffer(b"".join(flag_parts), "u1")
    dlc = out["dlc"] = np.frombuffer(b"".join(dlc_parts), "u1")
    if not data:
        return out
    payload = np.frombuffer(b"".join(data_parts), "u1")
    length = np.where(out["flags"] & FLAG_REMOTE, 0, np.minimum(dlc, 8))
    if len(payload) != int(length.sum()):
        raise ValueError("CanFrames data bytes do not add up to the frames' DLCs")
    out["data"][np.arange(8) < length[:, None]] = payload
    return out


def frame_dicts(rows: np.ndarray) -> list[tuple[int, dict]]:
    """Frames as (log time, dict) with the fields of the old per-frame messages."""
    out = []
    for r in rows:
        fl, dlc = int(r["flags"]), int(r["dlc"])
        out.append((int(r["t_ns"]), {
            "trial": int(r["trial"]), "dir": "tx" if fl & FLAG_TX else "rx", "id": int(r["id"]),
            "extended": bool(fl & FLAG_EXTENDED), "remote": bool(fl & FLAG_REMOTE),
            "error": bool(fl & FLAG_ERROR), "dlc": dlc,
            "data": r["data"][: 0 if fl & FLAG_REMOTE else min(dlc, 8)].tolist()}))
    return out
