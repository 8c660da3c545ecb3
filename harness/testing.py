"""`hil test`: scenarios (a session configuration, its faults, expectations) run as logged
sessions and judged from their logs; a console table, JUnit XML, JSON, an exit status.

    hil test                                  # the shipped suite, harness/scenarios/*.toml
    hil test my.toml scenarios/ [-k NAME]     # files and folders of scenarios
    hil test --junit report.xml --json report.json --out logs/tests
    hil test --judge logs/tests/x.mcap x.toml # judge an existing log again

A scenario file is a session TOML (any of [task], [model], [plant], [wire], [method];
[output] is the runner's) plus `[scenario]` (name, description), `[[faults]]`
(can_bridge.faults) and `[[expect]]` (harness.verdicts): see docs/testing.md. On the
virtual bus each scenario gets a bus of its own. The session may abort (that is often the
point); the verdicts are computed from its log alone, so `--judge` gives the same answer
later. Exit status: 0 if every expectation passed, 1 otherwise (2: a bad file or option).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import itertools
import os
from pathlib import Path
import signal
import socket
import sys
import time
from typing import Optional
from xml.etree import ElementTree as ET

from harness.config import SECTIONS, ConfigError, from_dict, parse_sets, read_toml
from harness.log.analyze import open_log
from harness.outputs import name_problem, output_file, prepare_outputs, report_stream, write_json
from harness.session import Session, Terminated, threading_main
from harness.verdicts import ERROR, FAIL, PASS, Expectation, Verdict, judge, parse_expectation
from plants.errors import UserError

SUITE = Path(__file__).resolve().parent / "scenarios"
_bus_counter = itertools.count()


@dataclass
class Scenario:
    name: str
    description: str
    path: Optional[Path]
    config: object                # harness.config.Config, faults included
    expect: list[Expectation]


@dataclass
class ScenarioResult:
    scenario: Scenario
    log: Optional[Path]
    wall_s: float
    session: str                  # "finished", "aborted: ...", "error: ..."
    output: list[str] = field(default_factory=list)
    verdicts: list[Verdict] = field(default_factory=list)
    stop_signal: int = 0          # the run was told to stop (SIGINT, SIGTERM) during this one
    started: float = 0.0          # time.time() at its start

    @property
    def ok(self) -> bool:
        return all(v.ok for v in self.verdicts)


# ---------------------------------------------------------------------------- loading

def scenario_from_dict(d: dict, name: str, path: Optional[Path] = None) -> Scenario:
    """A scenario from its parsed TOML; a one-line UserError naming the file and the table."""
    where = f"scenario {path or name}"
    d = dict(d)
    head = d.pop("scenario", {})
    if not isinstance(head, dict):
        raise UserError(f"{where} [scenario]: expected a table")
    for key in head:
        if key not in ("name", "description"):
            raise UserError(f"{where} [scenario] {key}: unknown; expected name, description")
    expect = d.pop("expect", None)
    if not isinstance(expect, list) or not expect:
        raise UserError(f"{where}: no [[expect]] table: a scenario needs at least one expectation")
    if "output" in d:
        raise UserError(f"{where} [output]: set by the runner (hil test --out)")
    for sec in d:
        if sec not in SECTIONS and sec != "faults":
            raise UserError(f"{where}: unknown table [{sec}]; expected scenario, expect, faults, "
                            + ", ".join(s for s in SECTIONS if s != "output"))
    try:
        cfg = from_dict(d)
    except ConfigError as exc:
        raise UserError(f"{where}: {exc}") from None
    exps = [parse_expectation(e, i, f"{where} expect") for i, e in enumerate(expect)]
    for e in exps:      # a fault that is not there is a bad file, not a failed verdict
        k = e.params.get("fault")
        if k is not None and not k < len(cfg.faults):
            have = f"faults 0..{len(cfg.faults) - 1}" if cfg.faults else "no [[faults]]"
            raise UserError(f"{where} expect[{e.index}] ({e.kind}) fault = {k}: the scenario has {have}")
    nm = head.get("name", name)
    if not isinstance(nm, str) or not nm.strip():
        raise UserError(f"{where} [scenario] name: expected a non-empty string")
    if why := name_problem(nm):      # it becomes the log's file name under --out
        raise UserError(f"{where} [scenario] name: {why}")
    return Scenario(nm, str(head.get("description", "")), path, cfg, exps)


def load_scenario(path: str | Path) -> Scenario:
    p = Path(path)
    d = read_toml(p, "scenario file", "scenario")
    return scenario_from_dict(d, p.stem, p)


def collect(paths: list[str]) -> list[Scenario]:
    """Scenarios of files and folders (*.toml, sorted); the shipped suite if none given."""
    files: list[Path] = []
    for a in paths or [str(SUITE)]:
        p = Path(a)
        if p.is_dir():
            found = sorted(p.glob("*.toml"))
            if not found:
                raise UserError(f"{p}: no scenario (*.toml) in this folder")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise UserError(f"scenario file or folder not found: {p}")
    out = [load_scenario(f) for f in files]
    seen: dict[str, Path] = {}
    for s in out:
        if s.name in seen:
            raise UserError(f"scenario name {s.name!r} used by {seen[s.name]} and {s.path}")
        seen[s.name] = s.path
    return out


# ---------------------------------------------------------------------------- running

def run_scenario(sc: Scenario, out_dir: str | Path = "logs/tests", echo=None) -> ScenarioResult:
    """The scenario's session (a bus of its own on the virtual bus), then its verdicts."""
    cfg = sc.config
    bus = cfg.wire.bus
    if bus.split(":")[0].split(",")[0].strip().lower() == "virtual":
        bus = f"virtual:hil-test-{os.getpid()}-{next(_bus_counter)}"
    cfg = cfg.with_overrides(output={"dir": str(out_dir), "name": sc.name}, wire={"bus": bus})
    lines: list[str] = []

    def out(*args):
        text = " ".join(str(a) for a in args)
        lines.append(text)
        if echo:
            echo(text)

    t0, started = time.perf_counter(), time.time()
    path = Path(out_dir) / f"{sc.name}.mcap"
    stop = 0
    try:
        res = Session(cfg, out=out, overwrite=True).run()
        session = "interrupted" if res.interrupted else f"finished: {res.reason}"
        path = res.path
        stop = res.stop_signal
    except UserError as exc:                 # an abort is an outcome, judged like any other
        session = str(exc)
    except Exception as exc:  # noqa: BLE001 - the suite goes on; every verdict is an ERROR
        session = f"error: {type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t0
    result = ScenarioResult(sc, path if path.is_file() else None, wall, session, lines, stop_signal=stop,
                            started=started)
    if stop:      # told to stop: not judged (its log is complete as far as it went)
        result.verdicts = [Verdict(e, ERROR, f"interrupted ({signal.Signals(stop).name})") for e in sc.expect]
    elif result.log is None:
        result.verdicts = [Verdict(e, ERROR, f"no log: {session}") for e in sc.expect]
    else:
        result.verdicts = judge(open_log(result.log), sc.expect)
    return result


