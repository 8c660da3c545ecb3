"""Campaigns: many sessions in parallel on Dask distributed (`hil campaign FILE.toml`).

    [campaign]  name (results in <root>/<name>/, root = <base output.dir>/campaigns or --out),
                base (a session configuration, relative to this file), repeats
    [set]       "SECTION.FIELD" = value for every point ("plant.params.m_ee" for a table entry)
    [grid]      "SECTION.FIELD" = [values]: the full factorial
    [sample]    samples, seed, "SECTION.FIELD" = { uniform = [lo, hi] } | { normal = [mean, std] }
                | { choice = [...] }: `samples` seeded draws, crossed with the grid

Every point's Config is built (and so checked) before anything runs. A point is named
<id>-r<repeat>, id = a hash of its configuration's differences from the defaults (output
excluded), so an edited campaign or base file runs new points; its log is <name>.mcap and, once the
session is over (finished, aborted or failed), the client writes <name>.json: its result
row. A rerun skips points that have a result JSON (failed ones too, unless
--retry-failed) and reruns the others, replacing a stale log.

The engine: a Dask client on `--scheduler` (an address or a scheduler file;
$DASK_SCHEDULER_ADDRESS) or on a local cluster of single-threaded worker processes on
127.0.0.1. A point on a virtual bus gets a channel of its own (no cross-talk between
sessions in one process); a point on a real bus needs the Dask resource `rig-<interface>-
<channel>` = 1, so it runs only on a worker holding that rig, one at a time (on a local
cluster the first worker holds every rig of the campaign). Sessions that need Algorithm 1
(FF, FB, RTI) wait for one task per model that fills its cache, instead of racing to.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
import functools
import hashlib
import itertools
import json
import math
import os
from pathlib import Path
import re
import signal
import sys
import threading
import time
import uuid

from can_bridge.wire.bus import parse_spec
from harness import campaign_report
from harness.config import SECTIONS, Config, load, parse_sets, read_toml
from harness.methods import build_method, needs_alg1
from harness.outputs import Progress, duration, file_errors, output_file
from harness.session import Session, Terminated, threading_main
from plants.errors import UserError

DISTRIBUTIONS = ("uniform", "normal", "choice")
# Every point's configuration is built and checked before any runs (~0.5 ms a point on
# these machines): 10^5 points take about a minute, and a campaign of 10^5 sessions is
# days of work on one machine anyway
MAX_POINTS = 100_000
PROGRESS_FROM, PROGRESS_S = 2_000, 2.0
DASHBOARD_PORT = 8787


# ---- the campaign file -------------------------------------------------------------------

@dataclass(frozen=True)
class Point:
    name: str              # <id>-r<repeat>: the log's and the result's file stem
    repeat: int
    sample: int | None
    axes: dict             # grid and sample key -> value
    config: Config         # bus isolated, output.dir = the campaigns' root (Algorithm 1 cache)
    log: Path
    rig: str | None        # Dask resource of a real bus

    @property
    def result(self) -> Path:
        return self.log.with_suffix(".json")

    def row(self, outcome: dict) -> dict:
        """The results row: this point's identity (also over an older row of it), its outcome."""
        ident = {"point": self.name, "repeat": self.repeat, "sample": self.sample, **self.axes,
                 "method": self.config.method.name}
        return {**ident, "log": str(self.log), **{k: v for k, v in outcome.items() if k not in ident}}


@dataclass(frozen=True)
class Campaign:
    path: Path
    name: str
    folder: Path
    points: list
    grid: tuple            # the grid's keys
    axes: tuple            # grid keys, then sample keys


def _where(path, table: str) -> str:
    return f"campaign {path} [{table}]"


def _strip(exc: Exception) -> str:
    return re.sub(r"^config ", "", str(exc))


