"""One MCAP file per session, written by its own process.

Nothing on the hot path may wait on disk, and encoding a trial (~12000 messages) takes
tens of milliseconds of interpreter time, so the file is written by a child process
(`writer_main`) on the machine's other core: `McapLog.put*` pickle plain values and arrays
down a pipe, and the child encodes (protobuf in bulk, JSON), compresses (zstd chunks) and
writes. A trial's per-step data is handed over as arrays when the trial ends (the drives
disabled). `flush()` closes the chunk in progress through mcap's public `Writer.flush()`
and fsyncs the file; the session asks for it when a trial ends (`flush_begin`) and waits
for it (`flush_wait`) after the next offline sweep, before the trial is reported or the
next one starts, so a session killed at any point keeps every reported trial. If the
session dies (kill -9), the child writes what it was given and finishes the file. The
metadata and attachments are written and fsynced before the constructor returns. A write
error (disk full, file-size limit) stops all further writing, so the file keeps a clean
prefix, and is raised by the next flush or `close()` as a one-line UserError.

Channels. Per step and per frame, protobuf (harness.log.channels: encoded in bulk per trial,
schema = the FileDescriptorSet, Foxglove-readable):
  /can/frames         every CAN frame, both directions, batched per SYNC cycle: time (one
                      clock: time.time_ns when the frame passed the controller's tap), id,
                      flags (tx, extended, remote, error), dlc, data; in time order
  /controller/step    per step: estimated x, dx, du, u (policy), u_sent, compute_us,
                      slack_us, policy_us, miss, encoder counts and validity
  /plant/truth        GROUND TRUTH from the FMU (q, qd, x_E, y_E): never seen by the
                      controller; logged for analysis only
Per trial and per event, JSON (JSON schema; flat numbers and fixed arrays, {sec, nsec} times):
  /trial/summary      per trial: cost, alpha, accepted, sweep time, frame counts, timing
  /model/params       the controller's learned model after a trial
  /session/event      start, resume, interruption, faults, finish
  /fault/injected     every injected fault (can_bridge.faults): time, trial, step, kind, target,
                      action, CAN id, the frame's data after the fault, value, the fault's spec
Metadata "config" (the effective TOML) and "session"; attachments config.toml and the
FMU's modelDescription.xml.
"""
from __future__ import annotations