def judge_log(log_path: str | Path, sc: Scenario) -> ScenarioResult:
    t0, started = time.perf_counter(), time.time()
    log = open_log(log_path)
    verdicts = judge(log, sc.expect)
    ab = next((text for _, m in log.topic("/session/event") if m["kind"] == "aborted"
               for text in (m["text"],)), None)
    return ScenarioResult(sc, Path(log_path), time.perf_counter() - t0,
                          f"aborted: {ab}" if ab else "judged", [], verdicts, started=started)


# ---------------------------------------------------------------------------- reports

def table(results: list[ScenarioResult], wall: float) -> str:
    rows = [(r.scenario.name, v.expectation.label, v.verdict, v.detail) for r in results for v in r.verdicts]
    w0 = max([8] + [len(a) for a, *_ in rows])
    w1 = max([11] + [len(b) for _, b, *_ in rows])      # whole names: a cut one is ambiguous
    lines = [f"{'scenario':<{w0}}  {'expectation':<{w1}}  verdict  detail"]
    for a, b, c, d in rows:
        lines.append(f"{a:<{w0}}  {b:<{w1}}  {c:<7}  {d}")
    n = len(rows)
    fails = sum(1 for r in rows if r[2] == FAIL)
    errs = sum(1 for r in rows if r[2] == ERROR)
    lines.append(f"{len(results)} scenarios, {n} expectations: {n - fails - errs} passed, {fails} failed, "
                 f"{errs} errors in {wall:.1f} s")
    return "\n".join(lines)


