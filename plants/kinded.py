"""Kinded tables: `{kind = "...", param = value, ...}` checked against a registry of kinds,
each naming its parameters as `name -> (default, rule)`. Faults ([[faults]]) and a
scenario's expectations ([[expect]]) are such tables; one parser serves both, so their
one-line errors read alike.

A rule takes the value and returns it clean, or raises ValueError with what was expected.
"""
from __future__ import annotations

import math
import re
from typing import Any, Callable, Mapping

from plants.errors import UserError

Rule = Callable[[Any], Any]


def number_rule(lo=None, hi=None, integer=False, lo_open=False) -> Rule:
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


def text_rule(v):
    if not isinstance(v, str):
        raise ValueError(f"expected a string, got {v!r}")
    return v


def one_of_rule(*words) -> Rule:
    def check(v):
        if v not in words:
            raise ValueError(f"expected one of {', '.join(words)}, got {v!r}")
        return v
    return check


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


def window_text(w, integer: bool):
    """The TOML form of a window (parse_window reads it back)."""
    lo, hi = w
    fmt = (lambda x: str(int(x))) if integer else (lambda x: repr(float(x)))
    if hi is not None and hi == lo:
        return int(lo) if integer else float(lo)
    return f"{fmt(lo)}-" + ("" if hi is None else fmt(hi))


def take_kind(obj, kinds: Mapping[str, Any], where: str, what: str) -> tuple[str, dict]:
    """(kind, the rest of the table); a one-line UserError if obj is no table of a known kind."""
    if not isinstance(obj, dict):
        raise UserError(f"{where}: expected a table with kind{what}, got {obj!r}")
    d = dict(obj)
    kind = d.pop("kind", None)
    if kind not in kinds:
        raise UserError(f"{where}: kind {kind!r}: expected one of {', '.join(kinds)}")
    return kind, d


def check_params(d: Mapping[str, Any], known: Mapping[str, tuple], where: str,
                 also: tuple = ()) -> dict:
    """Each parameter through its rule; `also` names keys the caller takes itself."""
    params = {}
    for name, v in d.items():
        if name not in known:
            raise UserError(f"{where}: unknown parameter {name!r}; expected one of "
                            + (", ".join([*also, *known]) or "none"))
        try:
            params[name] = known[name][1](v)
        except ValueError as exc:
            raise UserError(f"{where} {name}: {exc}") from None
    return params
