"""Settings dataclasses that check themselves: each field declares its default and its rule once.

    @dataclass(frozen=True)
    class Wire(Settings):
        timing: Timing = choice(Timing.LOCKSTEP)
        bandwidth: float = number(40.0, positive=True)

`Settings.__post_init__` checks and normalises every field that carries a rule (numbers to
float or int, choices to their enum, lists to tuples) and raises `SettingError` naming the
field. The harness's TOML sections are these classes, so a field, its default and its check
live in one place: the dataclass of the thing it configures.
"""
from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from enum import Enum
import math
from typing import Any, Callable

from plants.errors import UserError


class SettingError(UserError):
    """A setting that breaks its field's rule; `name` is the field, `detail` the rule."""

    def __init__(self, name: str, detail: str):
        super().__init__(f"{name}: {detail}")
        self.name, self.detail = name, detail


def _meta(default, factory=None, **rule):
    if factory is not None:
        return field(default_factory=factory, metadata={"rule": rule})
    return field(default=default, metadata={"rule": rule})


def number(default, *, positive=False, nonneg=False, lo=None, hi=None, integer=False, finite=True):
    """A number; `integer` keeps it an int, otherwise it is stored as a float."""
    return _meta(default, kind="number", positive=positive, nonneg=nonneg, lo=lo, hi=hi,
                 integer=integer, finite=finite)


def vector(default, n: int, *, positive=False):
    return _meta(default, kind="vector", n=n, positive=positive)


def choice(default: Enum):
    """One value of an enum (given as the enum or its string value)."""
    return _meta(default, kind="choice", enum=type(default))


def flag(default: bool):
    return _meta(default, kind="flag")


def text(default: str = "", *, nonempty: str = ""):
    """A string; `nonempty` is the hint shown when an empty string is refused."""
    return _meta(default, kind="text", nonempty=nonempty)


def table(check: Callable[[str, Any], Any] | None = None):
    """A mapping (e.g. parameter overrides); `check(name, value)` returns the clean mapping."""
    return _meta(None, factory=dict, kind="table", check=check)


def choices(enum: type[Enum]) -> tuple[str, ...]:
    """The string values of an enum, for argparse and messages."""
    return tuple(e.value for e in enum)


def _number(name, v, r):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SettingError(name, f"expected a number, got {v!r}")
    if r["finite"] and not math.isfinite(v):
        raise SettingError(name, f"expected a finite number, got {v!r}")
    if r["integer"] and int(v) != v:
        raise SettingError(name, f"expected an integer, got {v!r}")
    if r["positive"] and not v > 0:
        raise SettingError(name, f"expected a positive number, got {v!r}")
    if r["nonneg"] and not v >= 0:
        raise SettingError(name, f"expected a number >= 0, got {v!r}")
    lo, hi = r["lo"], r["hi"]
    if (lo is not None and not v >= lo) or (hi is not None and not v <= hi):
        raise SettingError(name, f"expected a number in [{lo}, {hi}], got {v!r}")
    return int(v) if r["integer"] else float(v)


def clean(name: str, v: Any, rule: dict) -> Any:
    kind = rule["kind"]
    if kind == "number":
        return _number(name, v, rule)
    if kind == "vector":
        n = rule["n"]
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise SettingError(name, f"expected a list of {n} numbers, got {v!r}")
        r = {"finite": True, "integer": False, "positive": rule["positive"], "nonneg": False,
             "lo": None, "hi": None}
        return tuple(_number(f"{name}[{i}]", x, r) for i, x in enumerate(v))
    if kind == "choice":
        enum = rule["enum"]
        try:
            return enum(v)
        except ValueError:
            raise SettingError(name, f"expected one of {', '.join(choices(enum))}, got {v!r}") from None
    if kind == "flag":
        if not isinstance(v, bool):
            raise SettingError(name, f"expected true or false, got {v!r}")
        return v
    if kind == "text":
        if not isinstance(v, str):
            raise SettingError(name, f"expected a string, got {v!r}")
        if rule["nonempty"] and not v.strip():
            raise SettingError(name, f"expected {rule['nonempty']}, got {v!r}")
        return v
    if kind == "table":
        if not isinstance(v, dict):
            raise SettingError(name, f"expected a table of NAME = value, got {v!r}")
        return rule["check"](name, v) if rule["check"] else dict(v)
    raise AssertionError(kind)


