"""One MCAP file per session: one writer thread fed by a queue.

The mcap Writer is not thread-safe, and nothing on the hot path may wait on disk, so
every record goes through `McapLog.put` (a non-blocking queue put of plain Python
values) and a single thread encodes JSON and writes zstd chunks. A trial's per-step
data is handed over as arrays when the trial ends (while the drives are disabled), so
the 1 kHz loop never encodes anything; each completed trial's chunk is flushed before
the next trial starts, so an interrupted session keeps every completed trial.

Channels (JSON schema, Foxglove-plottable: flat numbers and fixed arrays, {sec, nsec} times):
  /can/frame          every CAN frame, both directions: dir, id, dlc, data, error
  /controller/step    per step: estimated x, dx, du, u (policy), u_sent, compute_us,
                      slack_us, miss, encoder counts and validity
  /plant/truth        GROUND TRUTH from the FMU (q, qd, x_E, y_E): never seen by the
                      controller; logged for analysis only
  /trial/summary      per trial: cost, alpha, accepted, sweep time, frame counts, timing
  /session/event      start, resume, interruption, faults, finish
Metadata "config" (the effective TOML) and "session"; attachments config.toml and the
FMU's modelDescription.xml.
"""
from __future__ import annotations

import json
import math
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

PROFILE = "hil-oc"

TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}


def _arr(n: int, item: str = "number") -> dict:
    return {"type": "array", "items": {"type": item}, "minItems": n, "maxItems": n}


SCHEMAS: dict[str, dict] = {
    "/can/frame": {
        "title": "hil_oc.CanFrame",
        "type": "object",
        "properties": {"timestamp": TIME, "trial": {"type": "integer"},
                       "dir": {"type": "string", "enum": ["tx", "rx"]},
                       "id": {"type": "integer"}, "extended": {"type": "boolean"},
                       "dlc": {"type": "integer"},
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
                       "frames_tx": {"type": "object"}, "frames_rx": {"type": "object"},
                       "done": {"type": "boolean"}, "reason": {"type": "string"}},
    },
    "/session/event": {
        "title": "hil_oc.SessionEvent",
        "type": "object",
        "properties": {"timestamp": TIME, "kind": {"type": "string"}, "text": {"type": "string"}},
    },
}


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


class McapLog:
    """The session's log file. `put(topic, t_ns, message)` from any thread; `close()`."""

    def __init__(self, path: str | Path, config_toml: str = "", session: dict | None = None,
                 model_description: bytes | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, compression=CompressionType.ZSTD, chunk_size=4 << 20)
        self._w.start(profile=PROFILE, library="hil-oc")
        self._channels = {}
        for topic, schema in SCHEMAS.items():
            sid = self._w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = self._w.register_channel(topic, "json", sid)
        now = time.time_ns()
        if config_toml:
            self._w.add_metadata("config", {"toml": config_toml})
            self._w.add_attachment(now, now, "config.toml", "application/toml", config_toml.encode())
        if session:
            self._w.add_metadata("session", {k: str(v) for k, v in session.items()})
        if model_description:
            self._w.add_attachment(now, now, "modelDescription.xml", "application/xml", model_description)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._seq = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        self._closed = False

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
        """Write out the current chunk (called at the end of each trial) and wait for it."""
        done = threading.Event()
        self._q.put(("flush", done))
        done.wait()
        if self.error:
            raise self.error

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._q.put(("close",))
        self._thread.join()
        self._fh.close()
        if self.error:
            raise self.error

    # -- the writer thread ------------------------------------------------------------
    def _write(self, topic, t_ns, message):
        data = json.dumps(_clean(message), separators=(",", ":")).encode()
        self._w.add_message(self._channels[topic], t_ns, data, t_ns, self._seq)
        self._seq += 1

    def _run(self):
        while True:
            item = self._q.get()
            kind = item[0]
            try:
                if kind == "msg":
                    self._write(*item[1:])
                elif kind == "raw":
                    _, topic, t_ns, data = item
                    self._w.add_message(self._channels[topic], t_ns, data, t_ns, self._seq)
                    self._seq += 1
                elif kind == "trial":
                    for topic, t_ns, msg in trial_messages(item[1]):
                        self._write(topic, t_ns, msg)
                elif kind == "flush":
                    if hasattr(self._w, "_finalize_chunk"):
                        self._w._finalize_chunk()  # mcap has no public chunk flush
                    self._fh.flush()
                    item[1].set()
                elif kind == "close":
                    self._w.finish()
                    self._fh.flush()
                    return
            except BaseException as exc:  # keep draining; report on flush/close
                self.error = exc
                if kind == "flush":
                    item[1].set()
                elif kind == "close":
                    return


def trial_messages(b: dict):
    """Messages of one trial from its arrays: frames, steps, truth (in time order per topic).

    b: trial, t0_ns and t0_perf (to map perf_counter seconds to wall ns), frames (list of
    (wall-clock s, dir, id, extended, dlc, data bytes, error)), x (N+1, 6), x_ref (N+1, 6) or
    None, u (N, 3), u_sent (N, 3), du (N, 3) or None, compute (N,), slack (N,), miss (N,),
    t_meas (N+1,), enc_raw (N+1, 3), enc_valid (N+1, 3), truth (dict q, qd, x_E, y_E,
    t (perf)) or None, steps (setpoints sent).
    """
    trial, t0_ns, t0p = b["trial"], b["t0_ns"], b["t0_perf"]

    def ns(tp):
        return t0_ns + int((tp - t0p) * 1e9) if tp == tp else t0_ns

    for (ts, d, cid, ext, dlc, data, err) in b["frames"]:  # ts: wall-clock seconds
        t = int(ts * 1e9)
        yield "/can/frame", t, {"timestamp": stamp(t), "trial": trial, "dir": d, "id": cid,
                                "extended": ext, "dlc": dlc, "data": list(data), "error": err}
    x, u, u_sent = b["x"], b["u"], b["u_sent"]
    N = u.shape[0]
    xref = b.get("x_ref")
    du = b.get("du")
    zeros3 = [0.0, 0.0, 0.0]
    for j in range(N + 1):
        t = ns(b["t_meas"][j])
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
            t = ns(truth["t"][j]) if "t" in truth else ns(b["t_meas"][min(j, N)])
            yield "/plant/truth", t, {"timestamp": stamp(t), "trial": trial, "j": j, "q": truth["q"][j],
                                      "qd": truth["qd"][j], "x_E": truth["x_E"][j], "y_E": truth["y_E"][j]}
