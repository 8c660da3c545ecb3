"""Reading session logs: summaries, plots in the style of the paper's Fig. 3, comparisons,
and export of the CAN traffic through python-can's writers.

A log is read record by record in file order (mcap's StreamReader), never through its
summary section, so a file cut at any byte (kill -9, power loss, full disk) gives every
record before the cut: the metadata and attachments at its start, and every chunk that
was wholly written (each trial ends with one, see harness/log/writer.py). Reading stops at
the first incomplete or corrupt record; `Log.truncated` and `Log.recovered` say so.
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
    damaged_attachments: list = field(default_factory=list)   # names whose CRC does not match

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
        for k in sorted(set(self.steps) | set(summaries)):
            st = self.steps.get(k, np.zeros(0, [("j", "<u4"), ("final", "u1")]))
            t_sum, summ = summaries.get(k, (None, None))
            N = int(st["j"][-1]) if len(st) else 0
            complete = (summ is not None and not summ.get("aborted") and summ.get("cost") is not None
                        and len(st) == N + 1 and bool(np.array_equal(st["j"], np.arange(N + 1)))
                        and bool(st["final"][-1]))
            X = U = None
            if complete and "x" in st.dtype.names and "u_sent" in st.dtype.names:
                X = np.array(st["x"], float)
                U = np.array(st["u_sent"][:N], float)
            out.append({"trial": k, "summary": summ, "summary_t": t_sum, "complete": complete,
                        "X": X, "U": U, "steps": st})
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
    except the index records, which are skipped unread (a 30-trial log has ~300000 message
    index entries); a chunk comes whole (Chunk: decoded by the caller). Raises EndOfFile at
    a cut; stops after the footer and the closing magic."""
    from mcap.stream_reader import StreamReader

    while True:
        head = fh.read(9)
        if len(head) < 9:
            raise EndOfFile()
        op, length = _RECORD_HEAD.unpack(head)
        if fh.tell() + length > size:
            raise EndOfFile()       # a record longer than the rest of the file: cut inside it
        if op in _INDEXES:
            fh.seek(length, 1)
            yield None          # read past: the caller's position moves on
            continue
        body = fh.read(length)
        if len(body) < length:
            raise EndOfFile()
        rec = next(StreamReader(io.BytesIO(head + body), skip_magic=True, emit_chunks=True,
                               record_size_limit=max(length + 9, 1)).records)
        if op == Opcode.ATTACHMENT:   # mcap's reader skips its CRC (0: none written)
            crc = int.from_bytes(body[-4:], "little")
            rec.crc_ok = crc == 0 or zlib.crc32(body[:-4]) == crc
        yield rec
        if op == Opcode.FOOTER:
            if fh.read(8) != b"\x89MCAP0\r\n":
                raise EndOfFile()
            return