def _flatten(d: dict, prefix: str = "", leaf=lambda v: False) -> dict:
    """Dotted keys, quoted ("task.T" = 1) or bare (task.T = 1, a nested table in TOML)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not leaf(v):
            out.update(_flatten(v, key + ".", leaf))
        else:
            out[key] = v
    return out


def _check_key(where: str, key: str, base: Config) -> None:
    parts = key.split(".")
    if len(parts) not in (2, 3) or not all(parts):
        raise UserError(f"{where} {key}: expected SECTION.FIELD or SECTION.FIELD.NAME, e.g. task.T "
                        "or plant.params.m_ee")
    sec, fld = parts[:2]
    if sec not in SECTIONS:
        raise UserError(f"{where} {key}: unknown section {sec!r}; expected one of " + ", ".join(SECTIONS))
    if sec == "output":
        raise UserError(f"{where} {key}: the campaign decides where logs go ([campaign] name, --out)")
    if fld not in SECTIONS[sec].field_names():
        raise UserError(f"{where} {key}: unknown field; expected one of "
                        + ", ".join(f"{sec}.{f}" for f in sorted(SECTIONS[sec].field_names())))
    if len(parts) == 3 and not isinstance(getattr(getattr(base, sec), fld), dict):
        raise UserError(f"{where} {key}: {sec}.{fld} is not a table; expected {sec}.{fld}")


def apply(cfg: Config, flat: dict) -> Config:
    """cfg with dotted-key overrides; a table entry (plant.params.m_ee) merges into the table."""
    sections: dict = {}
    for key, v in flat.items():
        sec, fld, *sub = key.split(".")
        if sub:
            table = sections.setdefault(sec, {}).setdefault(fld, dict(getattr(getattr(cfg, sec), fld)))
            table[sub[0]] = v
        else:
            sections.setdefault(sec, {})[fld] = v
    return cfg.with_overrides(**sections) if sections else cfg


def _check_value(where: str, cfg: Config, key: str, value, label: str = "") -> None:
    try:
        apply(cfg, {key: value})
        if key == "wire.bus":
            rig_resource(value)
    except UserError as exc:
        raise UserError(f"{where} {key}{label} = {value!r}: {_strip(exc)}") from None


def _count(where: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise UserError(f"{where}: expected an integer >= {minimum}, got {value!r}")
    return value


def _distribution(where: str, key: str, spec) -> tuple[str, list]:
    form = "{ uniform = [lo, hi] }, { normal = [mean, std] } or { choice = [a, b, ...] }"
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise UserError(f"{where} {key}: expected {form}, got {spec!r}")
    kind, args = next(iter(spec.items()))
    if kind == "choice":
        if not isinstance(args, list) or not args:
            raise UserError(f"{where} {key}: choice expects a non-empty list, got {args!r}")
        return kind, args
    if (not isinstance(args, list) or len(args) != 2
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in args)):
        raise UserError(f"{where} {key}: {kind} expects two finite numbers, got {args!r}")
    if kind == "uniform" and args[0] > args[1]:
        raise UserError(f"{where} {key}: uniform expects [lo, hi] with lo <= hi, got {args!r}")
    if kind == "normal" and args[1] < 0:
        raise UserError(f"{where} {key}: normal expects [mean, std] with std >= 0, got {args!r}")
    return kind, [float(a) for a in args]


def _draw(rng, kind: str, args: list):
    if kind == "uniform":
        return float(rng.uniform(*args))
    if kind == "normal":
        return float(rng.normal(*args))
    return args[int(rng.integers(len(args)))]


@functools.cache
def _defaults() -> dict:
    return Config().as_dict()


def point_id(cfg: Config) -> str:
    """A hash of what differs from the defaults (output aside): a field added to the project
    later, at its default, leaves every name, and so every result, as it was."""
    d, default = cfg.self_contained().as_dict(), _defaults()   # a model file by its contents
    diff = {f"{sec}.{k}": v for sec, body in d.items() if sec != "output"
            for k, v in body.items() if default[sec].get(k) != v}
    return hashlib.sha256(json.dumps(diff, sort_keys=True, default=str).encode()).hexdigest()[:10]


def load_campaign(path: str | Path, root: str | Path | None = None, extra: dict | None = None,
                  stream=None) -> Campaign:
    """The campaign in `path` (`extra`: --set's dotted keys over its [set]), every point's
    configuration built; a one-line UserError naming the file, the table and the key otherwise.
    At most MAX_POINTS points; checking more than PROGRESS_FROM says how far it got on
    `stream` (stderr) every PROGRESS_S."""
    import numpy as np

    p = Path(path)
    data = read_toml(p, "campaign file", "campaign")
    for table, body in data.items():
        if table not in ("campaign", "set", "grid", "sample"):
            raise UserError(f"campaign {p}: unknown table [{table}]; expected campaign, set, grid, sample")
        if not isinstance(body, dict):
            raise UserError(f"campaign {p}: [{table}] must be a table")
    head = data.get("campaign")
    if head is None:
        raise UserError(f"campaign {p}: expected a [campaign] table (name = ...)")
    for k in head:
        if k not in ("name", "base", "repeats", "description"):
            raise UserError(f"{_where(p, 'campaign')} {k}: unknown key; expected name, base, repeats, description")
    name = head.get("name", p.stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name):
        raise UserError(f"{_where(p, 'campaign')} name: expected a folder name of letters, digits, . _ -, got {name!r}")
    repeats = _count(f"{_where(p, 'campaign')} repeats", head.get("repeats", 1), 1)
    if "base" in head:
        if not isinstance(head["base"], str):
            raise UserError(f"{_where(p, 'campaign')} base: expected the path of a session .toml, got {head['base']!r}")
        try:
            base = load(p.parent / head["base"])
        except UserError as exc:
            raise UserError(f"{_where(p, 'campaign')} base: {exc}") from None
    else:
        base = Config()

    sets = {}
    for table, body in (("set", data.get("set", {})), ("--set", extra or {})):
        where = _where(p, "set") if table == "set" else f"campaign {p} --set"
        for k, v in _flatten(body).items():
            _check_key(where, k, base)
            _check_value(where, base, k, v)
            sets[k] = v
    try:
        fixed = apply(base, sets)
    except UserError as exc:
        raise UserError(f"{_where(p, 'set')}: {_strip(exc)}") from None
    grid = _flatten(data.get("grid", {}))
    for k, values in grid.items():
        _check_key(_where(p, "grid"), k, base)
        if k in sets:
            raise UserError(f"{_where(p, 'grid')} {k}: also in [set]; a key is fixed or an axis, not both")
        if not isinstance(values, list) or not values:
            raise UserError(f"{_where(p, 'grid')} {k}: expected a non-empty list of values, got {values!r}")
        for v in values:
            _check_value(_where(p, "grid"), fixed, k, v)
    sample = dict(data.get("sample", {}))
    samples, seed = sample.pop("samples", None), sample.pop("seed", 0)
    dists = {}
    # a distribution is the innermost table: { uniform = [lo, hi] }
    for k, spec in _flatten(sample, leaf=lambda v: not any(isinstance(x, dict) for x in v.values())).items():
        _check_key(_where(p, "sample"), k, base)
        if k in sets or k in grid:
            raise UserError(f"{_where(p, 'sample')} {k}: also in [set] or [grid]")
        dists[k] = _distribution(_where(p, "sample"), k, spec)
    draws: list = [None]
    if dists or samples is not None:
        samples = _count(f"{_where(p, 'sample')} samples", samples, 1)
        seed = _count(f"{_where(p, 'sample')} seed", seed, 0)
        if not dists:
            raise UserError(f"{_where(p, 'sample')}: samples = {samples} but no distribution to draw from")
    total = math.prod(len(v) for v in grid.values()) * (samples or 1) * repeats
    if total > MAX_POINTS:
        shape = " x ".join([str(len(v)) for v in grid.values()] + [f"{samples} samples"] * bool(samples)
                           + [f"{repeats} repeats"] * (repeats > 1))
        raise UserError(f"campaign {p}: {total} points ({shape}); at most {MAX_POINTS} in one campaign: "
                        "split it, or sample the space ([sample] samples = ...)")
    if dists:
        rng = np.random.default_rng(seed)
        draws = [{k: _draw(rng, *d) for k, d in dists.items()} for _ in range(samples)]
        for i, d in enumerate(draws):
            for k, v in d.items():
                _check_value(_where(p, "sample"), fixed, k, v, f" (draw {i})")

    root = Path(root) if root is not None else Path(base.output.dir) / "campaigns"
    root = root.resolve()   # workers started elsewhere write to the same place
    folder = root / name
    points, seen = [], {}
    stream = stream or sys.stderr
    t0 = last = time.monotonic()
    if total > PROGRESS_FROM:
        print(f"campaign {name}: checking {total} points ...", file=stream, flush=True)
    for si, d in enumerate(draws):
        for combo in itertools.product(*grid.values()):
            if total > PROGRESS_FROM and time.monotonic() - last > PROGRESS_S:
                last, k = time.monotonic(), len(points)
                print(f"campaign {name}: checked {k}/{total} points, {duration(last - t0)} elapsed, "
                      f"eta {duration((last - t0) / max(k, 1) * (total - k))}", file=stream, flush=True)
            axes = {**dict(zip(grid, combo)), **(d or {})}
            try:
                cfg = apply(fixed, {**axes, "output.dir": str(root), "output.name": ""})
                rig = rig_resource(cfg.wire.bus)
            except UserError as exc:
                raise UserError(f"campaign {p}: the point {axes}: {_strip(exc)}") from None
            pid = point_id(cfg)
            for r in range(repeats):
                stem = f"{pid}-r{r}"
                if stem in seen:
                    raise UserError(f"{_where(p, 'grid' if grid else 'sample')}: the points {seen[stem]} and {axes} are the same "
                                    "configuration; use [campaign] repeats to run one several times")
                seen[stem] = axes
                points.append(Point(stem, r, si if d is not None else None, axes, own_channel(cfg, stem),
                                    folder / f"{stem}.mcap", rig))
    if total > PROGRESS_FROM:
        print(f"campaign {name}: {total} points checked in {duration(time.monotonic() - t0)}",
              file=stream, flush=True)
    return Campaign(p, name, folder, points, tuple(grid), tuple(grid) + tuple(dists))


# ---- sessions on the engine ----------------------------------------------------------------

def rig_resource(bus: str) -> str | None:
    """The Dask resource of a real bus (`rig-socketcan-can0`); None for a virtual one."""
    spec = parse_spec(bus)
    if spec.is_virtual:
        return None
    return "rig-" + re.sub(r"[^A-Za-z0-9]+", "-", f"{spec.interface}-{spec.channel or ''}").strip("-")


def own_channel(cfg: Config, tag: str) -> Config:
    """cfg on a virtual channel of its own (virtual:campaign-<tag>); a real bus unchanged."""
    spec = parse_spec(cfg.wire.bus)
    if not spec.is_virtual:
        return cfg
    opts = "".join(f",{k}={str(v).lower()}" for k, v in spec.kwargs.items())
    return cfg.with_overrides(wire={"bus": f"virtual:campaign-{tag}{opts}"})


def prepare_method(cfg: Config) -> None:
    """Fill the Algorithm 1 cache of cfg's method (one task per model, before its sessions)."""
    build_method(cfg, cfg.make_problem(), cfg.make_model(), Path(cfg.output.dir) / ".cache")


def session_need(cfg: Config):
    if not needs_alg1(cfg):
        return None
    d = cfg.as_dict()
    key = json.dumps([d["task"], d["model"], d["method"]["hessian"], d["method"]["alg1_max_iter"],
                      d["output"]["dir"]], sort_keys=True, default=str)
    return key, prepare_method, cfg


def _scheduler(scheduler: str | None) -> str | None:
    return scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS") or None


def _local_cluster(n: int, rigs, dashboard: int | None):
    import logging
    from distributed import LocalCluster

    # off: the scheduler's HTTP server (health checks) still starts, on any free loopback port
    http = {"dashboard": dashboard is not None, "dashboard_address": f"127.0.0.1:{dashboard or 0}"}
    quiet = logging.ERROR   # dask's shutdown chatter would bury the progress lines
    if not rigs:
        return LocalCluster(n_workers=n, processes=True, threads_per_worker=1, host="127.0.0.1",
                            scheduler_kwargs=http, silence_logs=quiet)
    # a rig is one device: only the first worker holds it, so its points run one at a time
    from distributed import Nanny, Scheduler, SpecCluster
    opts = {"nthreads": 1, "host": "127.0.0.1", "dashboard": False, "silence_logs": quiet}
    workers = {i: {"cls": Nanny, "options": {**opts, **({"resources": {r: 1 for r in rigs}} if i == 0 else {})}}
               for i in range(n)}
    return SpecCluster(workers=workers, silence_logs=quiet,
                       scheduler={"cls": Scheduler, "options": {"host": "127.0.0.1", **http}})


CONNECT_TIMEOUT_S = 10.0


def _connect(scheduler: str, timeout: float):
    """A Client of the scheduler at `scheduler`, or a one-line UserError within `timeout` s
    (plus a second): Client's own timeout does not bound a peer that accepts and never
    speaks (it hung past 90 s), and a peer that speaks something else made it allocate what
    its first bytes said (MemoryError), so the connection is made in a thread of its own."""
    import threading
    from distributed import Client

    result: list = []

    def connect():
        try:
            if scheduler.endswith(".json") or Path(scheduler).is_file():
                result.append(Client(scheduler_file=scheduler, timeout=f"{timeout}s"))
            else:
                result.append(Client(scheduler, timeout=f"{timeout}s"))
        except BaseException as exc:  # noqa: BLE001 - whatever it was, the peer is not usable
            result.append(exc)

    t = threading.Thread(target=connect, name="dask-connect", daemon=True)
    t.start()
    t.join(timeout + 1.0)
    if not result:
        raise UserError(f"--scheduler {scheduler}: no Dask scheduler answered within {timeout:g} s")
    out = result[0]
    if isinstance(out, (OSError, TimeoutError)):
        raise UserError(f"--scheduler {scheduler}: no Dask scheduler answered ({out})")
    if isinstance(out, BaseException):
        raise UserError(f"--scheduler {scheduler}: something answered, but not a Dask scheduler "
                        f"({type(out).__name__})")
    return out


@contextlib.contextmanager
def engine(workers: int | None = None, scheduler: str | None = None, rigs=(),
           dashboard: int | None = DASHBOARD_PORT, stream=None):
    """A Dask client: on the cluster at `scheduler` (tcp://HOST:PORT or a scheduler file), else
    on a new local cluster of `workers` (default: one per core) single-threaded processes."""
    from distributed import Client

    stream = stream or sys.stderr   # at call time: stderr may have been replaced since import

    scheduler, cluster = _scheduler(scheduler), None
    if scheduler:
        if scheduler.endswith(".json") and not Path(scheduler).is_file():
            raise UserError(f"--scheduler {scheduler}: scheduler file not found (dask scheduler --scheduler-file)")
        client = _connect(scheduler, CONNECT_TIMEOUT_S)
        what = f"cluster {client.scheduler.address}"
    else:
        n = workers or os.cpu_count() or 1
        cluster = _local_cluster(n, sorted(rigs), dashboard)
        client = Client(cluster)
        what = f"local cluster, {n} worker process{'es' if n > 1 else ''}"
    try:
        info = client.scheduler_info()   # dashboard_link names a port even when none listens
        on = cluster is None or dashboard is not None
        dash = client.dashboard_link if on and info.get("services", {}).get("dashboard") else "off"
        threads = sum(w["nthreads"] for w in info["workers"].values())
        print(f"engine: {what} ({len(info['workers'])} workers, {threads} threads); dashboard {dash}",
              file=stream, flush=True)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _call(func, arg, *_ready):
    return func(arg)


def _submit(client, func, args, needs=None, resources=None, tag="task"):
    """One future per argument, after one prerequisite task per distinct need."""
    token = uuid.uuid4().hex[:8]   # unique keys: two campaigns on one scheduler never share results
    ready, futures = {}, []
    for i, a in enumerate(args):
        need = needs(a) if needs else None
        deps = ()
        if need is not None:
            key, nfunc, narg = need
            if key not in ready:
                ready[key] = client.submit(nfunc, narg, pure=False, key=f"prepare-{token}-{len(ready)}")
            deps = (ready[key],)
        res = resources(a) if resources else None
        futures.append(client.submit(_call, func, a, *deps, pure=False, resources=res or None,
                                     key=f"{tag}-{token}-{i}"))
    return futures


def engine_map(func, args, *, workers: int | None = None, scheduler: str | None = None,
               needs=None, resources=None, on_result=None, stream=None) -> list:
    """[func(a) for a in args] on the engine, in order; on_result(i, result) as each finishes.
    `needs(a)` -> (key, f, x) or None: f(x) runs once per key before the args that need it;
    `resources(a)` -> a Dask resource dict or None. One worker and no scheduler: in this
    process, one after another, without a cluster."""
    args = list(args)
    if workers == 1 and not _scheduler(scheduler):
        out, done = [], set()
        for i, a in enumerate(args):
            need = needs(a) if needs else None
            if need is not None and need[0] not in done:
                need[1](need[2])
                done.add(need[0])
            out.append(func(a))
            if on_result:
                on_result(i, out[-1])
        return out
    from distributed import as_completed

    rigs = {r for a in args for r in (resources(a) or {})} if resources else set()
    with engine(workers, scheduler, rigs, stream=stream) as client:
        futures = _submit(client, func, args, needs, resources, getattr(func, "__name__", "task"))
        index = {f.key: i for i, f in enumerate(futures)}
        out = [None] * len(args)
        for f in as_completed(futures):
            i = index[f.key]
            out[i] = f.result()   # a task's exception is raised here, with its traceback
            if on_result:
                on_result(i, out[i])
        return out


def map_sessions(func, configs, **kw) -> list:
    """engine_map for func(config) that runs a session: each on a bus channel of its own,
    Algorithm 1 computed once per model, real buses on their rig's worker."""
    configs = [own_channel(c, c.output.name or f"{os.getpid()}-{i}") for i, c in enumerate(configs)]

    def rig(cfg):
        r = rig_resource(cfg.wire.bus)
        return {r: 1} if r else None
    return engine_map(func, configs, needs=session_need, resources=rig, **kw)


# ---- one point, on a worker ----------------------------------------------------------------

def _one_line(exc: BaseException) -> str:
    text = str(exc) if isinstance(exc, UserError) else f"{type(exc).__name__}: {exc}"
    return (text.strip().splitlines() or [type(exc).__name__])[0][:400]


def _metrics(log: Path) -> dict:
    try:
        return campaign_report.log_metrics(log)
    except Exception as exc:   # a log this reader does not follow is the row's note, not a crash
        return {**campaign_report.log_metrics(Path("")), "reason": f"log not read: {_one_line(exc)}"}


def run_point(task: dict) -> dict:
    """One point's session (a Dask task): its result row; a failure is recorded, not raised."""
    import logging

    t0 = time.perf_counter()
    try:
        from distributed import get_worker
        worker = get_worker()
        worker.log_event(task["topic"], task["point"])   # the client counts it as running
        where = worker.address
    except (ImportError, ValueError):
        where = "local"
    logging.getLogger("canopen").setLevel(logging.CRITICAL)   # as `hil` does: errors are ours
    status, error = "ok", ""
    t = time.perf_counter()
    try:
        Session(task["config"], Path(task["log"]), out=lambda *_: None, overwrite=True).run()
    except Exception as exc:
        status, error = "error", _one_line(exc)
    session_s = time.perf_counter() - t
    row = {"status": status, "error": error, "session_s": session_s, **_metrics(Path(task["log"]))}
    if row["aborts"]:
        row["status"] = "aborted"
    log = task["log"] if Path(task["log"]).is_file() else ""   # a session refused at its start leaves none
    return {**row, "wall_s": time.perf_counter() - t0, "worker": where, "log": log}


# ---- a campaign -------------------------------------------------------------------------

def read_row(point: Point) -> dict | None:
    try:
        return json.loads(point.result.read_text())
    except (OSError, ValueError):
        return None   # absent, or cut while written: the point runs again


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)   # a reader sees the old file or the whole new one