def junit(results: list[ScenarioResult], wall: float) -> ET.ElementTree:
    """JUnit XML in the dialect Jenkins (its junit-10.xsd), GitLab and pytest's junitxml
    write: testsuites / testsuite (a scenario: its session's wall time and start, ISO 8601
    local time) / testcase (an expectation: the time to judge it from the log) / failure |
    error, the session's output in system-out."""
    n = sum(len(r.verdicts) for r in results)
    fails = sum(v.verdict == FAIL for r in results for v in r.verdicts)
    errs = sum(v.verdict == ERROR for r in results for v in r.verdicts)
    root = ET.Element("testsuites", name="hil test", tests=str(n), failures=str(fails),
                      errors=str(errs), time=f"{wall:.3f}")
    host = socket.gethostname()
    for r in results:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(r.started or time.time()))
        vs = r.verdicts
        suite = ET.SubElement(root, "testsuite", name=r.scenario.name, tests=str(len(vs)),
                              failures=str(sum(v.verdict == FAIL for v in vs)),
                              errors=str(sum(v.verdict == ERROR for v in vs)), skipped="0",
                              time=f"{r.wall_s:.3f}", timestamp=stamp, hostname=host)
        props = ET.SubElement(suite, "properties")
        for k, val in (("file", r.scenario.path), ("log", r.log), ("session", r.session),
                       ("description", r.scenario.description)):
            ET.SubElement(props, "property", name=k, value=str(val or ""))
        for v in vs:
            case = ET.SubElement(suite, "testcase", classname=f"hil.scenarios.{r.scenario.name}",
                                 name=v.expectation.label, time=f"{v.judge_s:.6f}")
            if v.verdict == FAIL:
                ET.SubElement(case, "failure", message=v.detail, type="ExpectationFailed").text = v.detail
            elif v.verdict == ERROR:
                ET.SubElement(case, "error", message=v.detail, type="CannotJudge").text = v.detail
        ET.SubElement(suite, "system-out").text = "\n".join(r.output + [f"session: {r.session}"])
    ET.indent(root)
    return ET.ElementTree(root)


def as_json(results: list[ScenarioResult], wall: float) -> dict:
    rows = [v.verdict for r in results for v in r.verdicts]
    return {"wall_s": wall, "passed": rows.count(PASS), "failed": rows.count(FAIL), "errors": rows.count(ERROR),
            "scenarios": [{"name": r.scenario.name, "file": str(r.scenario.path or ""),
                           "description": r.scenario.description, "log": str(r.log or ""),
                           "wall_s": r.wall_s, "session": r.session,
                           "faults": [f.compact() for f in r.scenario.config.faults],
                           "verdicts": [v.as_dict() for v in r.verdicts]} for r in results]}


# ---------------------------------------------------------------------------- the command

def register(sub) -> None:
    p = sub.add_parser("test", help="run fault scenarios and judge them: console table, JUnit, JSON",
                       description="Each scenario (TOML: a session configuration, [[faults]], [[expect]]) "
                                   "runs as a logged session; its expectations are judged from the log. "
                                   "No argument: the shipped suite (harness/scenarios). Exit status 1 if "
                                   "an expectation fails. See docs/testing.md.")
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO.toml|DIR", help="scenario files or folders")
    p.add_argument("-k", dest="select", metavar="TEXT", help="only scenarios whose name contains TEXT")
    p.add_argument("--out", default="logs/tests", metavar="DIR", help="folder for the logs (default logs/tests)")
    p.add_argument("--junit", metavar="FILE", help="write a JUnit XML report")
    p.add_argument("--json", metavar="FILE", help="write the verdicts as JSON (- for stdout)")
    p.add_argument("--judge", metavar="LOG", help="judge this log with the (one) scenario instead of running it")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override one field in every scenario, e.g. --set plant.device=fmu (repeatable)")
    p.add_argument("--list", action="store_true", help="list the scenarios and their faults, run nothing")
    p.add_argument("-v", "--verbose", action="store_true", help="show each session's output")
    p.add_argument("--overwrite", action="store_true",
                   help="replace logs in --out that this run did not write (an earlier run's)")
    p.set_defaults(func=cmd_test)


