"""Faults as configuration: what to break, where, when; injected at the wire or inside the
stand-in hardware, never in the controller.

A fault is a kind, a target, a window and parameters. In the session TOML, one table per
fault (a top-level array of tables), or `hil run --fault SPEC` with the compact form
`kind:target,key=value,...`:

    [[faults]]
    kind = "drop"            # what happens (KINDS below)
    target = "rpdo1"         # which frames / encoder / drive (see "Targets")
    trials = "1-"            # window: trials (int, "a-b", "a-" or [a, b]) ...
    steps = "50-99"          # ... and SYNC steps j of the trial, or time = "0.05-0.1" (s)
    every = 10               # selector: every k-th match, p = probability, count = at most n
                             # per trial, seed (of p and of random parameters)

    --fault drop:rpdo1,trials=1-,steps=50-99,every=10

Where each kind acts (layers):

    wire     a `FaultyPort` around the plant node's hot-path port: the plant's side is the
             "hardware" side, so these are faults of the wire or of the device. SYNC and
             RPDO1 are faulted on their way into the plant, encoder, TPDO1 and bench truth
             frames on their way out. Service frames (SDO, NMT, EMCY, heartbeats) pass.
    encoder  `Encoders.hook`: the AS5045 reading before it is framed.
    drive    `PlantNode.drive_hook`: the torque the motor really makes, what the drive
             reports, its fault state.
    plant    FMU parameter changes at the reset that starts a trial (ArmFMU.params); a
             process kill (the plant thread stopped in-process, SIGKILL of a `hil plant`
             child).
    host     the controller's host: `RigFaults.wrap_policy` delays the policy call (the
             session wraps each trial's policy; the controller's code is not touched).

Steps: j = 0..N counts the SYNCs of a trial as they reach the fault layer (the controller's
j); a setpoint that answers SYNC j, and the plant's answer to it, are in step j. Trials
count the plant's bench resets (`first_trial` on resume). Nothing is injected before the
first reset (connection set-up).

`FaultLayer(specs, period).install(node)` puts the layer around a PlantNode (nothing is
installed for an empty list: no cost on the hot path); `PlantProcess.faults` carries the
specs to a plant child process as JSON. Every injection is a record (time, trial, step,
fault index, kind, target, action, CAN id, data, value, detail) that the session logs on
/fault/injected: `RigFaults.take()` after each trial (in-process from a queue, from a
child through a JSON-lines file).
"""
from __future__ import annotations

import collections
import json
import math
import os
import random
import re
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from can_bridge.wire import codec
from can_bridge.device.cia402 import State
from plants.errors import UserError

INF = 1 << 62   # an open upper bound of a window

# ---------------------------------------------------------------------------- targets

RX_IDS = (codec.SYNC_ID,) + codec.DRIVE_RPDO_IDS                       # into the plant
TX_IDS = codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS + codec.TRUTH_IDS    # out of the plant

FRAME_NAMES: dict[str, tuple[int, ...]] = {
    "sync": (codec.SYNC_ID,), "rpdo": codec.DRIVE_RPDO_IDS, "tpdo": codec.DRIVE_TPDO_IDS,
    "encoder": codec.ENCODER_IDS, "truth": codec.TRUTH_IDS, "all": RX_IDS + TX_IDS,
}
for _i in range(3):
    FRAME_NAMES[f"rpdo{_i + 1}"] = (codec.DRIVE_RPDO_IDS[_i],)
    FRAME_NAMES[f"tpdo{_i + 1}"] = (codec.DRIVE_TPDO_IDS[_i],)
    FRAME_NAMES[f"encoder{_i + 1}"] = (codec.ENCODER_IDS[_i],)


def frame_ids(target: str) -> tuple[int, ...]:
    """The CAN ids of a wire target: names (sync, rpdo[1-3], tpdo[1-3], encoder[1-3], truth,
    all) or ids (0x191, 401), joined with '+'."""
    out: list[int] = []
    for part in target.split("+"):
        part = part.strip().lower()
        if part in FRAME_NAMES:
            out += FRAME_NAMES[part]
            continue
        try:
            fid = int(part, 0)
        except ValueError:
            raise ValueError(f"target {part!r}: expected a frame name ({', '.join(FRAME_NAMES)}) "
                             "or a hot-path CAN id such as 0x191") from None
        if fid not in RX_IDS + TX_IDS:
            raise ValueError(f"target 0x{fid:03X}: not a hot-path frame of the plant (SYNC, "
                             "RPDO1, encoder, TPDO1, bench truth)")
        out.append(fid)
    return tuple(dict.fromkeys(out))


def _units(target: str, name: str) -> tuple[int, ...]:
    """encoder / encoder1..3 (joints 0..2), drive / drive1..3 (drives 0..2)."""
    out: list[int] = []
    for part in target.split("+"):
        part = part.strip().lower()
        if part == name:
            out += [0, 1, 2]
        elif part in (f"{name}1", f"{name}2", f"{name}3"):
            out.append(int(part[-1]) - 1)
        else:
            raise ValueError(f"target {part!r}: expected {name}, {name}1, {name}2 or {name}3")
    return tuple(dict.fromkeys(out))


def _fixed(*names: str):
    def resolve(target: str):
        if target.lower() not in names:
            raise ValueError(f"target {target!r}: expected {' or '.join(names)}")
        return target.lower()
    return resolve


# ---------------------------------------------------------------------------- parameters