def run_campaign(camp: Campaign, *, workers: int | None = None, scheduler: str | None = None,
                 fresh: bool = False, retry_failed: bool = False, dashboard: int | None = DASHBOARD_PORT,
                 stream=None) -> list[dict]:
    """Run the points without a result yet; every point's row (in campaign order), also
    written to results.csv and results.parquet in the campaign folder."""
    stream = stream or sys.stderr
    camp.folder.mkdir(parents=True, exist_ok=True)
    rows = {}
    for p in camp.points if not fresh else ():
        r = read_row(p)
        if r is not None and (r.get("status") == "ok" or not retry_failed):
            rows[p.name] = p.row(r)
    todo = [p for p in camp.points if p.name not in rows]
    print(f"campaign {camp.name}: {len(camp.points)} points, {len(rows)} with results, {len(todo)} to run; "
          f"results in {camp.folder}", file=stream, flush=True)
    try:
        if todo:
            t = time.perf_counter()
            ran = _run(camp, todo, rows, workers, scheduler, dashboard, stream)
            print(f"campaign {camp.name}: {len(todo)} points in {ran:.2f} s from the first submission, "
                  f"{time.perf_counter() - t:.2f} s with the engine's start and stop", file=stream, flush=True)
    finally:
        out = [rows[p.name] for p in camp.points if p.name in rows]
        if out:
            campaign_report.write_results(out, camp.folder, camp.axes)
    return out


