"""One MCAP file per session: one writer thread fed by a queue.

The mcap Writer is not thread-safe, and nothing on the hot path may wait on disk, so
every record goes through `McapLog.put` (a non-blocking queue put of plain Python
values) and a single thread encodes JSON and writes zstd chunks. A trial's per-step
data is handed over as arrays when the trial ends (while the drives are disabled), so
the 1 kHz loop never encodes anything. `flush()` (the session calls it when a trial ends)
closes the chunk in progress through mcap's public `Writer.flush()` and fsyncs the file,
so a session killed at any point (kill -9, power loss) keeps every completed trial; the
metadata and attachments are written and fsynced by the constructor, before any chunk.
A write error (disk full, file-size limit) stops all further writing, so the file keeps
a clean prefix, and is raised by the next `flush()`/`close()` as a one-line UserError.

Channels (JSON schema, Foxglove-plottable: flat numbers and fixed arrays, {sec, nsec} times):
  /can/frame          every CAN frame, both directions: dir, id, extended, remote, dlc, data,
                      error; stamped on one clock (time.time_ns when the frame passed the
                      controller's tap) and in time order within a trial
  /controller/step    per step: estimated x, dx, du, u (policy), u_sent, compute_us,
                      slack_us, miss, encoder counts and validity
  /plant/truth        GROUND TRUTH from the FMU (q, qd, x_E, y_E): never seen by the
                      controller; logged for analysis only
  /trial/summary      per trial: cost, alpha, accepted, sweep time, frame counts, timing
  /session/event      start, resume, interruption, faults, finish
  /fault/injected     every injected fault (can_bridge.faults): time, trial, step, kind, target,
                      action, CAN id, the frame's data after the fault, value, the fault's spec
Metadata "config" (the effective TOML) and "session"; attachments config.toml and the
FMU's modelDescription.xml.
"""
from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from plants.errors import UserError

PROFILE = "hil-oc"

TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
DRAFT = "https://json-schema.org/draft/2020-12/schema"

# Non-finite floats (a missed step's estimate, an aborted trial's cost) have no JSON form.
# A scalar one is left out of its message (readers use .get: None either way); an array
# item becomes null. Foxglove reads only "type" and "items"."type" (a "type" list such as
# ["number", "null"] makes it reject the whole channel), so a fixed-length number array
# keeps "items": {"type": "number"} for Foxglove and allows null per position through
# "prefixItems" (JSON Schema 2020-12: "items" then applies to no element).


def _arr(n: int, item: str = "number") -> dict:
    a = {"type": "array", "items": {"type": item}, "minItems": n, "maxItems": n}
    if item == "number":
        a["prefixItems"] = [{"type": ["number", "null"]}] * n
    return a


def _counts(*known: str) -> dict:
    """Frame counters by kind; Foxglove needs "properties" on every object."""
    return {"type": "object", "properties": {k: {"type": "integer"} for k in known},
            "additionalProperties": {"type": "integer"}}


