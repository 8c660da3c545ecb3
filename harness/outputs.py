"""What every command writes through: output files (a missing folder is created: asking
the user to make it first helps no one), JSON to a file or to stdout (`--json -`: the JSON
alone on stdout, the human-readable report on stderr, so it can be piped), one-line errors
for files, and the progress line of long work."""
from __future__ import annotations

import contextlib
import functools
import json
import math
import re
import sys
import threading
import time
from pathlib import Path

from plants.errors import UserError


SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]{0,127}")


def name_problem(name: str) -> str | None:
    """Why `name` cannot be a log's file stem (None: it can): one path component of letters,
    digits and . _ + -, so a name never reaches outside its folder."""
    if SAFE_NAME.fullmatch(name):
        return None
    return (f"expected a file name of letters, digits and . _ + - (at most 128, not starting "
            f"with . or -), got {name!r}")


def output_file(path: str) -> Path:
    """`path` with its folder created; a one-line UserError if that cannot be done."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"{path}: {p.parent} is a file, expected a folder") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot create its folder {p.parent} ({exc.strerror or exc})") from None
    return p


def prepare_outputs(*dests: str | None) -> None:
    """Create the folders of the output files a command will write (None and - skipped)."""
    for d in dests:
        if d and d != "-":
            output_file(d)


def finite(obj):
    """obj with every NaN and infinity as None: JSON has no NaN (null means "no value")."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if hasattr(obj, "dtype") and hasattr(obj, "tolist"):     # numpy scalars and arrays
        return finite(obj.tolist())
    return obj


def write_json(dest: str, obj, stdout=None, **dump) -> None:
    """JSON to the file `dest` (its folder created), or to `stdout` (default sys.stdout)
    for "-"; NaN and infinities are written as null (strict JSON)."""
    obj = finite(obj)
    dump.setdefault("allow_nan", False)
    if dest == "-":
        out = stdout or sys.stdout
        json.dump(obj, out, indent=1, **dump)
        out.write("\n")
        out.flush()
        return
    with open(output_file(dest), "w") as fh:
        json.dump(obj, fh, indent=1, **dump)
    print(f"wrote {dest}")


@contextlib.contextmanager
def report_stream(json_dest: str | None):
    """With `--json -` stdout carries only the JSON: the report goes to stderr. Yields the
    real stdout, for write_json."""
    stdout = sys.stdout
    if json_dest == "-":
        with contextlib.redirect_stdout(sys.stderr):
            yield stdout
    else:
        yield stdout


def file_errors(func):
    """A file that cannot be read or written is a one-line error, not a traceback."""
    @functools.wraps(func)
    def wrapper(args):
        try:
            return func(args)
        except OSError as exc:
            if isinstance(exc, BrokenPipeError):
                raise
            name = exc.filename or "output"
            raise UserError(f"{name}: {exc.strerror or exc}") from None
    return wrapper


class Progress:
    """The one progress line of long work (benches, campaigns) on stderr: done / running /
    failed / elapsed / ETA, rewritten in place on a terminal, else one flushed line per
    finished item. Thread-safe (a campaign's events arrive on the Dask client's thread)."""

    def __init__(self, total: int, label: str, stream=None) -> None:
        self.total, self.label, self.stream = total, label, stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.monotonic()
        self.running: set = set()
        self.finished: set = set()
        self.done = self.failed = 0
        self.lock = threading.Lock()

    def line(self) -> str:
        el = time.monotonic() - self.t0
        eta = duration(el / self.done * (self.total - self.done)) if self.done else "?"
        run = f", {len(self.running)} running" if self.running else ""
        return (f"{self.label}: {self.done}/{self.total} done{run}, {self.failed} failed, "
                f"{duration(el)} elapsed, eta {eta}")

    def started(self, key) -> None:
        with self.lock:
            if key not in self.finished:
                self.running.add(key)
            if self.tty:
                self._show("")

    def step(self, note: str = "", key=None, failed: bool = False) -> None:
        """One item finished (`key`: the one `started` named)."""
        with self.lock:
            self.running.discard(key)
            self.finished.add(key)
            self.done += 1
            self.failed += bool(failed)
            self._show(f"  {note}" if note else "")
            if self.tty and self.done == self.total:
                print(file=self.stream, flush=True)

    def tick(self) -> None:
        with self.lock:
            self._show("")

    def _show(self, note: str) -> None:
        if self.tty:
            print("\r" + self.line()[:150].ljust(100), end="", file=self.stream, flush=True)
        else:
            print(self.line() + note, file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty and self.done != self.total:
            print(file=self.stream, flush=True)


def duration(s: float) -> str:
    """12s, 3m05s, 1h02m."""
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600}h{s // 60 % 60:02d}m"
    return f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"