def number_rule(lo=None, hi=None, integer=False, lo_open=False):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"expected a finite number, got {v!r}")
        if integer and int(v) != v:
            raise ValueError(f"expected an integer, got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise ValueError(f"expected a number {'>' if lo_open else '>='} {lo}, got {v!r}")
        if hi is not None and v > hi:
            raise ValueError(f"expected a number <= {hi}, got {v!r}")
        return int(v) if integer else float(v)
    return check


def bool_rule(v):
    if not isinstance(v, bool):
        raise ValueError(f"expected true or false, got {v!r}")
    return v


def one_of_rule(*words):
    def check(v):
        if v not in words:
            raise ValueError(f"expected one of {', '.join(words)}, got {v!r}")
        return v
    return check


def _param_name(v):
    from plants.params import PARAMETER_NAMES
    if v not in PARAMETER_NAMES:
        raise ValueError(f"expected an arm parameter ({', '.join(PARAMETER_NAMES)}), got {v!r}")
    return v


SELECTOR = {"p": (1.0, number_rule(0.0, 1.0)), "every": (1, number_rule(1, integer=True)),
            "count": (None, number_rule(1, integer=True)), "seed": (0, number_rule(0, integer=True))}


@dataclass(frozen=True)
class Kind:
    name: str
    layer: str                      # wire | encoder | drive | plant | host
    resolve: Callable[[str], Any]   # target -> ids / units, ValueError if it is not one
    default_target: Optional[str]
    params: dict                    # name -> (default, check); None default: optional
    doc: str
    need_one: tuple = ()            # at least one of these parameters must be given
    virtual_only: bool = False


def _k(name, layer, resolve, default_target, doc, params=None, need_one=(), virtual_only=False):
    return Kind(name, layer, resolve, default_target, dict(params or {}), doc, need_one, virtual_only)


_enc = lambda t: _units(t, "encoder")
_drv = lambda t: _units(t, "drive")

KINDS: dict[str, Kind] = {k.name: k for k in (
    # ---- the wire (FaultyPort)
    _k("drop", "wire", frame_ids, None, "the frame is lost"),
    _k("sync_loss", "wire", frame_ids, "sync", "SYNC lost (drop on the SYNC id)"),
    _k("delay", "wire", frame_ids, None,
       "held for `periods` SYNCs (+ uniform 0..`jitter` more), then delivered: into the plant "
       "after that SYNC, out of the plant ahead of that answer",
       {"periods": (1, number_rule(1, integer=True)), "jitter": (0, number_rule(0, integer=True))}),
    _k("duplicate", "wire", frame_ids, None, "delivered `copies` more times",
       {"copies": (1, number_rule(1, integer=True))}),
    _k("reorder", "wire", frame_ids, None, "swapped with the frame after it (same direction)"),
    _k("corrupt", "wire", frame_ids, None,
       "`bits` random bit flips in the data, or bit number `bit`, and/or a wrong length `dlc` "
       "(cut, or padded with zeros)",
       {"bits": (None, number_rule(1, 64, integer=True)), "bit": (None, number_rule(0, 63, integer=True)),
        "dlc": (None, number_rule(0, 8, integer=True))}),
    _k("sync_jitter", "wire", frame_ids, "sync",
       "the SYNC reaches the plant late: uniform in [`min`, `max`] s (the plant thread waits)",
       {"max": (None, number_rule(0.0, 10.0, lo_open=True)), "min": (0.0, number_rule(0.0, 10.0))},
       need_one=("max",)),
    _k("error_frame", "wire", frame_ids, "encoder1",
       "`n` error frames ahead of the plant's answer, carrying the target's id (virtual bus)",
       {"n": (1, number_rule(1, 100, integer=True))}, virtual_only=True),
    _k("bus_off", "wire", _fixed("plant"), "plant",
       "the plant's CAN controller is bus-off: no hot-path frame in or out"),
    # ---- the encoders (Encoders.hook)
    _k("stale", "encoder", _enc, "encoder", "the reading repeats the previous SYNC counter"),
    _k("status", "encoder", _enc, "encoder", "status bits of the AS5045 word set as given",
       {b: (None, bool_rule) for b in ("ocf", "cof", "lin", "mag_inc", "mag_dec")},
       need_one=("ocf", "cof", "lin", "mag_inc", "mag_dec")),
    _k("parity", "encoder", _enc, "encoder", "the parity bit is wrong"),
    _k("bias", "encoder", _enc, "encoder", "the angle is off by `counts` (or `rad`, rounded)",
       {"counts": (None, number_rule(-2048, 2048, integer=True)), "rad": (None, number_rule(-math.pi, math.pi))},
       need_one=("counts", "rad")),
    _k("noise", "encoder", _enc, "encoder",
       "Gaussian noise of `std` rad on the reading (rounded to counts)",
       {"std": (None, number_rule(0.0, 1.0, lo_open=True))}, need_one=("std",)),
    _k("resolution", "encoder", _enc, "encoder", "only the top `bits` of the 12 are kept",
       {"bits": (None, number_rule(1, 11, integer=True))}, need_one=("bits",)),
    # ---- the drives (PlantNode.drive_hook)
    _k("emcy", "drive", _drv, "drive", "the drive faults and sends EMCY `code`",
       {"code": (codec.EMCY_INJECTED, number_rule(0x1000, 0xFFFF, integer=True))}),
    _k("fault_bit", "drive", _drv, "drive",
       "the drive faults (statusword Fault bit, zero torque) without sending an EMCY",
       {"code": (codec.EMCY_INJECTED, number_rule(0x1000, 0xFFFF, integer=True))}),
    _k("saturation", "drive", _drv, "drive",
       "the torque saturates at `limit` N m; `flag`: the drive sets the internal-limit bit",
       {"limit": (None, number_rule(0.0, 1.0)), "flag": (True, bool_rule)}, need_one=("limit",)),
    _k("gain", "drive", _drv, "drive",
       "the motor makes `gain` x the command; `report`: what torque actual shows",
       {"gain": (None, number_rule(0.0, 10.0)), "report": ("commanded", one_of_rule("commanded", "applied"))},
       need_one=("gain",)),
    _k("dead_time", "drive", _drv, "drive",
       "the command acts `periods` SYNCs late; `report`: what torque actual shows",
       {"periods": (1, number_rule(1, 100, integer=True)),
        "report": ("commanded", one_of_rule("commanded", "applied"))}),
    _k("rogue", "drive", _drv, "drive",
       "the drive applies and reports `torque` N m whatever it was sent (no saturation)",
       {"torque": (None, number_rule(-1.0, 1.0))}, need_one=("torque",)),
    # ---- the plant
    _k("param", "plant", _fixed("plant"), "plant",
       "FMU parameter `name` scaled by `scale` (or set to `value`) from the trial's reset on",
       {"name": (None, _param_name), "scale": (None, number_rule(0.0, 100.0, lo_open=True)),
        "value": (None, number_rule())}, need_one=("scale", "value")),
    _k("kill", "plant", _fixed("plant"), "plant",
       "the plant dies at the SYNC: its thread stops (in-process) or its process is SIGKILLed"),
    # ---- the controller's host
    _k("overrun", "host", _fixed("controller"), "controller",
       "the policy call takes `ms` longer (a sleep around it)",
       {"ms": (None, number_rule(0.0, 60_000.0, lo_open=True))}, need_one=("ms",)),
)}


# ---------------------------------------------------------------------------- the spec

_NUM = r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_RANGE = re.compile(rf"^\s*({_NUM})\s*(?:(-|\.\.)\s*({_NUM})?)?\s*$")


def parse_window(v, integer: bool):
    """int | float, "a-b", "a-", "a..b", [a, b] -> (lo, hi), hi None = open."""
    if isinstance(v, bool):
        raise ValueError(f"expected a number, a range \"a-b\" / \"a-\" or [a, b], got {v!r}")
    if isinstance(v, (int, float)):
        lo, hi = v, v
    elif isinstance(v, str):
        m = _RANGE.match(v)
        if not m:
            raise ValueError(f"expected a number, a range \"a-b\" / \"a-\" or [a, b], got {v!r}")
        lo = float(m.group(1))
        hi = lo if m.group(2) is None else (None if m.group(3) is None else float(m.group(3)))
    elif isinstance(v, (list, tuple)) and len(v) in (1, 2):
        lo, hi = v[0], (v[1] if len(v) == 2 else None)
    else:
        raise ValueError(f"expected a number, a range \"a-b\" / \"a-\" or [a, b], got {v!r}")
    for x in (lo, hi):
        if x is not None and (isinstance(x, bool) or not isinstance(x, (int, float))
                              or not math.isfinite(x) or x < 0 or (integer and int(x) != x)):
            raise ValueError(f"expected {'integers' if integer else 'numbers'} >= 0, got {v!r}")
    if hi is not None and hi < lo:
        raise ValueError(f"empty range {v!r}")
    if integer:
        return int(lo), None if hi is None else int(hi)
    return float(lo), None if hi is None else float(hi)


def _window_text(w, integer: bool):
    lo, hi = w
    fmt = (lambda x: str(int(x))) if integer else (lambda x: repr(float(x)))
    if hi is not None and hi == lo:
        return int(lo) if integer else float(lo)
    return f"{fmt(lo)}-" + ("" if hi is None else fmt(hi))


@dataclass(frozen=True)
class FaultSpec:
    """One fault, checked (see the module docstring). `index` is its place in the list."""

    kind: str
    target: str
    trials: tuple = (0, None)
    steps: Optional[tuple] = None        # (lo, hi); None: every step (or see `time`)
    time: Optional[tuple] = None         # seconds from the trial's first SYNC
    params: dict = field(default_factory=dict)   # as given (defaults in `param`)
    index: int = 0

    @property
    def layer(self) -> str:
        return KINDS[self.kind].layer

    def param(self, name: str):
        if name in self.params:
            return self.params[name]
        k = KINDS[self.kind]
        return (k.params.get(name) or SELECTOR[name])[0]

    def resolved(self):
        return KINDS[self.kind].resolve(self.target)

    def step_window(self, period: float) -> tuple[int, int]:
        if self.time is not None:
            lo, hi = self.time
            return (math.ceil(lo / period - 1e-9),
                    INF if hi is None else math.floor(hi / period + 1e-9))
        if self.steps is not None:
            return self.steps[0], INF if self.steps[1] is None else self.steps[1]
        return 0, INF

    def as_dict(self) -> dict:
        """The TOML / JSON form (parse_fault reads it back)."""
        d: dict = {"kind": self.kind, "target": self.target}
        if self.trials != (0, None):
            d["trials"] = _window_text(self.trials, True)
        if self.steps is not None:
            d["steps"] = _window_text(self.steps, True)
        if self.time is not None:
            d["time"] = _window_text(self.time, False)
        d.update(self.params)
        return d

    def compact(self) -> str:
        """The --fault form: kind:target,key=value,..."""
        d = self.as_dict()
        rest = [f"{k}={'true' if v is True else 'false' if v is False else f'0x{v:04X}' if k == 'code' else v}"
                for k, v in d.items() if k not in ("kind", "target")]
        return f"{self.kind}:{self.target}" + "".join("," + r for r in rest)


def parse_fault(obj: dict | str, index: int = 0, where: Optional[str] = None) -> FaultSpec:
    """One fault from its table or its compact text; a one-line UserError naming it."""
    if isinstance(obj, str):
        where = where or f"--fault {obj!r}"
        obj = _compact_dict(obj, where)
    where = where or f"faults[{index}]"
    if not isinstance(obj, dict):
        raise UserError(f"{where}: expected a table with kind, target and parameters, got {obj!r}")
    d = dict(obj)
    kind = d.pop("kind", None)
    if kind not in KINDS:
        raise UserError(f"{where}: kind {kind!r}: expected one of {', '.join(KINDS)}")
    k = KINDS[kind]
    where = f"{where} ({kind})"
    target = d.pop("target", k.default_target)
    if not isinstance(target, str) or not target:
        raise UserError(f"{where}: a target is needed" + (f", e.g. {_example_target(k)}"))
    try:
        k.resolve(target)
    except ValueError as exc:
        raise UserError(f"{where}: {exc}") from None
    windows = {}
    for name, integer in (("trials", True), ("steps", True), ("time", False)):
        if name in d:
            try:
                windows[name] = parse_window(d.pop(name), integer)
            except ValueError as exc:
                raise UserError(f"{where} {name}: {exc}") from None
    if "steps" in windows and "time" in windows:
        raise UserError(f"{where}: give steps or time, not both")
    params = {}
    known = {**SELECTOR, **k.params}
    for name, v in d.items():
        if name not in known:
            raise UserError(f"{where}: unknown parameter {name!r}; expected one of "
                            + ", ".join(["trials", "steps", "time", *known]))
        try:
            params[name] = known[name][1](v)
        except ValueError as exc:
            raise UserError(f"{where} {name}: {exc}") from None
    if k.need_one and not any(n in params for n in k.need_one):
        raise UserError(f"{where}: needs {' or '.join(k.need_one)}")
    if kind == "corrupt" and not any(n in params for n in ("bits", "bit", "dlc")):
        params["bits"] = 1
    if kind == "param":
        if "name" not in params:
            raise UserError(f"{where}: needs name (the arm parameter)")
        if "scale" in params and "value" in params:
            raise UserError(f"{where}: give scale or value, not both")
    if kind == "bias" and "counts" in params and "rad" in params:
        raise UserError(f"{where}: give counts or rad, not both")
    if kind == "sync_jitter" and params.get("min", 0.0) > params["max"]:
        raise UserError(f"{where} min: more than max")
    return FaultSpec(kind, target, windows.get("trials", (0, None)), windows.get("steps"),
                     windows.get("time"), params, index)


def _example_target(k: Kind) -> str:
    return {"wire": "encoder1 or 0x191", "encoder": "encoder1", "drive": "drive2"}.get(k.layer, "")


def _compact_dict(text: str, where: str) -> dict:
    head, *items = [s.strip() for s in text.split(",")]
    kind, _, target = head.partition(":")
    d: dict = {"kind": kind.strip()}
    if target.strip():
        d["target"] = target.strip()
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"{where}: {item!r} is not key=value (form: kind:target,key=value,...)")
        d[key.strip()] = _value(val.strip(), key.strip())
    return d