SCHEMAS: dict[str, dict] = {
    "/can/frame": {
        "title": "hil_oc.CanFrame",
        "type": "object",
        "properties": {"timestamp": TIME, "trial": {"type": "integer"},
                       "dir": {"type": "string", "enum": ["tx", "rx"]},
                       "id": {"type": "integer"}, "extended": {"type": "boolean"},
                       "remote": {"type": "boolean"}, "dlc": {"type": "integer"},
                       "data": {"type": "array", "items": {"type": "integer"}, "maxItems": 64},
                       "error": {"type": "boolean"}},
    },
    "/controller/step": {
        "title": "hil_oc.ControllerStep",
        "type": "object",
        "properties": {"timestamp": TIME, "trial": {"type": "integer"}, "j": {"type": "integer"},
                       "x": _arr(6), "dx": _arr(6), "du": _arr(3), "u": _arr(3), "u_sent": _arr(3),
                       "compute_us": {"type": "number"}, "slack_us": {"type": "number"},
                       "miss": {"type": "boolean"}, "enc_raw": _arr(3, "integer"),
                       "enc_valid": _arr(3, "boolean"), "final": {"type": "boolean"}},
    },
    "/plant/truth": {
        "title": "hil_oc.PlantTruth (ground truth, never seen by the controller)",
        "type": "object",
        "properties": {"timestamp": TIME, "trial": {"type": "integer"}, "j": {"type": "integer"},
                       "q": _arr(3), "qd": _arr(3), "x_E": {"type": "number"},
                       "y_E": {"type": "number"}},
    },
    "/trial/summary": {
        "title": "hil_oc.TrialSummary",
        "type": "object",
        "properties": {"timestamp": TIME, "trial": {"type": "integer"}, "method": {"type": "string"},
                       "cost": {"type": "number"}, "cost_true": {"type": "number"},
                       "alpha": {"type": "number"}, "accepted": {"type": "boolean"},
                       "du_sum": {"type": "number"}, "cost_change": {"type": "number"},
                       "sweep_ms": {"type": "number"}, "steps": {"type": "integer"},
                       "wall_s": {"type": "number"}, "aborted": {"type": "boolean"},
                       "abort_reason": {"type": "string"}, "misses": {"type": "integer"},
                       "filled_steps": {"type": "integer"},
                       "compute_p50_us": {"type": "number"}, "compute_p99_us": {"type": "number"},
                       "compute_max_us": {"type": "number"},
                       "phases_us": {"type": "object", "properties": {
                           ph: {"type": "object", "properties": {q: {"type": "number"}
                                                                for q in ("p50", "p99", "max")}}
                           for ph in ("preparation", "feedback")}},
                       "frames_tx": _counts("sync", "rpdo", "total"), "frames_rx": _counts("total"),
                       "done": {"type": "boolean"}, "reason": {"type": "string"}},
    },
    "/model/params": {
        "title": "hil_oc.ModelParams (the controller's learned model after a trial)",
        "type": "object",
        "properties": {"timestamp": TIME, "trial": {"type": "integer"},
                       "trials": {"type": "integer"}, "samples": {"type": "integer"},
                       "updated": {"type": "boolean"},
                       "params": {"type": "object", "additionalProperties": {"type": "number"},
                                  "properties": {}},
                       "residual_rms": {"type": "array", "items": {"type": "number"}}},
    },
    "/session/event": {
        "title": "hil_oc.SessionEvent",
        "type": "object",
        "properties": {"timestamp": TIME, "kind": {"type": "string"}, "text": {"type": "string"}},
    },
    "/fault/injected": {   # can_bridge.faults: one message per injection
        "title": "hil_oc.FaultInjected",
        "type": "object",
        "properties": {"timestamp": TIME, "t_ns": {"type": "integer"}, "trial": {"type": "integer"},
                       "step": {"type": "integer"}, "fault": {"type": "integer"},
                       "kind": {"type": "string"}, "target": {"type": "string"},
                       "action": {"type": "string"}, "id": {"type": "integer"},
                       "data": {"type": "array", "items": {"type": "integer"}, "maxItems": 64},
                       "value": {"type": "number"}, "detail": {"type": "string"},
                       "spec": {"type": "string"}},
    },
}


for _schema in SCHEMAS.values():
    _schema["$schema"] = DRAFT


def stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _clean(v: Any) -> Any:
    """JSON-safe: numpy to Python, non-finite floats to None."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass       # not supported by every file system; the file's own fsync still holds
    finally:
        os.close(fd)


# Chunking (measured on a 6-trial session of 1 s trials, 72 k messages, 13.3 MB of JSON):
# 4 MB chunks closed at every trial end 3.41 MB, 1 MB 3.42 MB, one chunk per trial
# 3.41 MB, no flush at all (the old, dead-code behaviour) 3.43 MB, unchunked 15.6 MB.
# The chunk size hardly matters (a third of the file is mcap's per-message index, which
# Foxglove's indexed reader needs, so it stays), so the 4 MB bound stays for the writer's
# memory and for Foxglove's random access; what matters is that `Writer.flush()` (public
# since mcap 1.6) closes the chunk at the trial boundary.
CHUNK_SIZE = 4 << 20


class McapLog:
    """The session's log file. `put(topic, t_ns, message)` from any thread; `flush()` at
    the end of each trial (everything put so far is then on disk); `close()`."""

    def __init__(self, path: str | Path, config_toml: str = "", session: dict | None = None,
                 model_description: bytes | None = None):
        self.path = Path(path)
        self.error: BaseException | None = None
        self._closed = False
        self._broken = False          # a write failed: nothing more goes to the file
        if not callable(getattr(Writer, "flush", None)):
            raise UserError("harness needs mcap >= 1.6 (Writer.flush); "
                            ".venv/bin/pip install 'mcap>=1.6,<2'")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "wb")
        except OSError as exc:
            raise UserError(f"log {self.path}: cannot create ({exc.strerror or exc})") from None
        try:
            self._w = Writer(self._fh, compression=CompressionType.ZSTD, chunk_size=CHUNK_SIZE)
            self._w.start(profile=PROFILE, library="hil-oc")
            # metadata and attachments first: they go straight to the file (not into a
            # chunk), so they are readable from a file cut anywhere after them
            now = time.time_ns()
            if config_toml:
                self._w.add_metadata("config", {"toml": config_toml})
            if session:
                self._w.add_metadata("session", {k: str(v) for k, v in session.items()})
            if config_toml:
                self._w.add_attachment(now, now, "config.toml", "application/toml", config_toml.encode())
            if model_description:
                self._w.add_attachment(now, now, "modelDescription.xml", "application/xml",
                                       model_description)
            # schemas and channels go into the first chunk, in front of its messages
            self._channels = {}
            for topic, schema in SCHEMAS.items():
                sid = self._w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
                self._channels[topic] = self._w.register_channel(topic, "json", sid)
            self._sync()
            _fsync_dir(self.path.parent)   # the new file's directory entry, for power loss
        except OSError as exc:
            self._fh_close()
            raise self._user_error(exc) from None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._seq = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    # -- producers (any thread) ---------------------------------------------------
    def put(self, topic: str, t_ns: int, message: dict) -> None:
        self._q.put(("msg", topic, t_ns, message))

    def put_raw(self, topic: str, t_ns: int, data: bytes) -> None:
        """An already encoded message (copied from another log on resume)."""
        self._q.put(("raw", topic, t_ns, data))

    def put_trial(self, bundle: dict) -> None:
        """A whole trial's arrays, encoded by the writer thread (see trial_messages)."""
        self._q.put(("trial", bundle))

    def flush(self) -> None:
        """Close the chunk in progress and fsync: on return, everything put so far (before
        this call, from this thread) is on disk. Raises the writer's error, if any."""
        if self._closed:
            self._raise()
            return
        done = threading.Event()
        self._q.put(("flush", done))
        self._wait(done)
        self._raise()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        done = threading.Event()
        self._q.put(("close", done))
        self._wait(done)
        self._thread.join(timeout=5.0)
        self._fh_close()
        self._raise()

    # -- errors ---------------------------------------------------------------------
    def _user_error(self, exc: OSError) -> UserError:
        return UserError(f"log {self.path}: cannot write ({exc.strerror or exc})")

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def _wait(self, done: threading.Event) -> None:
        """Wait for the writer thread to get to `done`; never forever if it has died."""
        while not done.wait(0.5):
            if not self._thread.is_alive():
                if self.error is None:
                    self.error = UserError(f"log {self.path}: the writer thread stopped")
                return

    def _fail(self, exc: BaseException) -> None:
        """The first write error: kept for flush/close; nothing more is written."""
        self._broken = True
        if self.error is None:
            self.error = self._user_error(exc) if isinstance(exc, OSError) else exc

    def _fh_close(self) -> None:
        try:
            self._fh.close()
        except OSError as exc:   # buffered bytes that cannot be written (disk still full)
            if self.error is None:
                self.error = self._user_error(exc)

    # -- the writer thread ------------------------------------------------------------
    def _sync(self):
        self._w.flush()            # public (mcap >= 1.6): finish the open chunk, flush the stream
        os.fsync(self._fh.fileno())

    def _write(self, topic, t_ns, message):
        msg = {k: v for k, v in _clean(message).items() if v is not None}   # see DRAFT
        data = json.dumps(msg, separators=(",", ":")).encode()
        self._w.add_message(self._channels[topic], t_ns, data, t_ns, self._seq)
        self._seq += 1

    def _run(self):
        # One item at a time, in put order: a trial's summary (put after its steps and
        # frames) is written after them, so a cut file never holds a summary without them.
        while True:
            item = self._q.get()
            kind = item[0]
            try:
                if self._broken:
                    pass           # keep a clean prefix on disk: no record after a failed one
                elif kind == "msg":
                    self._write(*item[1:])
                elif kind == "raw":
                    _, topic, t_ns, data = item
                    self._w.add_message(self._channels[topic], t_ns, data, t_ns, self._seq)
                    self._seq += 1
                elif kind == "trial":
                    for topic, t_ns, msg in trial_messages(item[1]):
                        self._write(topic, t_ns, msg)
                elif kind == "flush":
                    self._sync()
                elif kind == "close":
                    self._w.finish()
                    self._fh.flush()
                    os.fsync(self._fh.fileno())
            except BaseException as exc:  # noqa: BLE001 - reported by flush/close
                self._fail(exc)
            finally:
                if kind in ("flush", "close"):
                    item[1].set()   # waiters are released whatever happened
            if kind == "close":
                return


