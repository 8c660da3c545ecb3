"""Reading session logs: summaries and export of the CAN traffic through python-can's
writers (the figures and comparisons: harness/log/plots.py).

A log is read record by record in file order (mcap's StreamReader), not through its
summary section, so a file cut at any byte (kill -9, power loss, full disk) gives every
record before the cut: the metadata and attachments at its start, and every chunk that
was wholly written (each trial ends with one, see harness/log/writer.py). Reading stops at
the cut (`Log.truncated`). A damaged record (a chunk's CRC, a header that does not read)
is skipped and reading goes on after it, as SQLite keeps every page but the bad one:
`Log.damaged` lists what was skipped, the trials it touched are `damaged`, and
`Log.recovered` says all of it in a line.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import io
import json
import math
from pathlib import Path
import struct
from typing import NamedTuple
import zlib

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode

from harness.config import from_dict
from harness.log.channels import (FLAG_ERROR, FLAG_TX, FRAME_DTYPE, TOPICS as BINARY, decode_fixed,
                                  decode_frames, frame_dicts)
from harness.log.viewer import PROTO as VIEWER_PROTO
from plants.errors import UserError


STEP_TOPIC, TRUTH_TOPIC, FRAMES_TOPIC = "/controller/step", "/plant/truth", "/can/frames"


@dataclass
class Log:
    """A session log read in one streaming pass: the JSON topics as messages, the steps and
    the ground truth as arrays per trial (rows of harness.log.channels' layouts), the CAN
    frames only counted; `frames()` streams them again on demand, so memory grows with the
    steps (~1 MB a trial), not with the frames."""

    path: Path
    metadata: dict = field(default_factory=dict)
    attachments: dict = field(default_factory=dict)
    messages: dict = field(default_factory=dict)     # JSON topic -> list of (log_time, dict), log-time order
    steps: dict = field(default_factory=dict)        # trial -> ControllerStep rows, by j
    truth: dict = field(default_factory=dict)        # trial -> PlantTruth rows, by j
    frame_counts: dict = field(default_factory=lambda: {"tx": 0, "rx": 0, "errors": 0})
    frames_by_id: dict = field(default_factory=dict)  # CAN id -> frames
    truncated: bool = False                          # the file does not end with a whole MCAP footer
    recovered: str = ""                              # what was read, and where and why it stopped
    schemas: dict = field(default_factory=dict)      # topic -> schema data (protobuf: FileDescriptorSet)
    encodings: dict = field(default_factory=dict)    # topic -> message encoding (json, protobuf)
    damaged_attachments: list = field(default_factory=list)   # names whose CRC does not match
    damaged: list = field(default_factory=list)      # records skipped: offset, bytes, why (see _stream)

    def config_toml(self) -> str:
        """The session's configuration (TOML) as stored, checked: the CRC-protected config.toml
        attachment, which the metadata copy (no CRC) must equal; a one-line UserError if the
        log has none or its copies disagree (a damaged log is never trusted silently)."""
        meta = self.metadata.get("config", {}).get("toml")
        att = self.attachments.get("config.toml")
        if "config.toml" in self.damaged_attachments:
            raise UserError(f"{self.path}: its config.toml attachment fails its CRC: the log is damaged")
        if att is None:
            if not meta:
                raise UserError(f"{self.path}: not a hil-oc session log (no configuration)")
            return meta            # a log cut before its attachments: the metadata alone
        try:
            text = att.decode()
        except UnicodeDecodeError:
            raise UserError(f"{self.path}: its config.toml attachment is not text: the log is damaged") from None
        if meta is not None and meta != text:
            raise UserError(f"{self.path}: its config metadata and its config.toml attachment differ: "
                            "the log is damaged")
        return text

    def topic(self, name: str) -> list:
        """(log_time, dict) of every message on `name`; the frames (/can/frames, or the
        old name /can/frame) one dict per frame, streamed from the file."""
        if name in (FRAMES_TOPIC, "/can/frame"):
            return frame_dicts(self.frames())
        if name in (STEP_TOPIC, TRUTH_TOPIC):
            src = self.steps if name == STEP_TOPIC else self.truth
            return [(int(t), _row_dict(r)) for rows in src.values() for t, r in zip(rows["_log_time"], rows)]
        return self.messages.get(name, [])

    def frames(self, trial: int | None = None) -> np.ndarray:
        """The CAN frames (rows of log_channels.FRAME_DTYPE, time order), of one trial or all."""
        parts = [rows if trial is None else rows[rows["trial"] == trial]
                 for rows in self.iter_frames()]
        out = np.concatenate(parts) if parts else np.zeros(0, FRAME_DTYPE)
        return out[np.argsort(out["t_ns"], kind="stable")]

    def iter_frames(self):
        """The frames chunk by chunk (a chunk is a trial or less), from the file."""
        fds = self.schemas.get(FRAMES_TOPIC)
        for batch in _stream(self.path, Log(self.path), topics={FRAMES_TOPIC}):
            datas = [d for topic, _, d in batch if topic == FRAMES_TOPIC]
            if datas:
                yield decode_frames(datas, fds)

    def raw_records(self):
        """(topic, log_time, encoded message) of every message, in file order, from the file."""
        for batch in _stream(self.path, Log(self.path)):
            yield from batch

    def trials(self) -> list[dict]:
        """Per trial: index, summary (or None), complete, X (N+1, 6), U (N, 3), steps (its
        ControllerStep rows by j).

        Complete: the summary (written after all of the trial's frames, steps and truth, so
        in a cut file it is present only if they all are) and every step up to the final one.
        """
        summaries = {m["trial"]: (t, m) for t, m in self.topic("/trial/summary")}
        out = []
        known = set(self.steps) | set(summaries)
        if self.damaged and known:     # a trial wholly inside a damaged chunk: listed, damaged
            first = min(known) if self.metadata.get("session", {}).get("resumed_from") else 0
            known |= set(range(first, max(known)))
            last = self.steps.get(max(known))
            end = int(last["_log_time"].max()) if last is not None and len(last) and "_log_time" in last.dtype.names else 0
            if any(d["after_log_time"] >= end for d in self.damaged):
                known.add(max(known) + 1)      # damaged data after the last trial read: the next one
        windows = [(d["after_log_time"], math.inf if d["before_log_time"] is None else d["before_log_time"])
                   for d in self.damaged]
        like = next(iter(self.steps.values()), None)   # a trial with no steps: none of that layout
        empty = np.zeros(0, like.dtype if like is not None else [("j", "<u4"), ("final", "u1")])
        for k in sorted(known):
            st = self.steps.get(k, empty)
            t_sum, summ = summaries.get(k, (None, None))
            N = int(st["j"][-1]) if len(st) else 0
            complete = (summ is not None and not summ.get("aborted") and summ.get("cost") is not None
                        and len(st) == N + 1 and bool(np.array_equal(st["j"], np.arange(N + 1)))
                        and bool(st["final"][-1]))
            X = U = None
            if complete and "x" in st.dtype.names and "u_sent" in st.dtype.names:
                X = np.array(st["x"], float)
                U = np.array(st["u_sent"][:N], float)
            timed = len(st) and "_log_time" in st.dtype.names
            times = ([int(st["_log_time"].min()), int(st["_log_time"].max())] if timed else []) \
                + ([t_sum] if t_sum is not None else [])
            starts = bool(timed) and int(st["j"][0]) == 0   # its first step was read
            # touched by a damaged record: rows on both sides of it, or none at all
            damaged = (not complete and not (summ or {}).get("aborted")
                       and (not times and bool(windows)
                            or any(lo <= max(times) and (min(times) < hi or min(times) == hi and not starts)
                                   for lo, hi in windows)))
            out.append({"trial": k, "summary": summ, "summary_t": t_sum, "complete": complete,
                        "damaged": damaged, "X": X, "U": U, "steps": st})
        return out


def _row_dict(r) -> dict:
    return {k: (r[k].tolist() if r[k].ndim else r[k].item()) for k in r.dtype.names
            if not k.startswith("_")}


class _Corrupt(Exception):
    """A whole record that cannot be used (bad CRC, undecodable content)."""


def _decompress(chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise _Corrupt(f"unknown compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise _Corrupt(f"chunk is {len(data)} bytes, expected {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Corrupt("chunk CRC mismatch")
    return data


class ChunkMessage(NamedTuple):
    """A Message record of a chunk, as `_chunk_records` reads it."""
    channel_id: int
    log_time: int
    data: bytes


_RECORD_HEAD = struct.Struct("<BQ")          # opcode, body length (MCAP: every record)
_MESSAGE_HEAD = struct.Struct("<HIQQ")       # channel id, sequence, log time, publish time
_MESSAGE = 0x05


def _chunk_records(chunk) -> list:
    """The records in a chunk (schemas, channels, messages), all or none. Messages, ~12000 a
    trial, are read here straight from their fixed header (the MCAP spec's Message record);
    mcap's record reader, at ~10 us a record, took most of `hil analyze`. Every other record
    goes through mcap's reader."""
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader

    data = _decompress(chunk)
    out = []
    pos, n = 0, len(data)
    head, msg = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    while pos < n:
        if pos + 9 > n:
            raise _Corrupt(f"chunk content ends inside a record header at {pos} of {n} bytes")
        op, length = head(data, pos)
        end = pos + 9 + length
        if end > n:
            raise _Corrupt(f"chunk content ends inside a record at {pos} of {n} bytes")
        if op == _MESSAGE:
            if length < 22:
                raise _Corrupt(f"a message record of {length} bytes")
            channel, _, log_time, _ = msg(data, pos + 9)
            out.append(ChunkMessage(channel, log_time, data[pos + 31:end]))
        else:
            try:
                rec = next(StreamReader(io.BytesIO(data[pos:end]), skip_magic=True,
                                        record_size_limit=end - pos).records)
            except (EndOfFile, StopIteration):
                raise _Corrupt(f"record at {pos} of the chunk does not read") from None
            out.append(rec)
        pos = end
    return out


def _decode_json(datas: list[bytes], topics: list[str]) -> list:
    """Each message as JSON: one json.loads of a chunk's messages joined as an array (3x
    faster than one call each: the JSON decoder's per-call cost dominates for small
    messages), one by one only when that fails, to name the message that does not decode.
    (A CRC-checked chunk from this writer holds one json.dumps'ed object per message.)"""
    if not datas:
        return []
    try:
        out = json.loads(b"[" + b",".join(datas) + b"]")
        if len(out) == len(datas):
            return out
    except ValueError:
        pass
    out = []
    for data, topic in zip(datas, topics):
        try:
            out.append(json.loads(data))
        except ValueError as exc:
            raise _Corrupt(f"a message on {topic} is not JSON ({exc})") from None
    return out


def _with_time(rows: np.ndarray, times: list, columns: tuple | None = None) -> np.ndarray:
    """Rows of a fixed layout (the fields `columns`, else all but the tags; always trial and
    j) with their log times in an extra `_log_time` column."""
    names = [k for k in rows.dtype.names if not k.startswith("_")
             and (columns is None or k in columns or k in ("trial", "j"))]
    dt = np.dtype([(k, rows.dtype.fields[k][0]) for k in names] + [("_log_time", "<i8")])
    out = np.empty(len(rows), dt)
    for k in names:
        out[k] = rows[k]
    out["_log_time"] = times
    return out


# index records: for indexed readers (Foxglove); a stream reads every chunk anyway
_INDEXES = {int(o) for o in (Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX,
                             Opcode.METADATA_INDEX, Opcode.STATISTICS, Opcode.SUMMARY_OFFSET)}


def _top_records(fh, size: int):
    """The file's top-level records after the magic, parsed by mcap's reader one at a time,
    as (start offset, record); the index records are skipped unread (a 30-trial log has
    ~300000 message index entries) and come as None; a chunk comes whole (Chunk: decoded by
    the caller). Raises EndOfFile at a cut or at a record header that does not read (the
    caller may `send` a resynchronised offset to go on from); stops after the footer and
    the closing magic."""
    from mcap.stream_reader import StreamReader

    while True:
        start = fh.tell()
        try:
            head = fh.read(9)
            if len(head) < 9:
                raise EndOfFile()
            op, length = _RECORD_HEAD.unpack(head)
            if fh.tell() + length > size:
                raise EndOfFile()       # a record longer than the rest of the file: cut inside it
            if op in _INDEXES:
                fh.seek(length, 1)
                rec = None          # read past: the caller's position moves on
            else:
                body = fh.read(length)
                if len(body) < length:
                    raise EndOfFile()
                rec = next(StreamReader(io.BytesIO(head + body), skip_magic=True, emit_chunks=True,
                                        record_size_limit=max(length + 9, 1)).records)
                if op == Opcode.ATTACHMENT:   # mcap's reader skips its CRC (0: none written)
                    crc = int.from_bytes(body[-4:], "little")
                    rec.crc_ok = crc == 0 or zlib.crc32(body[:-4]) == crc
        except Exception as exc:  # noqa: BLE001 - a header that does not read: the caller decides
            resume_at = yield ("bad", start, exc)
            if resume_at is None:
                return
            fh.seek(resume_at)
            continue
        yield ("ok", start, rec)
        if op == Opcode.FOOTER:
            if fh.read(8) != b"\x89MCAP0\r\n":
                raise EndOfFile()
            return


_CHUNK_FIXED = struct.Struct("<QQQII")   # start time, end time, uncompressed size, CRC, compression length
_DATA_END = bytes([Opcode.DATA_END]) + (4).to_bytes(8, "little")


def _next_record(path: Path, after: int, size: int) -> int | None:
    """The offset of the next plausible chunk or data-end record after `after`: how reading
    goes on past a record whose header is damaged (the MCAP spec's records are self-
    delimiting, so one bad length loses the rest of the file unless resynchronised). A
    chunk's fixed fields must agree with its length; its CRC is checked when it is read."""
    import mmap

    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as m:
        pos = after
        while True:
            i = m.find(b"\x06", pos)
            j = m.find(_DATA_END, pos)
            if i < 0 and j < 0:
                return None
            if j >= 0 and (i < 0 or j < i):
                return j
            pos = i + 1
            if i + 9 + 32 > size:
                continue
            length = int.from_bytes(m[i + 1:i + 9], "little")
            if length < 36 or i + 9 + length > size:
                continue
            *_, clen = _CHUNK_FIXED.unpack_from(m, i + 9)
            if clen > 8 or i + 41 + clen + 8 > size:
                continue
            comp = bytes(m[i + 41:i + 41 + clen])
            records = int.from_bytes(m[i + 41 + clen:i + 49 + clen], "little")
            if comp in (b"", b"zstd", b"lz4") and records == length - 40 - clen:
                return i


def _summary_topics(path: Path) -> tuple[dict, dict]:
    """Channel id -> topic and schema id -> data from the summary section of a whole file
    (mcap's public reader), for chunks whose channels were defined in a damaged chunk."""
    from mcap.reader import make_reader
    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # noqa: BLE001 - no usable summary: nothing to add
        return {}, {}
    if summary is None:
        return {}, {}
    return ({c.id: (c.topic, c.schema_id) for c in summary.channels.values()},
            {s.id: s.data for s in summary.schemas.values()})


def _stream(p: Path, log: Log, topics: set | None = None):
    """Batches of (topic, log_time, data) in file order, one per chunk (or top-level
    record), each complete or not at all; metadata, attachments, schemas and how the
    reading ended go to `log`. `topics`: only these (None: all).

    A whole record that is damaged (a chunk's CRC, content that does not decode) is
    skipped and listed in `log.damaged`, and reading goes on after it; so is a record
    whose header does not read, when a later chunk can be found (`_next_record`).
    Reading stops at a cut: a record that runs past the end of the file."""
    from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema

    size = p.stat().st_size
    topics_of: dict[int, str] = {}        # channel id -> topic
    schemas: dict[int, bytes] = {}
    n_messages = 0
    good = 0                              # end of the last complete record
    reason = ""
    data_end = footer = False
    last_time = [0]                       # the latest log time read so far
    fallback = []                         # channels of the summary section, read once if needed

    def channel_topic(cid):
        if cid in topics_of:
            return topics_of[cid]
        if not fallback:
            fallback.append(_summary_topics(p))
        chans, sch = fallback[0]
        if cid in chans:
            topic, sid = chans[cid]
            topics_of[cid] = topic
            log.schemas.setdefault(topic, sch.get(sid, b""))
            return topic
        names = log.metadata.get("channels", {})   # the writer's own table (top-level metadata)
        if str(cid) in names:
            topics_of[cid] = names[str(cid)]
            return topics_of[cid]
        return None

    def take(recs):
        """A batch of records (one chunk, or one top-level record): all or none."""
        nonlocal n_messages
        new_topics = {}
        batch = []
        for r in recs:
            if isinstance(r, Schema):
                schemas[r.id] = r.data
            elif isinstance(r, Channel):
                new_topics[r.id] = r.topic
                log.schemas[r.topic] = schemas.get(r.schema_id, b"")
                log.encodings[r.topic] = r.message_encoding
            elif isinstance(r, (ChunkMessage, Message)):
                topic = new_topics.get(r.channel_id) or channel_topic(r.channel_id)
                if topic is None:
                    raise _Corrupt(f"message on unknown channel {r.channel_id}")
                if topics is None or topic in topics:
                    batch.append((topic, r.log_time, r.data))
        topics_of.update(new_topics)
        n_messages += sum(isinstance(r, (ChunkMessage, Message)) for r in recs)
        return batch

    def damage(start, end, why, skipped=None):
        log.damaged.append({"offset": start, "bytes": end - start, "why": why, "log_times": skipped,
                            "after_log_time": last_time[0], "before_log_time": None})

    whole = False                         # the file ends with a footer and the closing magic
    with open(p, "rb") as fh:
        head = fh.read(8)
        if head[:5] != b"\x89MCAP":
            raise UserError(f"{p}: not an MCAP file")
        if head == b"\x89MCAP0\r\n":
            good = 8
        if size >= 16:
            fh.seek(size - 8)
            whole = fh.read(8) == b"\x89MCAP0\r\n"
            fh.seek(8)
        exc = None
        try:
            if good != 8:
                raise EndOfFile()
            records = _top_records(fh, size)
            item = next(records)
            while True:
                state, start, rec = item
                if state == "bad":
                    exc = rec
                    nxt = _next_record(p, start + 1, size)
                    if nxt is None:
                        break
                    damage(start, nxt, f"a record header that does not read ({type(exc).__name__})")
                    exc = None
                    item = records.send(nxt)
                    continue
                batch = None
                if isinstance(rec, Chunk):
                    try:
                        batch = take(_chunk_records(rec))
                    except Exception as bad:  # noqa: BLE001 - CRC, zstd, a record: the chunk is bad
                        why = str(bad) if isinstance(bad, _Corrupt) else f"{type(bad).__name__}: {bad}"
                        damage(start, fh.tell(), why, (rec.message_start_time, rec.message_end_time))
                elif isinstance(rec, (Schema, Channel, Message)):
                    batch = take([rec])
                elif isinstance(rec, Metadata):
                    log.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    log.attachments[rec.name] = rec.data
                    if not getattr(rec, "crc_ok", True):
                        log.damaged_attachments.append(rec.name)
                elif isinstance(rec, DataEnd):
                    data_end = True
                elif isinstance(rec, Footer):
                    footer = True
                good = fh.tell()
                if batch:
                    for d in log.damaged:
                        if d["before_log_time"] is None:
                            d["before_log_time"] = min(t for _, t, _ in batch)
                    last_time[0] = max(last_time[0], max(t for _, t, _ in batch))
                    yield batch
                item = next(records)
        except StopIteration:
            good = fh.tell()
        except Exception as e:  # noqa: BLE001 - any failure ends the readable prefix
            exc = e
        if exc is not None:
            fh.seek(good)
            rest = fh.read(9)
            length = int.from_bytes(rest[1:9], "little") if len(rest) == 9 else None
            try:
                name = Opcode(rest[0]).name.lower().replace("_", " ") if rest else ""
            except ValueError:
                name = f"unknown (opcode 0x{rest[0]:02x})"
            name = ("an " if name[:1] in "aeiou" else "a ") + name
            if footer:
                reason = "cut in the closing magic (all records read)"
            elif good == size:
                reason = "cut between records" + (" in the summary section (all data read)" if data_end
                                                  else " (no summary section)")
            elif good < 8:
                reason = "cut in the opening magic"
            elif (length is None or good + 9 + length > size) and not whole:
                reason = f"cut inside {name} record at byte {good}"
            else:
                why = str(exc) if isinstance(exc, _Corrupt) else f"{type(exc).__name__}: {exc}"
                reason = f"unreadable: {name} record at byte {good} ({why})"
                damage(good, size, why)
            if data_end and not footer and good != size:
                reason += "; all data read"
            log.truncated = True
    if log.damaged:
        where = "; ".join(f"{d['bytes']} bytes at byte {d['offset']} ({d['why']})" for d in log.damaged)
        reason = (reason + "; " if log.truncated else "") + f"damaged, skipped: {where}"
    log.recovered = (f"read {good} of {size} bytes ({n_messages} messages); "
                     + (reason if (log.truncated or log.damaged) else "complete"))


SUMMARY_COLUMNS = ("j", "final", "miss", "compute_us", "slack_us", "policy_us")


def open_log(path: str | Path, columns: tuple | None = None, truth: bool = True) -> Log:
    """Every complete record of an MCAP session log, in file order, from a file cut anywhere
    (one streaming pass; see Log). `columns`: keep only these of the steps (then trials()
    has X and U only if "x" and "u_sent" are kept), e.g. SUMMARY_COLUMNS for summarize:
    ~100 kB a trial instead of ~1.3 MB; `truth=False`: no ground truth kept."""
    keep_truth = truth
    p = Path(path)
    if not p.is_file():
        raise UserError(f"log not found: {p}")
    log = Log(p)
    steps: dict[int, list] = {}
    truth: dict[int, list] = {}
    by_id: dict[int, int] = {}
    undecodable: list = []
    for batch in _stream(p, log):
        # JSON channels decoded; the others (protobuf: ours in bulk below, foxglove's for
        # viewers, harness/log/viewer.py) stay in the file (raw_records)
        json_part = [(topic, t, d) for topic, t, d in batch if topic not in BINARY and topic not in VIEWER_PROTO
                     and log.encodings.get(topic, "json") == "json"]
        try:
            decoded = _decode_json([d for _, _, d in json_part], [topic for topic, _, _ in json_part])
            for kind, dest, cols in ((STEP_TOPIC, steps, columns), (TRUTH_TOPIC, truth, None)):
                sel = [(t, d) for topic, t, d in batch if topic == kind]
                if sel and (kind == STEP_TOPIC or keep_truth):
                    rows = _with_time(decode_fixed(BINARY[kind], [d for _, d in sel], log.schemas.get(kind)),
                                      [t for t, _ in sel], cols)
                    for k in np.unique(rows["trial"]).tolist():
                        dest.setdefault(k, []).append(rows[rows["trial"] == k])
            datas = [d for topic, _, d in batch if topic == FRAMES_TOPIC]
            fr = decode_frames(datas, log.schemas.get(FRAMES_TOPIC), data=False) if datas else None
        except (ValueError, _Corrupt) as exc:   # CRC-checked but not decodable: skipped
            times = [t for _, t, _ in batch]
            undecodable.append({"offset": None, "bytes": 0, "why": f"a chunk that does not decode ({exc})",
                                "log_times": (min(times), max(times)), "after_log_time": min(times),
                                "before_log_time": max(times)})
            continue
        for (topic, t, _), m in zip(json_part, decoded):
            log.messages.setdefault(topic, []).append((t, m))
        if fr is not None and len(fr):
            tx = int(np.count_nonzero(fr["flags"] & FLAG_TX))
            log.frame_counts["tx"] += tx
            log.frame_counts["rx"] += len(fr) - tx
            log.frame_counts["errors"] += int(np.count_nonzero(fr["flags"] & FLAG_ERROR))
            ids, n = np.unique(fr["id"][(fr["flags"] & FLAG_ERROR) == 0], return_counts=True)
            for i, c in zip(ids.tolist(), n.tolist()):
                by_id[i] = by_id.get(i, 0) + c
    if undecodable:
        log.damaged += undecodable
        log.recovered += "; damaged, skipped: " + "; ".join(d["why"] for d in undecodable)
    for msgs in log.messages.values():
        msgs.sort(key=lambda tm: tm[0])   # stable: equal times keep file order
    for src, dest in ((steps, log.steps), (truth, log.truth)):
        for k, parts in src.items():
            rows = np.concatenate(parts)
            dest[k] = rows[np.argsort(rows["j"], kind="stable")]
    log.frames_by_id = dict(sorted(by_id.items()))
    return log


# ---- the report -------------------------------------------------------------------------

def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def summarize(log: Log) -> dict:
    trials = log.trials()
    rows = []
    compute, slack, misses = [], [], 0
    for t in trials:
        s = t["summary"] or {}
        rows.append({k: s.get(k) for k in ("trial", "cost", "cost_true", "alpha", "accepted", "sweep_ms",
                                           "steps", "misses", "aborted", "wall_s")}
                    | {"trial": t["trial"], "damaged": t["damaged"]})
        st = t["steps"]
        st = st[~st["final"].astype(bool)]
        misses += int(np.count_nonzero(st["miss"]))
        compute.append(st["compute_us"][np.isfinite(st["compute_us"])])
        slack.append(st["slack_us"][np.isfinite(st["slack_us"])])
    compute = np.concatenate(compute) if compute else np.zeros(0)
    slack = np.concatenate(slack) if slack else np.zeros(0)
    frames = dict(log.frame_counts)
    ids = {f"0x{i:03X}": n for i, n in log.frames_by_id.items()}
    accepted = [r["cost"] for r in rows if r.get("accepted")]
    events = [(m["kind"], m["text"]) for _, m in log.topic("/session/event")]
    first = rows[0]["cost"] if rows and rows[0].get("cost") is not None else float("nan")
    best = min(accepted) if accepted else float("nan")
    conv = next((r.get("reason") for _, r in log.topic("/trial/summary") if r.get("done")), "")
    damaged = [t["trial"] for t in trials if t["damaged"]]
    return {"file": str(log.path), "truncated": log.truncated, "recovered": log.recovered,
            "damaged": bool(log.damaged), "damaged_trials": damaged,
            "damaged_records": [{k: d[k] for k in ("offset", "bytes", "why")} for d in log.damaged],
            "trials": rows,
            "accepted": len(accepted), "first_cost": first, "best_cost": best,
            "reduction_pct": (1 - best / first) * 100 if first == first and best == best else float("nan"),
            "stopped": conv or "not finished", "events": events,
            "compute_us": {"p50": _pct(compute, 50), "p99": _pct(compute, 99),
                           "max": float(compute.max()) if len(compute) else float("nan"),
                           "steps": len(compute)},
            "deadline_misses": misses,
            "slack_us": {"p50": _pct(slack, 50), "min": float(slack.min()) if len(slack) else float("nan")},
            "frames": frames, "frames_by_id": dict(sorted(ids.items())),
            "method": log.metadata.get("session", {}).get("method", "?")}


def damage_line(s: dict) -> str:
    """One line on a damaged log (summarize's dict), for the end of a report."""
    trials = s["damaged_trials"]
    what = (f"trial{'s' if len(trials) > 1 else ''} {', '.join(map(str, trials))} "
            if trials else "records outside any trial ")
    n_ok = sum(1 for r in s["trials"] if not r["damaged"])
    return (f"{s['file']}: damaged: {what}unreadable ({len(s['damaged_records'])} record(s) skipped: "
            + "; ".join(f"{d['bytes']} bytes at byte {d['offset']}, {d['why']}" for d in s["damaged_records"])
            + f"); the {n_ok} other trials were read")


def print_summary(s: dict) -> None:
    state = "damaged" if s.get("damaged") else "cut short"
    print(f"{s['file']}: {s['method']}, {len(s['trials'])} trials ({s['accepted']} accepted)"
          + (f"  [file {'is' if s.get('damaged') else 'was'} {state}: "
             f"{s.get('recovered') or 'read up to its last complete chunk'}]"
             if s["truncated"] or s.get("damaged") else ""))
    print(f"{'trial':>5} {'cost':>11} {'true cost':>11} {'alpha':>8} {'accepted':>8} {'sweep ms':>9} "
          f"{'steps':>6} {'misses':>6}")
    for r in s["trials"]:
        f = lambda v, fmt: "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)
        print(f"{r['trial']:5d} {f(r.get('cost'), '11.5g')} {f(r.get('cost_true'), '11.5g')} "
              f"{f(r.get('alpha'), '8.4g')} {str(bool(r.get('accepted'))):>8} {f(r.get('sweep_ms'), '9.1f')} "
              f"{f(r.get('steps'), '6d')} {f(r.get('misses'), '6d')}" + ("  DAMAGED" if r.get("damaged") else ""))
    print(f"cost: first {s['first_cost']:.5g}, best {s['best_cost']:.5g} "
          f"({s['reduction_pct']:.1f} % lower); stopped: {s['stopped']}")
    c = s["compute_us"]
    print(f"step compute: p50 {c['p50']:.1f} us, p99 {c['p99']:.1f} us, max {c['max']:.1f} us over "
          f"{c['steps']} steps; deadline misses {s['deadline_misses']}")
    fr = s["frames"]
    print(f"frames: tx {fr['tx']}, rx {fr['rx']}, error frames {fr['errors']}; by id: "
          + ", ".join(f"{k}: {v}" for k, v in s["frames_by_id"].items()))
    for kind, text in s["events"]:
        print(f"event {kind}: {text}")


# ---- the session's task, for the figures (harness/log/plots.py) -----------------------------

def arm_problem(log: Log):
    import tomllib
    cfg = from_dict(tomllib.loads(log.config_toml()))
    return cfg, cfg.make_problem()


EXPORT_FORMATS = ("blf", "asc", "log", "mf4")


def bus_channel(bus: str) -> str:
    """The channel name of the bus a session ran on (its [wire] bus spec): `vcan0` of
    `socketcan:vcan0`, `hil-oc` of `virtual:hil-oc`; the interface when it names none
    (`virtual`, `config`)."""
    interface, _, channel = bus.split(",")[0].partition(":")
    return channel.strip() or interface.strip().lower() or "can0"


def export(path: str, fmt: str, out: str | None = None) -> tuple[Path, int]:
    """The CAN traffic of a log as BLF, ASC, candump .log or MF4 (ASAM MDF 4 bus logging,
    with the DBC attached), through python-can's writers; (file, frames written). The
    candump file names the session's bus; the ASC header's date is the measurement's start."""
    import can

    if fmt not in EXPORT_FORMATS:
        raise UserError(f"--format {fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")
    if fmt == "mf4":
        import importlib.util
        if importlib.util.find_spec("asammdf") is None:
            raise UserError("--format mf4 needs asammdf (pip install -e '.[mf4]')")
    log = open_log(path)
    if not sum(log.frames_by_id.values()) and not log.frame_counts["errors"]:
        raise UserError(f"{path}: no CAN frames in this log")
    dest = Path(out) if out else Path(path).with_suffix(f".{fmt}")
    dest.parent.mkdir(parents=True, exist_ok=True)   # a missing folder is made, not refused
    channel = bus_channel(log.metadata.get("session", {}).get("bus", "can0"))
    if fmt == "mf4":
        dbc = Path(__file__).resolve().parents[2] / "can_bridge" / "arm.dbc"
        writer = can.io.MF4Writer(str(dest), database=str(dbc))
    else:
        writer = {"blf": can.BLFWriter, "asc": can.ASCWriter, "log": can.CanutilsLogWriter}[fmt](str(dest))
    n = 0
    try:
        for t, f in frame_dicts(log.frames()):
            writer.on_message_received(can.Message(
                timestamp=t / 1e9, arbitration_id=f["id"], is_extended_id=f["extended"],
                dlc=f["dlc"], data=bytes(f["data"]), is_error_frame=f["error"],
                is_remote_frame=f.get("remote", False), is_rx=f["dir"] == "rx",
                channel=channel if fmt == "log" else 0))
            n += 1
    finally:
        writer.stop()
    if fmt == "asc":
        _asc_date_of_first_frame(dest)
    return dest, n


def _asc_date_of_first_frame(p: Path) -> None:
    """python-can's ASCWriter dates the header (`date ...`) at the export and the trigger
    block at the first frame: the header gets the first frame's date too (same format)."""
    with open(p, "r+b") as fh:
        head = fh.read(4096)
        first = head.split(b"\n", 1)[0]
        at = head.find(b"Begin Triggerblock ")
        if not first.startswith(b"date ") or at < 0:
            return
        date = head[at + len(b"Begin Triggerblock "):].split(b"\n", 1)[0]
        line = b"date " + date
        if len(line) == len(first):          # the same format: rewritten in place
            fh.seek(0)
            fh.write(line)
        else:
            rest = p.read_bytes()[len(first):]
            p.write_bytes(line + rest)