import fcntl
import json
import math
import os
import pickle
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from harness.log.channels import (PACKAGE, TOPICS as BINARY_TOPICS, encode_fixed, encode_frames,
                                  file_descriptor_set)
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
                       "policy_p50_us": {"type": "number"}, "policy_p99_us": {"type": "number"},
                       "phases_us": {"type": "object", "properties": {
                           ph: {"type": "object", "properties": {q: {"type": "number"}
                                                                for q in ("p50", "p99", "max")}}
                           for ph in ("preparation", "feedback")}},
                       "frames_tx": _counts("sync", "rpdo", "total"), "frames_rx": _counts("total"),
                       "done": {"type": "boolean"}, "reason": {"type": "string"}},
    },
    "/model/params": {
        "title": "hil_oc.ModelParams",
        "description": "the controller's learned model after a trial",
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


class LogExists(UserError):
    """The log's file exists and was not to be replaced."""


def exists_message(path: Path) -> str:
    try:
        st = path.stat()
        empty = stat.S_ISREG(st.st_mode) and st.st_size == 0
    except OSError:
        empty = False
    what = " (an empty file: a session that died before it wrote anything)" if empty else ""
    return f"log {path} exists{what}; use --overwrite to replace it"


def _claim(path: Path, replace: bool) -> int:
    """Create the log's file (exclusively, unless `replace`) and lock it for this session's
    life: the check and the create are one step, and two sessions never write one file. A
    one-line UserError otherwise. Returns the locked descriptor (closed by McapLog.close)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | (0 if replace else os.O_EXCL)
        fd = os.open(path, flags, 0o644)
    except FileExistsError:
        raise LogExists(exists_message(path)) from None
    except OSError as exc:
        raise UserError(f"log {path}: cannot create ({exc.strerror or exc})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise UserError(f"log {path}: another session is writing it") from None
    if stat.S_ISREG(os.fstat(fd).st_mode):
        os.ftruncate(fd, 0)     # replacing: only once it is ours
    return fd


class McapLog:
    """The session's log file, written by a child process (see the module docstring).
    `put(topic, t_ns, message)` from any thread; `flush()` at the end of each trial
    (everything put so far is then on disk), or `flush_begin()` now and `flush_wait()`
    later, so the encoding overlaps the next offline sweep; `close()`."""

    def __init__(self, path: str | Path, config_toml: str = "", session: dict | None = None,
                 model_description: bytes | None = None, replace: bool = False,
                 viewer: dict | None = None, live: int | None = None,
                 proc: subprocess.Popen | None = None):
        self.path = Path(path)
        self.error: BaseException | None = None
        self.encode_s: list[float] = []   # per trial: encoding and writing its messages [s]
        self._closed = False
        self._pending = 0                 # flushes asked for and not yet answered
        self._live_port = None
        self._lock = threading.Lock()     # one sender at a time on the pipe
        if not callable(getattr(Writer, "flush", None)):
            raise UserError("harness needs mcap >= 1.6 (Writer.flush); "
                            ".venv/bin/pip install 'mcap>=1.6,<2'")
        self._claim = _claim(self.path, replace)   # held until close: one session per file
        try:
            self._proc = proc if proc is not None else spawn_writer()
            self._out, self._in = self._proc.stdin, self._proc.stdout
            self._send(("start", str(self.path), config_toml, session or {},
                        model_description, viewer, live))
            self._answer()            # the metadata and attachments are on disk (or the error)
            self._raise()
            self.live_port = self._live_port
        except BaseException:
            child = getattr(self, "_proc", None)
            if child is not None:
                discard_writer(child)
            self._release(unlink=self._empty())   # a writer that never wrote leaves no file
            raise

    # -- producers (any thread) ---------------------------------------------------
    def _send(self, item) -> None:
        with self._lock:
            if self._closed and item[0] != "close":
                return
            try:
                pickle.dump(item, self._out, protocol=pickle.HIGHEST_PROTOCOL)
                self._out.flush()
            except (OSError, ValueError):   # the writer is gone: flush/close report it
                self._gone()

    def put(self, topic: str, t_ns: int, message: dict) -> None:
        self._send(("msg", topic, t_ns, message))

    def put_raw(self, topic: str, t_ns: int, data: bytes) -> None:
        """An already encoded message (copied from another log on resume)."""
        self._send(("raw", topic, t_ns, data))

    def put_trial(self, bundle: dict) -> None:
        """A whole trial's arrays, encoded by the writer (see trial_messages)."""
        self._send(("trial", bundle))

    def put_frames(self, trial: int, frames) -> None:
        """Tapped frames (FrameBuffer records or tuples) outside a trial's bundle, e.g. after
        the last trial."""
        self._send(("frames", trial, frames))

    def flush_begin(self) -> None:
        """Ask for a flush without waiting for it (flush_wait waits)."""
        if not self._closed:
            self._send(("flush",))
            self._pending += 1

    def flush_wait(self) -> None:
        """Wait for every flush asked for: on return, everything put before them is on disk
        (chunk closed, fsync). Raises the writer's error, if any."""
        while self._pending and self.error is None:
            self._answer()
            self._pending -= 1
        self._pending = 0
        self._raise()

    def flush(self) -> None:
        """Close the chunk in progress and fsync: on return, everything put so far (before
        this call, from this thread) is on disk. Raises the writer's error, if any."""
        self.flush_begin()
        self.flush_wait()

    def close(self) -> None:
        if self._closed:
            return
        self.flush_wait_quietly()
        self._send(("close",))
        self._closed = True
        if self.error is None:
            self._answer()
        for f in (self._out, self._in):
            try:
                f.close()
            except OSError:
                pass
        try:
            self._proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._release(unlink=self._empty())
        self._raise()

    def _empty(self) -> bool:
        """Nothing was written (the writer died before the header): not a log to keep. Only
        a regular file counts (never unlink /dev/full)."""
        try:
            st = self.path.stat()
        except OSError:
            return False
        return stat.S_ISREG(st.st_mode) and st.st_size == 0

    def _release(self, unlink: bool = False) -> None:
        fd, self._claim = self._claim, None
        if fd is None:
            return
        if unlink:
            try:
                self.path.unlink()
            except OSError:
                pass
        os.close(fd)      # the lock goes with it

    def flush_wait_quietly(self) -> None:
        try:
            self.flush_wait()
        except UserError:
            pass      # kept in self.error: close() raises it

    # -- answers and errors -------------------------------------------------------------
    def _answer(self) -> None:
        """One answer of the writer: ("ok", encode times) or ("error", text)."""
        try:
            kind, value, *extra = pickle.load(self._in)
        except (EOFError, OSError, pickle.UnpicklingError):
            self._gone()
            return
        if extra:       # the start's answer: what the writer process opened
            self._live_port = extra[0].get("live_port")
        if kind == "error":
            if self.error is None:
                self.error = UserError(value)
        else:
            self.encode_s.extend(value)

    def _gone(self) -> None:
        if self.error is None:
            self.error = UserError(f"log {self.path}: the writer process stopped")

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error


# the writer process: its argument is the import path, so it imports this module as its
# parent does (an editable install, a test's sys.path), before its first item arrives
_BOOT = ("import json, sys; sys.path[:0] = json.loads(sys.argv[1]); "
         "from harness.log.writer import writer_boot; writer_boot()")


def spawn_writer() -> subprocess.Popen:
    """A writer process for the next McapLog (its `proc`): it imports while its parent
    goes on (0.3 s of a session's start, on the other core), and creates no file until
    the log starts; one that is never used ends at the end of its stdin (or a kill)."""
    # subprocess (not multiprocessing: a Dask worker is a daemonic process, which
    # multiprocessing forbids children), in its own session so the terminal's Ctrl-C
    # reaches only the session, which then closes the log
    return subprocess.Popen([sys.executable, "-c", _BOOT, json.dumps(sys.path)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True)


def discard_writer(proc: subprocess.Popen) -> None:
    """A writer process that is not (or no longer) wanted: gone, and reaped."""
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def writer_boot() -> None:
    try:
        start = pickle.load(sys.stdin.buffer)
    except (EOFError, OSError, pickle.UnpicklingError):
        return          # never used: no file
    writer_main(start)


def writer_main(start: tuple) -> None:
    """The writer process: records from stdin, in order, into the MCAP file; answers on
    stdout. It runs on after its parent dies (kill -9): the end of stdin is its signal to
    finish the file."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the session's to handle
    signal.signal(signal.SIGTERM, signal.SIG_IGN)   # so is SIGTERM: it closes the log
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr                         # stdout is the answer pipe

    def answer(a) -> None:
        try:
            pickle.dump(a, out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()
        except OSError:
            pass      # the session is gone; the file is still finished

    _, path, config_toml, session, model_description, viewer, live = start
    w = _Writer(Path(path))
    answer(w.start(config_toml, session, model_description, viewer, live))
    while True:
        try:
            item = pickle.load(inp)
        except (EOFError, OSError, pickle.UnpicklingError):  # the session is gone: close the file
            w.finish()
            return
        kind = item[0]
        w.handle(item)
        if kind in ("flush", "close"):
            answer(w.answer())
        if kind == "close":
            return


class _Writer:
    """The MCAP writer of the writer process."""

    def __init__(self, path: Path):
        self.path = path
        self.error: str | None = None   # the first write error: nothing more is written
        self.encode_s: list[float] = []
        self._seq = 0
        self._fh = None
        self._w = None
        self._viewer = self._live = None
        self.live_port = None

    def _fail(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = (f"log {self.path}: cannot write ({exc.strerror or exc})"
                          if isinstance(exc, OSError) else f"log {self.path}: {type(exc).__name__}: {exc}")

    def answer(self):
        """("ok", encode times since the last answer) or ("error", the first write error)."""
        if self.error is not None:
            return ("error", self.error)
        out, self.encode_s = self.encode_s, []
        return ("ok", out)

    def start(self, config_toml: str, session: dict, model_description, viewer=None, live=None):
        try:
            self._fh = open(self.path, "wb")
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
            fds = file_descriptor_set()
            for topic, name in BINARY_TOPICS.items():
                sid = self._w.register_schema(f"{PACKAGE}.{name}", "protobuf", fds)
                self._channels[topic] = self._w.register_channel(topic, "protobuf", sid)
            for topic, schema in SCHEMAS.items():
                sid = self._w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
                self._channels[topic] = self._w.register_channel(topic, "json", sid)
            if viewer is not None:   # the arm for Foxglove's 3D panel (harness/log/viewer.py)
                self._start_viewer(viewer, live, now)
            # the channel table again, outside any chunk: a reader still knows the topics
            # when the first chunk (which defines them) is damaged
            self._w.add_metadata("channels", {str(cid): topic for topic, cid in self._channels.items()})
            self._sync()
            _fsync_dir(self.path.parent)   # the new file's directory entry, for power loss
        except BaseException as exc:  # noqa: BLE001 - reported to the session
            self._fail(exc)
        return (*self.answer(), {"live_port": self.live_port})

    def _start_viewer(self, geom: dict, live, now: int) -> None:
        from harness.log import viewer
        self._w.add_attachment(now, now, "arm.urdf", "application/xml", viewer.urdf(geom["lengths"]).encode())
        schemas = {}
        for topic, name in viewer.PROTO.items():
            if topic.startswith("/arm/true/") and geom["true_lengths"] is None:
                continue
            data = viewer.descriptor_set(name)
            sid = self._w.register_schema(name, "protobuf", data)
            self._channels[topic] = self._w.register_channel(topic, "protobuf", sid)
            schemas[topic] = ("protobuf", name, data)
        for topic, schema in viewer.SCHEMAS.items():
            data = json.dumps(schema).encode()
            sid = self._w.register_schema(schema["title"], "jsonschema", data)
            self._channels[topic] = self._w.register_channel(topic, "json", sid)
            schemas[topic] = ("jsonschema", schema["title"], data)
        for topic in ("/trial/summary", "/session/event", "/fault/injected", "/controller/step"):
            if topic in SCHEMAS:
                data = json.dumps(SCHEMAS[topic]).encode()
                schemas[topic] = ("jsonschema", SCHEMAS[topic]["title"], data)
            else:
                schemas[topic] = ("protobuf", f"{PACKAGE}.{BINARY_TOPICS[topic]}", file_descriptor_set())
        self._viewer = viewer.Viewer(geom)
        if live is not None:
            self._live = viewer.Live(live, schemas)
            self.live_port = self._live.port
        self._emit(self._viewer.start(now))

    def _emit(self, msgs: list, also_live: list = ()) -> None:
        for topic, t_ns, data in msgs:
            self._add(topic, t_ns, data)
        if self._live is not None and (msgs or also_live):
            self._live.send(sorted([*also_live, *msgs], key=lambda m: m[1]))   # played in time order

    def _sync(self):
        self._w.flush()            # public (mcap >= 1.6): finish the open chunk, flush the stream
        os.fsync(self._fh.fileno())

    def _write(self, topic, t_ns, message):
        msg = {k: v for k, v in _clean(message).items() if v is not None}   # see DRAFT
        data = json.dumps(msg, separators=(",", ":")).encode()
        self._add(topic, t_ns, data)
        if self._viewer is not None:
            self._emit(self._viewer.summary(t_ns, msg) if topic == "/trial/summary" else [],
                       [(topic, t_ns, data)])

    def _add(self, topic, t_ns, data: bytes):
        self._w.add_message(self._channels[topic], t_ns, data, t_ns, self._seq)
        self._seq += 1

    def handle(self, item):
        """One item, in put order: a trial's summary (put after its steps and frames) is
        written after them, so a cut file never holds a summary without them."""
        kind = item[0]
        try:
            if self.error is not None:
                pass           # keep a clean prefix on disk: no record after a failed one
            elif kind == "msg":
                self._write(*item[1:])
            elif kind == "raw":
                self._add(*item[1:])
            elif kind == "trial":
                t = time.perf_counter()
                steps = []
                for topic, t_ns, data in trial_messages(item[1]):
                    self._add(topic, t_ns, data)
                    if topic == "/controller/step" and self._live is not None:
                        steps.append((topic, t_ns, data))
                if self._viewer is not None:
                    times = step_times(item[1])
                    if self._live is not None:   # live: the scene again first, for late viewers
                        steps = self._viewer.scene_now(int(times[0])) + steps
                    self._emit(self._viewer.trial(item[1], times), steps)
                self.encode_s.append(time.perf_counter() - t)
            elif kind == "frames":
                for t_ns, data in encode_frames(item[1], item[2]):
                    self._add("/can/frames", t_ns, data)
            elif kind == "flush":
                self._sync()
            elif kind == "close":
                self.finish()
        except BaseException as exc:  # noqa: BLE001 - reported by flush/close
            self._fail(exc)

    def finish(self) -> None:
        if self._live is not None:     # what is queued plays out (a few seconds at most)
            self._live.stop(drain_s=10.0)
            self._live = None
        try:
            if self.error is None and self._w is not None:
                self._w.finish()
                self._fh.flush()
                os.fsync(self._fh.fileno())
        except BaseException as exc:  # noqa: BLE001
            self._fail(exc)
        finally:
            if self._fh is not None:
                try:
                    self._fh.close()
                except OSError as exc:   # buffered bytes that cannot be written (disk still full)
                    self._fail(exc)


def step_times(b: dict) -> np.ndarray:
    """Each step's log time [ns]: when its answer was complete, else when its SYNC left (a
    missed step has no answer time); never earlier than the step before, so the channel
    stays ordered."""
    t0_ns, t0p = b["t0_ns"], b["t0_perf"]
    t_meas = np.asarray(b["t_meas"], float)
    t_sync = np.asarray(b.get("t_sync", t_meas), float)
    t_step = np.where(np.isfinite(t_meas), t_meas, t_sync)
    t_step = np.where(np.isfinite(t_step), t_step, t0p)
    return t0_ns + ((np.maximum.accumulate(t_step) - t0p) * 1e9).astype(np.int64)


def trial_messages(b: dict):
    """(topic, log time, encoded message) of one trial from its arrays: frame batches, steps,
    truth (in time order per topic).

    b: trial, t0_ns and t0_perf (to map perf_counter seconds to wall ns), frames (list of
    FrameBuffer records or tuples), x (N+1, 6), x_ref (N+1, 6) or None, u (N, 3), u_sent (N, 3), du
    (N, 3) or None, compute (N,), slack (N,), policy (N,) or None, miss (N,), t_meas (N+1,),
    t_sync (N+1,), enc_raw (N+1, 3), enc_valid (N+1, 3), truth (dict q, qd, x_E, y_E) or None.
    """
    trial = b["trial"]
    t_step = step_times(b)

    for t, data in encode_frames(trial, b["frames"]):
        yield "/can/frames", t, data
    x, u = np.asarray(b["x"], float), np.asarray(b["u"], float)
    N = u.shape[0]

    def steps(a, width):        # (N, width) -> (N + 1, width): the final step has zeros
        out = np.zeros((N + 1, width))
        if a is not None:
            out[:N] = np.asarray(a, float).reshape(N, width)
        return out

    def per_step(a):
        out = np.zeros(N + 1)
        if a is not None:
            out[:N] = np.asarray(a, float)[:N]
        return out

    xref = b.get("x_ref")
    final = np.zeros(N + 1, bool)
    final[N] = True
    cols = {"trial": np.full(N + 1, trial), "j": np.arange(N + 1), "x": x,
            "dx": x - np.asarray(xref, float) if xref is not None else np.zeros((N + 1, 6)),
            "du": steps(b.get("du"), 3), "u": steps(u, 3), "u_sent": steps(b["u_sent"], 3),
            "compute_us": per_step(b["compute"]) * 1e6, "slack_us": per_step(b["slack"]) * 1e6,
            "policy_us": per_step(b.get("policy")) * 1e6,
            "miss": np.append(np.asarray(b["miss"], bool)[:N], False),
            "enc_raw": np.asarray(b["enc_raw"]), "enc_valid": np.asarray(b["enc_valid"], bool),
            "final": final}
    for t, data in zip(t_step.tolist(), encode_fixed("ControllerStep", cols)):
        yield "/controller/step", t, data
    truth = b.get("truth")
    if truth is not None:
        M = len(truth["q"])
        t = t_step[np.minimum(np.arange(M), N)]
        cols = {"trial": np.full(M, trial), "j": np.arange(M), "q": truth["q"], "qd": truth["qd"],
                "x_E": truth["x_E"], "y_E": truth["y_E"]}
        for tt, data in zip(t.tolist(), encode_fixed("PlantTruth", cols)):
            yield "/plant/truth", tt, data