def frame_message(trial: int, frame: tuple) -> dict:
    """The /can/frame message of a tapped frame (t_ns, dir, id, extended, remote, dlc, data,
    error), as harness.trial.FrameBuffer records it."""
    t, d, cid, ext, rtr, dlc, data, err = frame
    return {"timestamp": stamp(t), "trial": trial, "dir": d, "id": cid, "extended": ext,
            "remote": rtr, "dlc": dlc, "data": list(data), "error": err}


def trial_messages(b: dict):
    """Messages of one trial from its arrays: frames, steps, truth (in time order per topic).

    b: trial, t0_ns and t0_perf (to map perf_counter seconds to wall ns), frames (list of
    FrameBuffer tuples, see frame_message), x (N+1, 6), x_ref (N+1, 6) or
    None, u (N, 3), u_sent (N, 3), du (N, 3) or None, compute (N,), slack (N,), miss (N,),
    t_meas (N+1,), enc_raw (N+1, 3), enc_valid (N+1, 3), truth (dict q, qd, x_E, y_E,
    t (perf)) or None, steps (setpoints sent).
    """
    trial, t0_ns, t0p = b["trial"], b["t0_ns"], b["t0_perf"]

    def ns(tp):
        return t0_ns + int((tp - t0p) * 1e9)

    # a step's time: when its answer was complete, else when its SYNC left (a missed step
    # has no answer time); never earlier than the step before, so the channel stays ordered
    t_meas = np.asarray(b["t_meas"], float)
    t_sync = np.asarray(b.get("t_sync", t_meas), float)
    t_step = np.where(np.isfinite(t_meas), t_meas, t_sync)
    t_step = np.where(np.isfinite(t_step), t_step, t0p)
    t_step = np.maximum.accumulate(t_step)

    for f in sorted(b["frames"], key=lambda f: f[0]):   # two threads tap: restore time order
        yield "/can/frame", f[0], frame_message(trial, f)
    x, u, u_sent = b["x"], b["u"], b["u_sent"]
    N = u.shape[0]
    xref = b.get("x_ref")
    du = b.get("du")
    zeros3 = [0.0, 0.0, 0.0]
    for j in range(N + 1):
        t = ns(t_step[j])
        final = j == N
        xj = x[j]
        msg = {"timestamp": stamp(t), "trial": trial, "j": j, "x": xj,
               "dx": (xj - xref[j]) if xref is not None else [0.0] * 6,
               "du": zeros3 if final or du is None else du[j],
               "u": zeros3 if final else u[j], "u_sent": zeros3 if final else u_sent[j],
               "compute_us": 0.0 if final else b["compute"][j] * 1e6,
               "slack_us": 0.0 if final else b["slack"][j] * 1e6,
               "miss": False if final else bool(b["miss"][j]),
               "enc_raw": b["enc_raw"][j], "enc_valid": b["enc_valid"][j], "final": final}
        yield "/controller/step", t, msg
    truth = b.get("truth")
    if truth is not None:
        for j in range(len(truth["q"])):
            t = ns(truth["t"][j]) if "t" in truth else ns(t_step[min(j, N)])
            yield "/plant/truth", t, {"timestamp": stamp(t), "trial": trial, "j": j, "q": truth["q"][j],
                                      "qd": truth["qd"][j], "x_E": truth["x_E"][j], "y_E": truth["y_E"][j]}