def _run(camp, todo, rows, workers, scheduler, dashboard, stream) -> float:
    from distributed import as_completed

    rigs = {p.rig for p in todo if p.rig}
    with engine(workers, scheduler, rigs, dashboard, stream) as client:
        have = {r for w in client.scheduler_info()["workers"].values() for r in w.get("resources", {})}
        for r in sorted(rigs - have):
            print(f"campaign {camp.name}: no worker holds {r} yet; its points wait for one "
                  f"(dask worker ... --resources {r}=1)", file=stream, flush=True)
        board = Progress(len(todo), f"campaign {camp.name}", stream)
        topic = f"hil-campaign-{uuid.uuid4().hex[:8]}"
        client.subscribe_topic(topic, lambda event: board.started(event[1]))
        t0 = time.perf_counter()
        tasks = [{"point": p.name, "config": p.config, "log": str(p.log), "topic": topic, "rig": p.rig}
                 for p in todo]
        futures = _submit(client, run_point, tasks, lambda t: session_need(t["config"]),
                          lambda t: {t["rig"]: 1} if t["rig"] else None, "point")
        by_key = {f.key: p for f, p in zip(futures, todo)}
        stop = threading.Event()
        if board.tty:   # elapsed and ETA move between finishes too
            threading.Thread(target=lambda: [board.tick() for _ in iter(lambda: stop.wait(1.0), True)],
                             daemon=True).start()
        try:
            for f in as_completed(futures):
                p = by_key[f.key]
                try:
                    outcome = f.result()
                except Exception as exc:   # the worker died (KilledWorker), or a prerequisite failed
                    outcome = {**_metrics(p.log), "status": "error", "error": _one_line(exc)}
                row = p.row(outcome)
                _write_json(p.result, row)
                rows[p.name] = row
                board.step(f"{p.name} {row['method']} {row['status']} {row.get('wall_s', math.nan):.1f} s", p.name,
                           row["status"] != "ok")
            return time.perf_counter() - t0
        except KeyboardInterrupt:
            client.cancel(futures)
            raise
        finally:
            stop.set()
            board.close()