def _value(text: str, key: str):
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if key in ("trials", "steps", "time"):
        try:
            return int(text)
        except ValueError:
            return text          # a range, checked by _window
    for conv in (lambda s: int(s, 0), float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def parse_faults(items, where: str = "faults") -> tuple[FaultSpec, ...]:
    """A list of tables (TOML [[faults]]) or compact strings, checked."""
    if items is None:
        return ()
    if not isinstance(items, (list, tuple)):
        raise UserError(f"{where}: expected an array of tables ([[faults]]), got {items!r}")
    return tuple(f if isinstance(f, FaultSpec) and f.index == i else
                 parse_fault(f.as_dict() if isinstance(f, FaultSpec) else f, i, f"{where}[{i}]")
                 for i, f in enumerate(items))


def check_rig(specs, virtual: bool, stand_in: bool) -> None:
    """Faults the rig cannot inject: a one-line UserError naming the first."""
    for f in specs:
        k = KINDS[f.kind]
        if k.layer != "host" and not stand_in:
            raise UserError(f"faults[{f.index}] ({f.kind}): acts in the stand-in plant, which "
                            "this rig does not start (start_plant = false)")
        if k.virtual_only and not virtual:
            raise UserError(f"faults[{f.index}] ({f.kind}): simulated on the virtual bus only")


# ---------------------------------------------------------------------------- at run time

class _Active:
    """One fault at run time: its window and selector (per-trial counters and random
    stream, so a trial's injections do not depend on the trials before it)."""

    __slots__ = ("spec", "t_lo", "t_hi", "s_lo", "s_hi", "p", "every", "count", "seed",
                 "n_match", "n_inj", "rng", "what")

    def __init__(self, spec: FaultSpec, period: float) -> None:
        self.spec = spec
        self.t_lo, t_hi = spec.trials
        self.t_hi = INF if t_hi is None else t_hi
        self.s_lo, self.s_hi = spec.step_window(period)
        self.p = spec.param("p")
        self.every = spec.param("every")
        self.count = spec.param("count")
        self.seed = spec.param("seed")
        self.what = spec.resolved()
        self.new_trial(-1)

    def new_trial(self, trial: int) -> None:
        self.n_match = self.n_inj = 0
        self.rng = random.Random(f"{self.seed}:{self.spec.index}:{trial}")

    def open(self, trial: int) -> bool:
        return self.t_lo <= trial <= self.t_hi

    def fires(self, trial: int, step: int) -> bool:
        if not (self.t_lo <= trial <= self.t_hi and self.s_lo <= step <= self.s_hi):
            return False
        self.n_match += 1
        if self.every > 1 and self.n_match % self.every:
            return False
        if self.p < 1.0 and self.rng.random() >= self.p:
            return False
        if self.count is not None and self.n_inj >= self.count:
            return False
        self.n_inj += 1
        return True


class Recorder:
    """Where the injection records go: a queue in this process, or a JSON-lines file (a
    plant child process; the parent reads it)."""

    def __init__(self, path: Optional[str] = None) -> None:
        self.queue: collections.deque = collections.deque()
        self._fh = open(path, "a", buffering=1) if path else None   # line-buffered

    def __call__(self, r: dict) -> None:
        if self._fh is not None:
            self._fh.write(json.dumps(r) + "\n")
        else:
            self.queue.append(r)

    def take(self) -> list[dict]:
        q, out = self.queue, []
        while q:
            out.append(q.popleft())
        return out

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


class FaultLayer:
    """The plant side's faults (wire, encoder, drive, plant); see the module docstring."""

    def __init__(self, specs, period: float, first_trial: int = 0,
                 record: Optional[Recorder] = None) -> None:
        self.specs = parse_faults(specs)
        self.period = float(period)
        self.trial = first_trial - 1      # the first bench reset starts trial `first_trial`
        self.step = -1                    # the SYNC step being handled
        self._next = 0                    # the step of the next SYNC
        self.recorder = record or Recorder()
        act = [_Active(f, self.period) for f in self.specs if f.layer != "host"]
        self.active = act
        self.wire = [a for a in act if a.spec.layer == "wire" or a.spec.kind == "kill"]
        self.encoder = [a for a in act if a.spec.layer == "encoder"]
        self.drive = [a for a in act if a.spec.layer == "drive"]
        self.params = [a for a in act if a.spec.kind == "param"]
        self.node = None
        self.port: Optional[FaultyPort] = None
        self._dead = [collections.deque() for _ in range(3)]   # dead_time lines per drive

    @classmethod
    def from_process(cls, spec) -> "FaultLayer":
        """The layer of a PlantProcess (faults as dicts, first_trial, fault_log)."""
        return cls(spec.faults, spec.period, spec.first_trial, Recorder(spec.fault_log))

    # ---- records
    def record(self, a: _Active, action: str, fid: int = -1, data=b"", value: float = math.nan,
               detail: str = "", step: Optional[int] = None) -> None:
        f = a.spec
        r = {"t_ns": time.time_ns(), "trial": self.trial, "step": self.step if step is None else step,
             "fault": f.index, "kind": f.kind, "target": f.target, "action": action, "id": fid,
             "data": list(data), "detail": detail, "spec": f.compact()}
        if value == value:
            r["value"] = value
        self.recorder(r)

    def take(self) -> list[dict]:
        return self.recorder.take()

    # ---- installation
    def install(self, node) -> "FaultLayer":
        """Around a PlantNode that has not started yet (its loop binds the port)."""
        if getattr(node, "_thread", None) is not None:
            raise RuntimeError("install the fault layer before the plant node starts")
        self.node = node
        node.faults = self
        if self.params and not isinstance(getattr(node.plant, "params", None), dict):
            raise UserError(f"faults[{self.params[0].spec.index}] (param): this plant has no "
                            "FMU parameters")
        node.plant = _FaultyPlant(node.plant, self)
        # always: the port counts the SYNCs (the step every window refers to)
        self.port = node.port = FaultyPort(node.port, self)
        if self.encoder:
            inner = node.encoders.hook
            hook = self._encoder_hook
            node.encoders.hook = hook if inner is None else (
                lambda k, s: None if (s := inner(k, s)) is None else hook(k, s))
        if self.drive:
            node.drive_hook = self._drive_hook
        return self

    # ---- trial and step bookkeeping
    def new_trial(self, plant, reset: bool = True) -> None:
        """At the bench reset, or a trial mark without one (the service thread; no SYNC
        flows): parameter changes need the reset."""
        self.trial += 1
        self._next = 0
        self.step = -1
        for a in self.active:
            a.new_trial(self.trial)
        for q in self._dead:
            q.clear()
        if self.port is not None:
            self.port.new_trial()
        if self.params and reset:
            self._apply_params(plant)

    def on_sync(self) -> int:
        self.step = self._next
        self._next += 1
        return self.step

    def _apply_params(self, plant) -> None:
        from plants.params import TRUE
        if not hasattr(self, "_base_params"):
            self._base_params = dict(plant.params)
        params = dict(self._base_params)
        true = TRUE.as_dict()
        for a in self.params:
            if not a.open(self.trial) or not a.fires(self.trial, a.s_lo):
                continue
            f = a.spec
            name = f.param("name")
            base = params.get(name, true[name])
            v = base * f.param("scale") if f.param("scale") is not None else f.param("value")
            try:
                TRUE.with_values(**{**params, name: v})
            except ValueError as exc:
                raise UserError(f"faults[{f.index}] (param): {exc}") from None
            params[name] = v
            self.record(a, "param", value=v, detail=f"{name} = {v:g} (was {base:g})", step=0)
        plant.params = params

    # ---- encoders: hook(k, sample) -> sample | None
    def _encoder_hook(self, k, s):
        trial, step = self.trial, self.step
        for a in self.encoder:
            if s.joint not in a.what or not a.fires(trial, step):
                continue
            kind = a.spec.kind
            f = a.spec
            if kind == "stale":
                s.counter = (s.counter - 2) % codec.SYNC_COUNTER_MAX + 1
                self.record(a, "stale", value=s.counter, detail=f"encoder {s.joint + 1}: counter {s.counter}")
                continue
            if kind == "status":
                bits = []
                for b in ("ocf", "cof", "lin", "mag_inc", "mag_dec"):
                    v = f.params.get(b)
                    if v is not None:
                        setattr(s, b, v)
                        bits.append(f"{b}={int(v)}")
                self.record(a, "status", detail=f"encoder {s.joint + 1}: " + " ".join(bits))
                continue
            if kind == "parity":
                s.corrupt_parity = True
                self.record(a, "parity", detail=f"encoder {s.joint + 1}")
                continue
            before = s.angle
            if kind == "bias":
                c = f.param("counts")
                c = round(f.param("rad") / codec.COUNT) if c is None else c
                s.angle = (s.angle + c) % codec.COUNTS_PER_REV
            elif kind == "noise":
                s.angle = (s.angle + round(a.rng.gauss(0.0, f.param("std")) / codec.COUNT)) % codec.COUNTS_PER_REV
            elif kind == "resolution":
                drop = 12 - f.param("bits")
                s.angle = s.angle >> drop << drop
            self.record(a, kind, value=s.angle - before,
                        detail=f"encoder {s.joint + 1}: {before} -> {s.angle} counts")
        return s

    # ---- drives: hook(i, drive io, per mille after the drive's own limits) -> per mille applied
    def _drive_hook(self, i: int, d, cmd: int) -> int:
        trial, step = self.trial, self.step
        node = self.node
        unit = codec.TORQUE_UNIT
        dead = self._dead[i]
        for a in self.drive:
            if i not in a.what:
                continue
            kind = a.spec.kind
            f = a.spec
            if kind == "dead_time":       # the delay line runs whether or not it fires
                dead.append(cmd)
                n = f.param("periods")
                if len(dead) <= n:
                    late = 0
                else:
                    late = dead.popleft()
                if not a.fires(trial, step):
                    continue
                if f.param("report") == "applied":
                    d.applied = late
                self.record(a, "dead_time", value=late * unit,
                            detail=f"drive {i + 1}: {late} per mille applied, {cmd} commanded")
                cmd = late
                continue
            if not a.fires(trial, step):
                continue
            if kind in ("emcy", "fault_bit"):
                if d.sm.state == State.FAULT:
                    continue
                code = f.param("code")
                node._fault(i, code, "injected", emcy=kind == "emcy")
                self.record(a, kind, value=code, detail=f"drive {i + 1}: Fault, code 0x{code:04X}"
                            + ("" if kind == "emcy" else " (no EMCY)"))
                return 0
            if kind == "saturation":
                lim = int(round(f.param("limit") / unit))
                if -lim <= cmd <= lim:
                    continue
                new = lim if cmd > lim else -lim
                if f.param("flag"):
                    d.sm.internal_limit = True
                d.applied = new
                self.record(a, "saturated", value=new * unit,
                            detail=f"drive {i + 1}: {cmd} -> {new} per mille")
                cmd = new
            elif kind == "gain":
                new = int(round(cmd * f.param("gain")))
                if f.param("report") == "applied":
                    d.applied = new
                self.record(a, "gain", value=new * unit, detail=f"drive {i + 1}: {cmd} -> {new} per mille")
                cmd = new
            elif kind == "rogue":
                new = int(round(f.param("torque") / unit))
                d.applied = new
                self.record(a, "rogue", value=new * unit, detail=f"drive {i + 1}: {new} per mille, "
                            f"commanded {cmd}")
                cmd = new
        return cmd

    # ---- plant kill (from the port, at a SYNC)
    def kill(self, a: _Active) -> None:
        child = self.node.in_foreground   # a `hil plant` child serving in its main thread
        self.record(a, "kill", detail="plant process SIGKILLed" if child else "plant stopped")
        if child:
            self.recorder.close()
            os.kill(os.getpid(), signal.SIGKILL)
        self.node._stop.set()     # in-process: the plant answers nothing more


class _FaultyPlant:
    """The node's plant, with the bench reset reported to the layer (trial count, parameter
    changes). `step` is the plant's own bound method: nothing added per SYNC."""

    def __init__(self, plant, layer: FaultLayer) -> None:
        self._plant = plant
        self._layer = layer
        self.step = plant.step

    @property
    def time(self):
        return self._plant.time

    @property
    def params(self):
        return self._plant.params

    @params.setter
    def params(self, v):
        self._plant.params = v

    def reset(self, x0=None):
        self._layer.new_trial(self._plant)
        return self._plant.reset(x0)

    def close(self) -> None:
        self._plant.close()

    def __getattr__(self, name):
        return getattr(self._plant, name)


class FaultyPort:
    """The plant node's hot-path port with the wire faults between it and the bus: SYNC and
    RPDO1 faulted in `recv`, the plant's answer in `send_many`."""

    def __init__(self, inner, layer: FaultLayer) -> None:
        self.inner = inner
        self.bus = inner.bus
        self.layer = layer
        self._rx: dict[int, list] = {}
        self._tx: dict[int, list] = {}
        self._burst: list = []       # error frames, bus-off: once per answer
        self._bus_off: list = []
        self._kill: list = []
        for a in layer.wire:
            k = a.spec.kind
            if k == "kill":
                self._kill.append(a)
                continue
            if k == "bus_off":
                self._bus_off.append(a)
                continue
            if k == "error_frame":
                self._burst.append(a)
                continue
            for fid in a.what:
                (self._rx if fid in RX_IDS else self._tx).setdefault(fid, []).append(a)
        if self._bus_off or self._kill:   # they see every SYNC (bus-off every frame)
            for fid in (RX_IDS if self._bus_off else (codec.SYNC_ID,)):
                self._rx.setdefault(fid, [])
        self._rx.setdefault(codec.SYNC_ID, [])   # SYNCs are counted whatever is faulted
        self._ready: collections.deque = collections.deque()   # rx frames to hand out first
        self._held_rx: list = []     # (release step, id, data)
        self._held_tx: list = []
        self._reorder_rx = None

    # the Port interface
    @property
    def tx(self):
        return self.inner.tx

    @property
    def rx(self):
        return self.inner.rx

    @property
    def error_frames(self):
        return self.inner.error_frames

    @property
    def on_frame(self):
        return self.inner.on_frame

    @on_frame.setter
    def on_frame(self, hook):
        self.inner.on_frame = hook

    def drain(self) -> int:
        n = 0
        while self.recv(0.0) is not None:
            n += 1
        return n

    def new_trial(self) -> None:
        # frames still held belong to the trial that ended: lost (a delayed frame does not
        # survive a reset and a re-enable)
        self._held_rx, self._held_tx, self._reorder_rx = [], [], None
        self._ready.clear()

    # ---- into the plant
    def recv(self, timeout):
        if self._ready:
            return self._ready.popleft()
        r = self.inner.recv(timeout)
        if r is None:
            if self._reorder_rx is not None:   # nothing came after it: it goes now
                r, self._reorder_rx = self._reorder_rx, None
                return r
            return None
        fid, data = r
        faults = self._rx.get(fid)
        if faults is None:
            return self._after_reorder(r)
        layer = self.layer
        sync = fid == codec.SYNC_ID
        due = None
        if sync:
            step = layer.on_sync()
            if self._held_rx:
                due = [h for h in self._held_rx if h[0] <= step]
                if due:
                    self._held_rx = [h for h in self._held_rx if h[0] > step]
        else:
            step = layer.step
        trial = layer.trial
        for a in self._bus_off:
            if a.fires(trial, step):
                layer.record(a, "bus_off", fid, data, detail="frame into the plant lost")
                return None
        for a in self._kill:
            if sync and a.fires(trial, step):
                layer.kill(a)
                return None
        out = self._apply(faults, fid, data, trial, step, rx=True)
        if sync and due:   # released after the SYNC that makes them due
            self._ready.extend((h[1], h[2]) for h in due)
        if not out:
            return self._ready.popleft() if self._ready else None
        first, *rest = out
        if rest:
            self._ready.extendleft(reversed(rest))
        return self._after_reorder(first)

    def _after_reorder(self, r):
        if self._reorder_rx is not None:
            self._ready.appendleft(self._reorder_rx)   # the held frame after this one
            self._reorder_rx = None
        return r

    def _apply(self, faults, fid, data, trial, step, rx: bool) -> list:
        """The frame after the faults on its id: [] if dropped or held, copies otherwise."""
        layer = self.layer
        copies = 1
        reorder = False
        for a in faults:
            if not a.fires(trial, step):
                continue
            kind = a.spec.kind
            f = a.spec
            if kind in ("drop", "sync_loss"):
                layer.record(a, "dropped", fid, data)
                return []
            if kind == "delay":
                d = f.param("periods") + (a.rng.randint(0, f.param("jitter")) if f.param("jitter") else 0)
                (self._held_rx if rx else self._held_tx).append((step + d, fid, data))
                layer.record(a, "delayed", fid, data, value=d, detail=f"{d} periods")
                return []
            if kind == "corrupt":
                before = data
                data = _corrupt(data, f, a.rng)
                layer.record(a, "corrupted", fid, data,
                             detail=f"{before.hex()} -> {data.hex()} (dlc {len(before)} -> {len(data)})")
            elif kind == "duplicate":
                copies += f.param("copies")
                layer.record(a, "duplicated", fid, data, value=f.param("copies"))
            elif kind == "reorder":
                reorder = True
                layer.record(a, "reordered", fid, data)
            elif kind == "sync_jitter":
                lo, hi = f.param("min"), f.param("max")
                wait = lo + (hi - lo) * a.rng.random()
                layer.record(a, "late", fid, data, value=wait, detail=f"{wait * 1e3:.3f} ms")
                time.sleep(wait)     # the injected delay: the plant thread waits
        frames = [(fid, data)] * copies
        if reorder:
            if rx:
                self._reorder_rx = frames[-1]
                return frames[:-1]
            return [("reorder", frames)]
        return frames

    # ---- out of the plant
    def send_many(self, frames) -> None:
        layer = self.layer
        trial, step = layer.trial, layer.step
        out: list = []
        if self._held_tx:
            due = [h for h in self._held_tx if h[0] <= step]
            if due:
                self._held_tx = [h for h in self._held_tx if h[0] > step]
                out += [(h[1], h[2]) for h in due]
        for a in self._bus_off:
            if a.fires(trial, step):
                layer.record(a, "bus_off", detail=f"{len(frames) + len(out)} frames out of the plant lost")
                return
        for a in self._burst:
            if a.fires(trial, step):
                import can
                n = a.spec.param("n")
                for _ in range(n):
                    for fid in a.what:
                        self.bus.send(can.Message(arbitration_id=fid, is_error_frame=True,
                                                  is_extended_id=False, dlc=0))
                layer.record(a, "error_frame", a.what[0], value=n * len(a.what),
                             detail=f"{n * len(a.what)} error frames")
        tx = self._tx
        swap = None
        for fid, data in frames:
            faults = tx.get(fid)
            got = [(fid, data)] if faults is None else self._apply(faults, fid, data, trial, step, rx=False)
            for g in got:
                if g[0] == "reorder":
                    rest = g[1]
                    out += rest[:-1]
                    swap = (swap or []) + [rest[-1]]
                    continue
                out.append(g)
                if swap is not None and g is not None:   # the swapped frame goes after this one
                    out += swap
                    swap = None
        if swap:
            out += swap
        if out:
            self.inner.send_many(out)

    def send(self, arb_id: int, data: bytes) -> None:
        self.send_many([(arb_id, data)])


def _corrupt(data: bytes, f: FaultSpec, rng: random.Random) -> bytes:
    b = bytearray(data)
    bit, bits, dlc = f.param("bit"), f.param("bits"), f.param("dlc")
    if bit is not None and bit < 8 * len(b):
        b[bit // 8] ^= 1 << (bit % 8)
    if bits and b:
        for k in rng.sample(range(8 * len(b)), min(bits, 8 * len(b))):
            b[k // 8] ^= 1 << (k % 8)
    if dlc is not None:
        b = b[:dlc] + bytes(max(0, dlc - len(b)))
    return bytes(b)


# ---------------------------------------------------------------------------- the rig's side

class RigFaults:
    """The controller's view of a rig's faults: the injection records (from the in-process
    layer, or from a child's JSON-lines file) and the host faults around the policy."""

    def __init__(self, specs, period: float, layer: Optional[FaultLayer] = None,
                 log_path: Optional[str] = None, first_trial: int = 0) -> None:
        self.specs = parse_faults(specs)
        self.period = period
        self.layer = layer
        self.log_path = log_path
        self._offset = 0
        self._host = [_Active(f, period) for f in self.specs if f.layer == "host"]
        self._records: collections.deque = collections.deque()

    def take(self) -> list[dict]:
        """Every injection since the last call, in time order."""
        out = []
        if self.layer is not None:
            out += self.layer.take()
        if self.log_path is not None:
            try:
                with open(self.log_path, "rb") as fh:
                    fh.seek(self._offset)
                    chunk = fh.read()
            except OSError:
                chunk = b""
            end = chunk.rfind(b"\n") + 1        # whole lines only: the child may be writing
            self._offset += end
            out += [json.loads(line) for line in chunk[:end].splitlines() if line.strip()]
        q = self._records
        while q:
            out.append(q.popleft())
        out.sort(key=lambda r: r["t_ns"])
        return out

    def wrap_policy(self, policy, trial: int):
        """The policy with this trial's host faults around it (the policy itself if none)."""
        faults = [a for a in self._host if a.open(trial)]
        if not faults:
            return policy
        for a in faults:
            a.new_trial(trial)
        return _OverrunPolicy(policy, faults, trial, self._records)

    def close(self) -> None:
        if self.log_path is not None:
            try:
                os.unlink(self.log_path)
            except OSError:
                pass


def rig_faults(spec, virtual: bool) -> tuple[RigFaults, Optional[str]]:
    """For open_rig: the RigFaults of a RigSpec with faults, and the file a plant child
    writes its records to (None in-process: the layer's queue is read directly)."""
    import tempfile

    check_rig(spec.faults, virtual, spec.wire.start_plant)
    path = None
    if not virtual and any(f.layer != "host" for f in spec.faults):
        fd, path = tempfile.mkstemp(prefix="hil-faults-", suffix=".jsonl")
        os.close(fd)
    return RigFaults(spec.faults, spec.period, log_path=path, first_trial=spec.first_trial), path


class _OverrunPolicy:
    """A policy whose call takes longer at the steps of an `overrun` fault."""

    def __init__(self, policy, faults, trial, records) -> None:
        self._policy, self._faults, self._trial, self._records = policy, faults, trial, records

    @property
    def updates(self):
        return self._policy.updates

    def __getattr__(self, name):
        return getattr(self._policy, name)

    def __call__(self, j, x):
        for a in self._faults:
            if a.fires(self._trial, j):
                ms = a.spec.param("ms")
                self._records.append({"t_ns": time.time_ns(), "trial": self._trial, "step": int(j),
                                      "fault": a.spec.index, "kind": "overrun", "target": a.spec.target,
                                      "action": "overrun", "id": -1, "data": [], "value": ms * 1e-3,
                                      "detail": f"policy call {ms:g} ms longer", "spec": a.spec.compact()})
                time.sleep(ms * 1e-3)
        return self._policy(j, x)


def describe() -> str:
    """Every kind, its layer, default target and parameters (docs, --help)."""
    lines = []
    for k in KINDS.values():
        ps = ", ".join(f"{n}={d!r}" if d is not None else n for n, (d, _) in k.params.items())
        lines.append(f"{k.name:12s} {k.layer:8s} {k.default_target or '(target)':12s} {ps}  -- {k.doc}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- cost of the layer

def bench_layer(steps: int = 2000, rounds: int = 5, bus: str = "virtual:fault-bench") -> dict:
    """Per-step wall time p50 (us) of lockstep runs with no fault layer and with the layer
    installed (one fault of each plant-side layer, windows that never open), alternated in
    one process."""
    import numpy as np
    from can_bridge.rig import RigSpec, open_rig, rig_for

    never = ({"kind": "drop", "target": "all", "trials": 10 ** 9},
             {"kind": "bias", "target": "encoder", "counts": 1, "trials": 10 ** 9},
             {"kind": "gain", "target": "drive", "gain": 1.1, "trials": 10 ** 9})
    out: dict = {"none": [], "layer": []}
    zero = np.zeros(3)
    for r in range(rounds):
        for name, faults in (("none", ()), ("layer", never)):
            spec = rig_for(f"{bus}-{r}-{name}", faults=parse_faults(faults))
            with open_rig(spec) as rig:
                rig.ctl.reset_plant(spec.x0)
                rec = rig.ctl.run(lambda j, x: zero, steps)
                out[name].append(np.diff(rec.t_sync) * 1e6)
    return {k: float(np.median(np.concatenate(v))) for k, v in out.items()}


if __name__ == "__main__":
    import sys
    from can_bridge import faults as _this   # the module's own classes, not __main__'s
    if sys.argv[1:2] == ["bench"]:
        res = _this.bench_layer()
        print(f"per-step p50: no fault layer {res['none']:.1f} us, layer installed (never "
              f"firing) {res['layer']:.1f} us")
    else:
        print(describe())
