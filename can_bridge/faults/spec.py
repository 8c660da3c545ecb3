"""A fault as written and checked: its kind, target, windows and parameters (FaultSpec),
parsed once from a TOML table or the compact `--fault` text; the registry of kinds."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

from can_bridge.wire import codec
from plants.errors import UserError
from plants.kinded import (check_params, number_rule, parse_window, take_kind,
                           window_text)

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


def units(target: str, name: str) -> tuple[int, ...]:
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


def fixed(target: str, *names: str) -> str:
    if target.lower() not in names:
        raise ValueError(f"target {target!r}: expected {' or '.join(names)}")
    return target.lower()


# ---------------------------------------------------------------------------- kinds

# the selector every kind has: every k-th match, probability, at most n per trial, seed
SELECTOR = {"p": (1.0, number_rule(0.0, 1.0)), "every": (1, number_rule(1, integer=True)),
            "count": (None, number_rule(1, integer=True)), "seed": (0, number_rule(0, integer=True))}
WINDOWS = (("trials", True), ("steps", True), ("time", False))


class Kind:
    """One kind of fault: its rules (class attributes) and its hooks (faults.kinds). The
    hooks a kind overrides say where it acts; `Active` is the fault at run time."""

    name = "?"
    layer = "?"                  # wire | encoder | drive | plant | host
    default_target: Optional[str] = None
    params: dict = {}            # name -> (default, rule); None default: optional
    doc = ""
    need_one: tuple = ()         # at least one of these parameters must be given
    exclusive: tuple = ()        # at most one of these
    virtual_only = False
    example_target = ""

    def resolve(self, target: str) -> Any:
        """target -> CAN ids / units; ValueError if it is not one of this kind's."""
        raise NotImplementedError

    def check(self, params: dict, where: str) -> dict:
        """Rules across parameters; the clean parameters (defaults that depend on others)."""
        if self.need_one and not any(n in params for n in self.need_one):
            raise UserError(f"{where}: needs {' or '.join(self.need_one)}")
        if sum(n in params for n in self.exclusive) > 1:
            raise UserError(f"{where}: give {' or '.join(self.exclusive)}, not both")
        return params

    # hooks (see faults.port, faults.layer, faults.host); None: the kind does not act there
    frame = None       # (a, frame, port, rx) -> False if the frame is gone: a frame on its ids
    incoming = None    # (a, port, fid, data, sync, trial, step) -> True if gone: any frame in
    answer = None      # (a, port, n, trial, step) -> True if the answer is gone: once per answer
    encoder = None     # (a, sample, layer): the AS5045 sample before it is framed
    drive = None       # (a, layer, i, d, cmd) -> (torque, stop): a drive at SYNC
    at_reset = None    # (a, layer, params, true): FMU parameters at the trial's reset
    policy = None      # (a, records, trial, j): around the policy call (the controller's host)


KINDS: dict[str, Kind] = {}


def register(cls: type[Kind]) -> type[Kind]:
    """A class decorator: the kind's one entry in the registry."""
    k = cls()
    if k.name in KINDS:
        raise ValueError(f"fault kind {k.name!r} registered twice")
    KINDS[k.name] = k
    return cls


# ---------------------------------------------------------------------------- the spec

@dataclass(frozen=True)
class FaultSpec:
    """One fault, checked (see the package docstring). `index` is its place in the list."""

    kind: str
    target: str
    trials: tuple = (0, None)
    steps: Optional[tuple] = None        # (lo, hi); None: every step (or see `time`)
    time: Optional[tuple] = None         # seconds from the trial's first SYNC
    params: dict = field(default_factory=dict)   # as given (defaults in `param`)
    index: int = 0

    @property
    def kind_object(self) -> Kind:
        return KINDS[self.kind]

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

    def with_index(self, index: int) -> "FaultSpec":
        return self if index == self.index else FaultSpec(
            self.kind, self.target, self.trials, self.steps, self.time, self.params, index)

    def as_dict(self) -> dict:
        """The TOML / JSON form (parse_fault reads it back)."""
        d: dict = {"kind": self.kind, "target": self.target}
        if self.trials != (0, None):
            d["trials"] = window_text(self.trials, True)
        if self.steps is not None:
            d["steps"] = window_text(self.steps, True)
        if self.time is not None:
            d["time"] = window_text(self.time, False)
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
    kind, d = take_kind(obj, KINDS, where, ", target and parameters")
    k = KINDS[kind]
    where = f"{where} ({kind})"
    target = d.pop("target", k.default_target)
    if not isinstance(target, str) or not target:
        raise UserError(f"{where}: a target is needed" + (f", e.g. {k.example_target}"))
    try:
        k.resolve(target)
    except ValueError as exc:
        raise UserError(f"{where}: {exc}") from None
    windows = {}
    for name, integer in WINDOWS:
        if name in d:
            try:
                windows[name] = parse_window(d.pop(name), integer)
            except ValueError as exc:
                raise UserError(f"{where} {name}: {exc}") from None
    if "steps" in windows and "time" in windows:
        raise UserError(f"{where}: give steps or time, not both")
    params = check_params(d, {**SELECTOR, **k.params}, where, also=tuple(n for n, _ in WINDOWS))
    params = k.check(params, where)
    return FaultSpec(kind, target, windows.get("trials", (0, None)), windows.get("steps"),
                     windows.get("time"), params, index)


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
            return text          # a range, checked by parse_window
    for conv in (lambda s: int(s, 0), float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def parse_faults(items, where: str = "faults") -> tuple[FaultSpec, ...]:
    """A list of tables (TOML [[faults]]), compact strings or FaultSpecs (kept as they are:
    a spec is parsed once), checked."""
    if items is None:
        return ()
    if not isinstance(items, (list, tuple)):
        raise UserError(f"{where}: expected an array of tables ([[faults]]), got {items!r}")
    return tuple(f.with_index(i) if isinstance(f, FaultSpec) else parse_fault(f, i, f"{where}[{i}]")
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


def describe() -> str:
    """Every kind, its layer, default target and parameters (docs, --help)."""
    lines = []
    for k in KINDS.values():
        ps = ", ".join(f"{n}={d!r}" if d is not None else n for n, (d, _) in k.params.items())
        lines.append(f"{k.name:12s} {k.layer:8s} {k.default_target or '(target)':12s} {ps}  -- {k.doc}")
    return "\n".join(lines)