# ---- the command ------------------------------------------------------------------------------

def add_engine_options(p, jobs_alias: bool = False) -> None:
    names = ("--workers", "--jobs") if jobs_alias else ("--workers",)
    p.add_argument(*names, dest="workers", type=int, default=0, metavar="N",
                   help="worker processes on this machine (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="use an existing Dask cluster: tcp://HOST:PORT or a scheduler file "
                        "(default: $DASK_SCHEDULER_ADDRESS, else a local cluster)")


def workers_of(args) -> int:
    n = getattr(args, "workers", 0) or 0
    if n < 0:
        raise UserError(f"--workers {n}: expected a positive number of worker processes")
    return n or os.cpu_count() or 1


# ---- the command ---------------------------------------------------------------------------

def dashboard_port(text: str | None) -> int | None:
    """The dashboard's port (None: off). Dask serves it only with bokeh installed (the
    `dashboard` extra): without it the default is off, and asking for it is a warning."""
    import importlib.util
    if text == "off":
        return None
    port = _port(text or str(DASHBOARD_PORT))
    if importlib.util.find_spec("bokeh") is None:
        if text is not None:
            print("hil: warning: --dashboard needs bokeh (pip install -e '.[dashboard]'); no dashboard",
                  file=sys.stderr, flush=True)
        return None
    return port