@dataclass(frozen=True)
class Settings:
    """Base of self-checking settings (see the module docstring)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            rule = f.metadata.get("rule")
            if rule is not None:
                object.__setattr__(self, f.name, clean(f.name, getattr(self, f.name), rule))
        self.check()

    def check(self) -> None:
        """Rules across fields (override); raise SettingError naming the field."""

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def defaults(cls) -> dict:
        out = {}
        for f in fields(cls):
            if f.default is not MISSING:
                out[f.name] = f.default
            elif f.default_factory is not MISSING:
                out[f.name] = f.default_factory()
        return out

    def as_dict(self) -> dict:
        """Plain values (enums as their strings), for TOML and JSON."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.value if isinstance(v, Enum) else (dict(v) if isinstance(v, dict) else v)
        return out


def redefault(cls: type, name: str, default):
    """Field `name` of settings class `cls` with another default (same rule): a subclass
    that serves another problem changes defaults without restating the checks."""
    f = cls.__dataclass_fields__[name]
    return field(default=default, metadata=f.metadata)


# ---- what a field means, for `hil config show --explain` ---------------------------------

def rule_text(rule: dict) -> str:
    """A field's rule in words: "number > 0", "one of a | b", ..."""
    kind = rule["kind"]
    if kind == "number":
        what = "integer" if rule["integer"] else "number"
        if rule["positive"]:
            return f"{what} > 0"
        if rule["nonneg"]:
            return f"{what} >= 0"
        if rule["lo"] is not None or rule["hi"] is not None:
            return f"{what} in [{rule['lo']}, {rule['hi']}]"
        return what
    if kind == "vector":
        return f"{rule['n']} numbers" + (" > 0" if rule["positive"] else "")
    if kind == "choice":
        return "one of " + " | ".join(choices(rule["enum"]))
    if kind == "flag":
        return "true | false"
    if kind == "table":
        return "table of NAME = number"
    return "text"


def _declared_comments(cls) -> dict[str, str]:
    """Each field's comment as declared in its class's source: the comment on its line and
    the comment-only lines under it, else the comment block right above it (the MRO's
    first class that declares the field)."""
    import inspect
    import io
    import tokenize

    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not hasattr(klass, "__dataclass_fields__") or klass is object:
            continue
        try:
            src, _ = inspect.getsourcelines(klass)
        except (OSError, TypeError):
            continue
        comments = {}
        for tok in tokenize.generate_tokens(io.StringIO("".join(src)).readline):
            if tok.type == tokenize.COMMENT:
                comments[tok.start[0] - 1] = (tok.start[1], tok.string.lstrip("#").strip())
        names = set(vars(klass).get("__annotations__", {}))
        for i, line in enumerate(src):
            name = line.strip().split(":", 1)[0].strip()
            if name not in names or ":" not in line or line.strip().startswith("#"):
                continue
            parts = []
            if i in comments:
                col, text = comments[i]
                parts.append(text)
                j = i + 1
                while j < len(src) and src[j].strip().startswith("#") and j in comments and comments[j][0] == col:
                    parts.append(comments[j][1])
                    j += 1
            else:
                j = i - 1
                while j >= 0 and src[j].strip().startswith("#"):
                    parts.insert(0, comments[j][1])
                    j -= 1
            text = " ".join(p for p in parts if p)
            if text or name not in out:    # a subclass that only redefaults keeps the note
                out[name] = text
    return out


def explain(cls) -> list[tuple[str, str, str]]:
    """(field, its rule in words, what it means as its declaration says) per field."""
    notes = _declared_comments(cls)
    return [(f.name, rule_text(f.metadata["rule"]) if "rule" in f.metadata else "", notes.get(f.name, ""))
            for f in fields(cls)]