def check_log_names(scenarios: list[Scenario], out_dir: str | Path, overwrite: bool) -> None:
    """Before anything runs: a log already in `out_dir` (an earlier run's, or anything else
    of that name) is replaced only when told. (Two scenarios of one name: `collect`.)"""
    if not overwrite:
        old = [s.name for s in scenarios if (Path(out_dir) / f"{s.name}.mcap").exists()]
        if old:
            more = f" (and {len(old) - 1} more)" if len(old) > 1 else ""
            raise UserError(f"--out {out_dir}: {old[0]}.mcap{more} exists from an earlier run; "
                            "use --overwrite to replace, or another --out")


def cmd_test(args) -> int:
    prepare_outputs(args.junit, args.json)
    scenarios = collect(args.scenarios)
    sets = parse_sets(args.set)
    if sets:
        if "output" in sets:
            raise UserError("--set output.*: set by the runner (hil test --out)")
        scenarios = [dataclasses.replace(s, config=s.config.with_overrides(**sets)) for s in scenarios]
    if args.select:
        scenarios = [s for s in scenarios if args.select in s.name]
        if not scenarios:
            raise UserError(f"-k {args.select!r}: no scenario name contains it")
    if args.list:
        for s in scenarios:
            print(f"{s.name}: {s.description}")
            for f in s.config.faults:
                print(f"    fault  {f.compact()}")
            for e in s.expect:
                print(f"    expect {e.label}")
        return 0
    with report_stream(args.json) as stdout:
        t0 = time.perf_counter()
        results = []
        if args.judge:
            if len(scenarios) != 1:
                raise UserError(f"--judge {args.judge}: give exactly one scenario, got {len(scenarios)}")
            results.append(judge_log(args.judge, scenarios[0]))
            stop = 0
        else:
            check_log_names(scenarios, args.out, args.overwrite)
            stop = _run_all(scenarios, args, results)

        wall = time.perf_counter() - t0
        print(table(results, wall))
        if args.junit:
            junit(results, wall).write(output_file(args.junit), encoding="utf-8", xml_declaration=True)
            print(f"wrote {args.junit}")
        if args.json:
            write_json(args.json, as_json(results, wall), stdout)
    if not args.judge and stop:
        print(f"hil test: stopped by {signal.Signals(stop).name} after {len(results)} of "
              f"{len(scenarios)} scenarios", file=sys.stderr, flush=True)
        return 128 + stop
    return 0 if all(r.ok for r in results) else 1


class _Stop(BaseException):
    """SIGTERM outside a session (which handles its own): not an error of the scenario."""


def _run_all(scenarios: list[Scenario], args, results: list[ScenarioResult]) -> int:
    """Run the scenarios into `results` until done or told to stop (SIGINT, SIGTERM: the
    one running stops safely, is marked interrupted, and no other starts); the signal."""
    def on_term(signum, frame):
        raise _Stop

    old = signal.signal(signal.SIGTERM, on_term) if threading_main() else None
    try:
        for s in scenarios:
            print(f"{s.name} ...", flush=True)
            try:
                r = run_scenario(s, args.out, echo=print if args.verbose else None)
            except (KeyboardInterrupt, _Stop) as exc:   # before its session had a log
                sig = signal.SIGTERM if isinstance(exc, (Terminated, _Stop)) else signal.SIGINT
                log = Path(args.out) / f"{s.name}.mcap"
                results.append(ScenarioResult(s, log if log.is_file() else None, 0.0, "interrupted",
                                              stop_signal=sig, verdicts=[
                                                  Verdict(e, ERROR, f"interrupted ({sig.name})") for e in s.expect]))
                return sig
            bad = sum(not v.ok for v in r.verdicts)
            print(f"{s.name}: {'ok' if not bad else f'{bad} of {len(r.verdicts)} expectations failed'} "
                  f"({r.wall_s:.1f} s; {r.session})", flush=True)
            results.append(r)
            if r.stop_signal:
                return r.stop_signal
        return 0
    except KeyboardInterrupt as exc:      # between scenarios
        return signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT
    except _Stop:
        return signal.SIGTERM
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