def cmd(args) -> int:
    camp = load_campaign(args.file, args.out, parse_sets(args.set))
    dashboard = dashboard_port(args.dashboard)
    if args.report:
        output_file(str(Path(args.report) / "x"))   # its folder, before the sessions
    interrupted = 0
    if args.no_run:
        rows = [p.row(r) for p in camp.points if (r := read_row(p)) is not None]
        if not rows:
            raise UserError(f"campaign {camp.name}: no results in {camp.folder} yet; run it without --no-run")
    else:
        def on_term(signum, frame):
            raise Terminated
        old = signal.signal(signal.SIGTERM, on_term) if threading_main() else None
        try:
            rows = run_campaign(camp, workers=workers_of(args), scheduler=args.scheduler, fresh=args.fresh,
                                retry_failed=args.retry_failed, dashboard=dashboard)
        except KeyboardInterrupt as exc:   # Ctrl-C, SIGTERM: the report of what finished
            interrupted = 143 if isinstance(exc, Terminated) else 130
            rows = [p.row(r) for p in camp.points if (r := read_row(p)) is not None]
            partial = [p for p in camp.points if p.log.exists() and not p.result.exists()]
            print(f"campaign {camp.name}: interrupted: {len(rows)} of {len(camp.points)} points finished"
                  + (f"; {len(partial)} unfinished points left partial logs in {camp.folder} (each "
                     "is replaced when the campaign runs again)" if partial else ""), file=sys.stderr, flush=True)
        finally:
            if old is not None:
                signal.signal(signal.SIGTERM, old)
    campaign_report.print_summary(rows, len(camp.points))
    if rows:
        print(f"results: {camp.folder / 'results.csv'} (and results.parquet)")
    if args.report and rows:
        for path in campaign_report.plot(rows, camp, args.report):
            print(f"wrote {path}")
    return interrupted