def _stream(p: Path, log: Log, topics: set | None = None):
    """Batches of (topic, log_time, data) in file order, one per chunk (or top-level
    record), each complete or not at all; metadata, attachments, schemas and how the
    reading ended go to `log`. `topics`: only these (None: all)."""
    from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema

    size = p.stat().st_size
    topics_of: dict[int, str] = {}        # channel id -> topic
    schemas: dict[int, bytes] = {}
    n_messages = 0
    good = 0                              # end of the last complete record
    reason = ""
    data_end = footer = False

    def take(recs):
        """A batch of records (one chunk, or one top-level record): all or none."""
        nonlocal n_messages
        new_topics = dict(topics_of)
        batch = []
        for r in recs:
            if isinstance(r, Schema):
                schemas[r.id] = r.data
            elif isinstance(r, Channel):
                new_topics[r.id] = r.topic
                log.schemas[r.topic] = schemas.get(r.schema_id, b"")
            elif isinstance(r, (ChunkMessage, Message)):
                topic = new_topics.get(r.channel_id)
                if topic is None:
                    raise _Corrupt(f"message on unknown channel {r.channel_id}")
                if topics is None or topic in topics:
                    batch.append((topic, r.log_time, r.data))
                n_messages += 1
        topics_of.update(new_topics)
        return batch

    with open(p, "rb") as fh:
        head = fh.read(8)
        if head[:5] != b"\x89MCAP":
            raise UserError(f"{p}: not an MCAP file")
        if head == b"\x89MCAP0\r\n":
            good = 8
        try:
            if good != 8:
                raise EndOfFile()
            for rec in _top_records(fh, size):
                batch = None
                if rec is None:
                    pass
                elif isinstance(rec, Chunk):
                    batch = take(_chunk_records(rec))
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
                    yield batch
            good = fh.tell()
        except Exception as exc:  # noqa: BLE001 - any failure ends the readable prefix
            if isinstance(exc, GeneratorExit):
                raise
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
            elif length is None or good + 9 + length > size:
                reason = f"cut inside {name} record at byte {good}"
            else:
                why = str(exc) if isinstance(exc, _Corrupt) else f"{type(exc).__name__}: {exc}"
                reason = f"unreadable: {name} record at byte {good} ({why})"
            if data_end and not footer and good != size:
                reason += "; all data read"
            log.truncated = True
    log.recovered = (f"read {good} of {size} bytes ({n_messages} messages); "
                     + (reason if log.truncated else "complete"))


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
    for batch in _stream(p, log):
        json_part = [(topic, t, d) for topic, t, d in batch if topic not in BINARY]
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
        except (ValueError, _Corrupt) as exc:   # CRC-checked but not decodable: stop here
            log.truncated = True
            log.recovered = f"a chunk that does not decode ({exc}); the records before it"
            break
        for (topic, t, _), m in zip(json_part, decoded):
            log.messages.setdefault(topic, []).append((t, m))
        if fr is not None and len(fr):
            tx = int(np.count_nonzero(fr["flags"] & FLAG_TX))
            log.frame_counts["tx"] += tx
            log.frame_counts["rx"] += len(fr) - tx
            log.frame_counts["errors"] += int(np.count_nonzero(fr["flags"] & FLAG_ERROR))
            ids, n = np.unique(fr["id"], return_counts=True)
            for i, c in zip(ids.tolist(), n.tolist()):
                by_id[i] = by_id.get(i, 0) + c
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
                                           "steps", "misses", "aborted", "wall_s")} | {"trial": t["trial"]})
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
    return {"file": str(log.path), "truncated": log.truncated, "recovered": log.recovered, "trials": rows,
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


def print_summary(s: dict) -> None:
    print(f"{s['file']}: {s['method']}, {len(s['trials'])} trials ({s['accepted']} accepted)"
          + (f"  [file was cut short: {s.get('recovered') or 'read up to its last complete chunk'}]"
             if s["truncated"] else ""))
    print(f"{'trial':>5} {'cost':>11} {'true cost':>11} {'alpha':>8} {'accepted':>8} {'sweep ms':>9} "
          f"{'steps':>6} {'misses':>6}")
    for r in s["trials"]:
        f = lambda v, fmt: "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)
        print(f"{r['trial']:5d} {f(r.get('cost'), '11.5g')} {f(r.get('cost_true'), '11.5g')} "
              f"{f(r.get('alpha'), '8.4g')} {str(bool(r.get('accepted'))):>8} {f(r.get('sweep_ms'), '9.1f')} "
              f"{f(r.get('steps'), '6d')} {f(r.get('misses'), '6d')}")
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


# ---- plots ---------------------------------------------------------------------------------

def _arm_problem(log: Log):
    import tomllib
    cfg = from_dict(tomllib.loads(log.config_toml()))
    return cfg, cfg.make_problem()


def plot_session(log: Log, out_dir: str | Path) -> list[Path]:
    """Fig. 3 style: cost per trial; x_E, y_E against the desired path; the three torques
    with their bounds (trials in grey, the final one in black); step compute histogram."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trials = [t for t in log.trials() if t["complete"]]
    cut = f" (the file was cut short: {log.recovered})" if log.truncated else ""
    if not trials:
        raise UserError(f"{log.path}: no complete trial to plot{cut}")
    if "config" not in log.metadata:
        raise UserError(f"{log.path}: no session configuration in the log, nothing to plot{cut}")
    cfg, prob = _arm_problem(log)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    truth = {k: rows["q"] for k, rows in log.truth.items()}
    accepted = [t for t in trials if t["summary"].get("accepted")]
    final = min(accepted or trials, key=lambda t: t["summary"]["cost"])
    t_grid = np.arange(prob.N + 1) * prob.dt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    ax = axes[0, 0]
    costs = [t["summary"]["cost"] for t in trials]
    ax.semilogy([t["trial"] for t in trials], costs, "ko-", mfc="none")
    rej = [t for t in trials if not t["summary"].get("accepted")]
    ax.semilogy([t["trial"] for t in rej], [t["summary"]["cost"] for t in rej], "rx", label="rejected")
    ax.set_xlabel("trial")
    ax.set_ylabel("cost (measured)")
    ax.set_title("(a) cost per trial")
    ax.legend(fontsize=8)
    for col, (i, lab) in enumerate(((0, "x_E [m]"), (1, "y_E [m]")), start=1):
        ax = axes[0, col]
        for t in trials:
            q = np.array(truth[t["trial"]]) if t["trial"] in truth else t["X"][:, :3]
            ee = prob.kinematics.ee(q)[:, i]
            tt = t_grid[: len(ee)]
            if t is final:
                continue
            ax.plot(tt, ee, color="0.7", lw=0.8)
        q = np.array(truth[final["trial"]]) if final["trial"] in truth else final["X"][:, :3]
        ax.plot(t_grid[: len(q)], prob.kinematics.ee(q)[:, i], "k", lw=2, label="final")
        ax.plot(t_grid[:-1], prob.r_des[:, i], "k--", lw=1, label="desired")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(lab)
        ax.set_title(f"({'bc'[col - 1]}) end effector {lab[:3]}")
        ax.legend(fontsize=8)
    for i in range(3):
        ax = axes[1, i]
        for t in trials:
            if t is not final:
                ax.plot(t_grid[:-1], t["U"][:, i], color="0.7", lw=0.6)
        ax.plot(t_grid[:-1], final["U"][:, i], "k", lw=1.5)
        ax.axhline(prob.hi[i], color="k", ls=":", lw=1)
        ax.axhline(prob.lo[i], color="k", ls=":", lw=1)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"u{i + 1} [N m]")
        ax.set_title(f"({'def'[i]}) motor torque {i + 1}")
    fig.suptitle(f"{log.path.name}: {len(trials)} trials, final cost {final['summary']['cost']:.4g}"
                 + (" (file cut short: the complete trials)" if log.truncated else ""))
    fig.tight_layout()
    p = out / "session.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    comp = np.concatenate([t["steps"]["compute_us"][~t["steps"]["final"].astype(bool)] for t in trials])
    comp = comp[np.isfinite(comp)]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(comp, bins=100, color="0.3")
    ax.set_yscale("log")
    ax.set_xlabel("policy compute per step [us]")
    ax.set_ylabel("steps")
    ax.set_title(f"p50 {np.median(comp):.1f} us, p99 {np.percentile(comp, 99):.1f} us, max {comp.max():.0f} us")
    fig.tight_layout()
    p = out / "compute_hist.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def compare(paths: list[str], plot: str | None = None) -> list[dict]:
    rows = []
    finals = []
    for p in paths:
        log = open_log(p)
        s = summarize(log)
        rows.append({"file": p, "method": s["method"], "trials": len(s["trials"]),
                     "first": s["first_cost"], "best": s["best_cost"],
                     "best_true": min((r["cost_true"] for r in s["trials"] if r.get("accepted")
                                       and r.get("cost_true") is not None), default=float("nan"))})
        trials = [t for t in log.trials() if t["complete"]]
        if trials and "config" in log.metadata:
            finals.append((p, s["method"], min(trials, key=lambda t: t["summary"]["cost"]), log))
    ref = next((r["best"] for r in rows if r["method"] == "ff"), None)
    print(f"{'file':<40} {'method':>7} {'trials':>6} {'first':>10} {'best':>10} {'best (true)':>11}"
          + ("  % of FF" if ref else ""))
    for r in rows:
        pct = f"  {r['best'] / ref * 100:7.2f}" if ref else ""
        print(f"{Path(r['file']).name:<40} {r['method']:>7} {r['trials']:>6} {r['first']:10.5g} "
              f"{r['best']:10.5g} {r['best_true']:11.5g}{pct}")
    if plot and not finals:
        raise UserError(f"--plot {plot}: no complete trial in {', '.join(map(str, paths))} to plot")
    if plot and finals:
        Path(plot).parent.mkdir(parents=True, exist_ok=True)   # a missing folder is made
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        _, prob = _arm_problem(finals[0][3])
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        t = np.arange(prob.N + 1) * prob.dt
        for p, meth, tr, _ in finals:
            ee = prob.kinematics.ee(tr["X"][:, :3])
            for i in range(2):
                axes[i].plot(t, ee[:, i], label=f"{meth} ({Path(p).stem})")
        for i in range(2):
            axes[i].plot(t[:-1], prob.r_des[:, i], "k--", label="desired")
            axes[i].set_xlabel("t [s]")
            axes[i].set_ylabel("xy"[i] + "_E [m]")
            axes[i].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(plot, dpi=110)
        plt.close(fig)
        print(f"wrote {plot}")
    return rows


def export(path: str, fmt: str, out: str | None = None) -> Path:
    """The CAN traffic of a log as BLF, ASC or candump .log, through python-can's writers."""
    import can

    writers = {"blf": can.BLFWriter, "asc": can.ASCWriter, "log": can.CanutilsLogWriter}
    if fmt not in writers:
        raise UserError(f"--format {fmt!r}: expected one of blf, asc, log")
    log = open_log(path)
    if not sum(log.frames_by_id.values()):
        raise UserError(f"{path}: no CAN frames in this log")
    dest = Path(out) if out else Path(path).with_suffix(f".{fmt}")
    dest.parent.mkdir(parents=True, exist_ok=True)   # a missing folder is made, not refused
    writer = writers[fmt](str(dest))
    try:
        for t, f in frame_dicts(log.frames()):
            writer.on_message_received(can.Message(
                timestamp=t / 1e9, arbitration_id=f["id"], is_extended_id=f["extended"],
                dlc=f["dlc"], data=bytes(f["data"]), is_error_frame=f["error"],
                is_remote_frame=f.get("remote", False), is_rx=f["dir"] == "rx",
                channel=0))
    finally:
        writer.stop()
    return dest
