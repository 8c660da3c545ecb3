"""The file a learned model is kept in (controller.learning writes it, [model] params_file
reads it): a small JSON file of arm parameter overrides, checked against the parameter
table beside it (plants.params)."""
from __future__ import annotations

import json
import math
from pathlib import Path

from plants.params import PARAMETER_NAMES

FORMAT = "hil-oc model parameters"
VERSION = 1
MAX_BYTES = 1 << 20     # a learned model's file is ~3 kB


def save_params_file(path: str | Path, overrides: dict, **info) -> None:
    """A learned model as a small JSON file: {"format", "version", "params": {NAME: value}}
    plus `info` (std, residual, trials; informative, not read back)."""
    unknown = sorted(set(overrides) - set(PARAMETER_NAMES))
    if unknown:
        raise ValueError(f"params file: unknown arm parameter {unknown[0]!r}")
    body = {"format": FORMAT, "version": VERSION,
            "params": {k: float(v) for k, v in overrides.items()}, **info}
    Path(path).write_text(json.dumps(body, indent=1, sort_keys=False, default=float) + "\n")


def load_params_file(path: str | Path) -> dict[str, float]:
    """The parameter overrides of a learned-model file, {NAME: value}; ValueError naming the
    file and what is wrong otherwise. Semantics: applied on top of the [model] preset,
    before the [model] params table (explicit overrides win)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:     # read at most the cap: /dev/zero or a huge file is refused
            raw = fh.read(MAX_BYTES + 1)
    except FileNotFoundError:
        raise ValueError(f"params file {p}: not found") from None
    except OSError as exc:
        raise ValueError(f"params file {p}: {exc.strerror or exc}") from None
    if len(raw) > MAX_BYTES:
        raise ValueError(f"params file {p}: larger than {MAX_BYTES // 1024} KiB; expected a small JSON file")
    try:
        body = json.loads(raw.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"params file {p}: not a JSON file ({exc})") from None
    except (RecursionError, ValueError) as exc:   # nested too deep; an integer of too many digits
        raise ValueError(f"params file {p}: not a usable JSON file ({type(exc).__name__})") from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise ValueError(f"params file {p}: expected a {FORMAT!r} file")
    if body.get("version") != VERSION:
        raise ValueError(f"params file {p}: expected version {VERSION}, got {body.get('version')!r}")
    params = body.get("params")
    if not isinstance(params, dict):
        raise ValueError(f"params file {p}: expected a 'params' table")
    out = {}
    for k, v in params.items():
        if k not in PARAMETER_NAMES:
            raise ValueError(f"params file {p}: unknown arm parameter {k!r}")
        try:
            ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
        except OverflowError:        # an integer beyond any float
            ok = False
        if not ok:
            shown = repr(v) if len(repr(v)) <= 40 else repr(v)[:37] + "..."
            raise ValueError(f"params file {p}: parameter {k}: expected a finite number, got {shown}")
        out[k] = float(v)
    return out


def params_file_warning(path: str | Path) -> str:
    """What a learned-model file says of its own estimate, when the learner did not trust
    it ("" otherwise, and for files written before it said so); the file is checked by
    load_params_file first."""
    body = json.loads(Path(path).read_bytes().decode())
    trust = body.get("trust")
    if isinstance(trust, dict) and trust.get("identified") is False:
        return (f"model file {path}: the learner did not identify this model ({trust.get('why') or 'no reason given'}); "
                "it may be worse than the nominal one")
    return ""