def _port(text: str) -> int:
    if not text.isdigit() or int(text) > 65535:
        raise UserError(f"--dashboard {text!r}: expected a port number (0: any free one) or off")
    return int(text)


def register(sub) -> None:
    c = sub.add_parser("campaign", help="many sessions in parallel over a grid of configurations (Dask)",
                       description="Run every point of a campaign file as a logged session on Dask "
                                   "distributed; one row per point in results.csv and results.parquet.")
    c.add_argument("file", help="campaign .toml ([campaign], [set], [grid], [sample])")
    add_engine_options(c)
    c.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a field of every point, over the file's [set] (repeatable)")
    c.add_argument("--out", metavar="DIR", help="folder of the campaigns (default: <output.dir>/campaigns)")
    c.add_argument("--report", metavar="DIR", help="draw the cost distributions and trials-to-threshold plots")
    c.add_argument("--no-run", action="store_true", help="only report the results there are")
    c.add_argument("--fresh", action="store_true", help="run every point again, ignoring earlier results")
    c.add_argument("--retry-failed", action="store_true", help="run the failed points again")
    c.add_argument("--dashboard", default=None, metavar="PORT",
                   help=f"the local cluster's dashboard port on 127.0.0.1 (default {DASHBOARD_PORT} when "
                        "bokeh is installed, the 'dashboard' extra; off)")
    c.set_defaults(func=file_errors(cmd))
