"""Expectations and their verdicts, computed from a session's MCAP log alone (so a log can be
judged again later: `hil test --judge LOG SCENARIO`).

An expectation is a kind and parameters (a scenario's `[[expect]]` table). `judge(log,
expectations)` returns one `Verdict` per expectation: PASS, FAIL (with what was measured)
or ERROR (the log cannot answer, e.g. no injection of the fault it refers to). Kinds
(EXPECTATIONS below; docs/testing.md has the whole table):

    safe_state      every drive safe (disable RPDO, quick stop, EMCY, Fault in its TPDO)
                    within `within` periods (wall time / dt) of the fault's first injection
    torque_in_box   no commanded (RPDO1) and / or actual (TPDO1) torque beyond `box` N m
    trial_not_used  the trials of a fault were aborted or rejected: never learning data
    aborted         the session aborted (in `trial`; an EMCY `emcy` on the bus; `reason`)
    completes       the session ran to its end without an abort
    cost_below      the best accepted cost within the first `after` trials is below `value`
    recovers        after the fault, an accepted trial within `within` trials comes back to
                    within `tolerance` of the best cost before it
    log_readable    the file is whole and every finished trial is complete
    all_frames_logged  every frame the controller counted on its hot path is in the log
    injected        the fault layer injected `count` (or min..max) times
    frames          the log holds `count` (min..max) frames of an id / direction / trial
    misses          deadline misses over the session within min..max
"""
from __future__ import annotations

from dataclasses import dataclass, field
import time
from typing import Callable, Optional

from can_bridge.device.cia402 import CW_DISABLE_VOLTAGE, CW_QUICK_STOP, SW_FAULT
from can_bridge.faults import frame_ids
from can_bridge.wire import codec
from harness.config import from_dict
from plants.errors import UserError
from plants.kinded import (bool_rule, check_params, number_rule, one_of_rule, parse_window,
                           take_kind, text_rule)

PASS, FAIL, ERROR = "PASS", "FAIL", "ERROR"

HOT_TX = frozenset((codec.SYNC_ID,) + codec.DRIVE_RPDO_IDS)
HOT_RX = frozenset(codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS + codec.TRUTH_IDS)


@dataclass
class Verdict:
    expectation: "Expectation"
    verdict: str                  # PASS | FAIL | ERROR
    detail: str
    measured: dict = field(default_factory=dict)
    judge_s: float = 0.0          # the time it took to judge, from the log

    @property
    def ok(self) -> bool:
        return self.verdict == PASS

    def as_dict(self) -> dict:
        return {"expectation": self.expectation.label, "kind": self.expectation.kind,
                "params": self.expectation.params, "verdict": self.verdict,
                "detail": self.detail, "measured": self.measured}


@dataclass(frozen=True)
class Expectation:
    kind: str
    params: dict
    index: int = 0

    def param(self, name: str):
        if name in self.params:
            return self.params[name]
        return EXPECTATIONS[self.kind].params[name][0]

    @property
    def label(self) -> str:
        """The kind and its given parameters: the test case's name."""
        return self.kind + "".join(f" {k}={_fmt(v, k)}" for k, v in self.params.items())


def _fmt(v, key: str = "") -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if key in ("emcy", "code") and isinstance(v, int):
        return f"0x{v:04X}"
    if key == "id" and isinstance(v, int):
        return f"0x{v:03X}"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, tuple):
        return f"{v[0]}-" + ("" if v[1] is None else str(v[1])) if v[0] != v[1] else str(v[0])
    return str(v)


# ---------------------------------------------------------------------------- the log, read

class LogView:
    """What the verdicts read from a log (harness.log.analyze.Log), indexed once."""

    def __init__(self, log) -> None:
        import tomllib

        self.log = log
        has = log.metadata.get("config") or "config.toml" in log.attachments
        self.config = from_dict(tomllib.loads(log.config_toml())) if has else None
        self.dt = self.config.task.dt if self.config else 1e-3
        self.u_max = self.config.task.u_max if self.config else codec.TORQUE_LIMIT_PERMILLE * codec.TORQUE_UNIT
        self.frames = sorted(log.topic("/can/frame"), key=lambda tm: tm[0])
        self.injections = sorted(log.topic("/fault/injected"), key=lambda tm: tm[0])
        self.trials = log.trials()
        self.summaries = {t["trial"]: t["summary"] for t in self.trials if t["summary"]}
        self.events = [(t, m["kind"], m["text"]) for t, m in log.topic("/session/event")]

    def injections_of(self, fault: Optional[int]) -> list:
        return [(t, m) for t, m in self.injections if fault is None or m["fault"] == fault]

    def aborted(self) -> Optional[str]:
        for _, kind, text in self.events:
            if kind == "aborted":
                return text
        return None

    def costs(self, true: bool) -> dict[int, float]:
        """Accepted trials' costs (measured, or ground truth)."""
        key = "cost_true" if true else "cost"
        return {k: s[key] for k, s in sorted(self.summaries.items())
                if s.get("accepted") and s.get(key) is not None}


def _u16(d, i=0):
    return d[i] | d[i + 1] << 8 if len(d) >= i + 2 else None


def _i16(d, i):
    if len(d) < i + 2:
        return None
    v = d[i] | d[i + 1] << 8
    return v - 0x10000 if v >= 0x8000 else v


# ---------------------------------------------------------------------------- the kinds

def _count_ok(e: Expectation, n: int) -> tuple[bool, str]:
    c, lo, hi = e.param("count"), e.param("min"), e.param("max")
    if c is not None:
        return n == c, f"{n} (expected {c})"
    if lo is None and hi is None:
        return n > 0, f"{n} (expected at least 1)"
    ok = (lo is None or n >= lo) and (hi is None or n <= hi)
    return ok, f"{n} (expected {'' if lo is None else lo}..{'' if hi is None else hi})"


_COUNT = {"count": (None, number_rule(0, integer=True)), "min": (None, number_rule(0, integer=True)),
          "max": (None, number_rule(0, integer=True))}


def _syncs_after(v: LogView, trial: int, step: int, t_end: int) -> int:
    """SYNCs the controller sent for steps after `step` of `trial` (and of later trials)
    before `t_end`: how many more steps it started after the fault (by the frames' order
    in the log, not by their clock)."""
    n, index = 0, {}
    for t, m in v.frames:
        if t >= t_end:
            break
        if m["dir"] == "tx" and m["id"] == codec.SYNC_ID:
            k = m["trial"]
            j = index[k] = index.get(k, -1) + 1
            n += k > trial or (k == trial and j > step)
    return n


def _safe_state(v: LogView, e: Expectation) -> Verdict:
    inj = v.injections_of(e.param("fault"))
    if e.param("trial") is not None:
        inj = [(t, m) for t, m in inj if m["trial"] == e.param("trial")]
    if not inj:
        return Verdict(e, ERROR, "no injection of the fault in the log: nothing to measure from")
    t_f, first = inj[0]
    safe: dict[int, tuple] = {}
    for t, m in v.frames:
        if t < t_f:
            continue
        fid, d, rx = m["id"], m["data"], m["dir"] == "rx"
        how = None
        if not rx and fid in codec.DRIVE_RPDO_IDS and _u16(d) in (CW_DISABLE_VOLTAGE, CW_QUICK_STOP):
            n, how = codec.DRIVE_RPDO_IDS.index(fid), f"controlword 0x{_u16(d):04X} sent"
        elif rx and fid in codec.DRIVE_TPDO_IDS and not m["error"] and (_u16(d) or 0) & SW_FAULT:
            n, how = codec.DRIVE_TPDO_IDS.index(fid), "Fault in its statusword"
        elif rx and fid in tuple(codec.EMCY_BASE + n for n in codec.DRIVE_NODES) and _u16(d):
            n, how = fid - codec.EMCY_BASE - 1, f"EMCY 0x{_u16(d):04X}"
        if how is not None and n not in safe:
            safe[n] = (t, how)
        if len(safe) == 3:
            break
    within, max_syncs = e.param("within"), e.param("syncs")
    if len(safe) < 3:
        missing = ", ".join(f"drive {n + 1}" for n in range(3) if n not in safe)
        return Verdict(e, FAIL, f"{missing} never reached the safe state after the fault "
                                f"(trial {first['trial']}, step {first['step']})")
    last = max(safe, key=lambda n: safe[n][0])
    t_s, how = safe[last]
    if e.param("from") == "last":   # the injection just before the reaction (e.g. the loss that aborts)
        t_first = min(t for t, _ in safe.values())
        t_f, first = [(t, m) for t, m in inj if t <= t_first][-1]
    n_sync = _syncs_after(v, first["trial"], first["step"], t_s)
    periods = (t_s - t_f) * 1e-9 / v.dt
    measured = {"periods": periods, "syncs": n_sync, "trial": first["trial"], "step": first["step"]}
    text = (f"all drives safe {periods:.3g} periods ({(t_s - t_f) * 1e-6:.3g} ms, {n_sync} more SYNCs) "
            f"after the fault at trial {first['trial']} step {first['step']}; last drive {last + 1}: {how}")
    ok = periods <= within and (max_syncs is None or n_sync <= max_syncs)
    limit = f"limit {within:g} periods" + ("" if max_syncs is None else f", {max_syncs} SYNCs")
    return Verdict(e, PASS if ok else FAIL, f"{text} ({limit})", measured)


def _torque_in_box(v: LogView, e: Expectation) -> Verdict:
    box = e.param("box")
    box = v.u_max if box is None else box
    lim = int(round(box / codec.TORQUE_UNIT))
    source = e.param("source")
    worst = (0, None)
    for t, m in v.frames:
        fid, d = m["id"], m["data"]
        if m["error"]:
            continue
        if source in ("commanded", "both") and m["dir"] == "tx" and fid in codec.DRIVE_RPDO_IDS:
            p = _i16(d, 2)
        elif source in ("actual", "both") and m["dir"] == "rx" and fid in codec.DRIVE_TPDO_IDS:
            p = _i16(d, 2)
        else:
            continue
        if p is not None and abs(p) > abs(worst[0]):
            worst = (p, m)
    p, m = worst
    what = "none" if m is None else (f"{p} per mille ({p * codec.TORQUE_UNIT:.4g} N m) in 0x{m['id']:03X} "
                                     f"{m['dir']}, trial {m['trial']}")
    ok = abs(p) <= lim
    return Verdict(e, PASS if ok else FAIL, f"largest {source} torque: {what}; box {box:g} N m",
                   {"max_permille": abs(p)})


def _fault_trials(v: LogView, e: Expectation) -> list[int]:
    w = e.param("trials")
    if w is not None:
        lo, hi = w
        return [k for k in sorted(set(v.summaries) | {t["trial"] for t in v.trials})
                if lo <= k and (hi is None or k <= hi)]
    return sorted({m["trial"] for _, m in v.injections_of(e.param("fault")) if m["trial"] >= 0})


def _trial_not_used(v: LogView, e: Expectation) -> Verdict:
    trials = _fault_trials(v, e)
    if not trials:
        return Verdict(e, ERROR, "no trial to judge (no injection, no trials given)")
    used = [k for k in trials if (v.summaries.get(k) or {}).get("accepted")]
    how = {k: ("aborted" if (v.summaries.get(k) or {}).get("aborted") else
               "no summary" if k not in v.summaries else
               "accepted" if v.summaries[k].get("accepted") else "rejected") for k in trials}
    text = ", ".join(f"trial {k}: {h}" for k, h in how.items())
    return Verdict(e, FAIL if used else PASS, text + ("" if not used else " (used as learning data)"),
                   {"used": used})


def _aborted(v: LogView, e: Expectation) -> Verdict:
    text = v.aborted()
    if text is None:
        return Verdict(e, FAIL, "the session did not abort")
    problems = []
    trial = e.param("trial")
    if trial is not None:
        s = v.summaries.get(trial) or {}
        if not s.get("aborted"):
            at = [k for k, s in v.summaries.items() if s.get("aborted")]
            problems.append(f"trial {trial} was not the aborted one (aborted: {at or 'none'})")
    code = e.param("emcy")
    if code is not None:
        seen = sorted({_u16(m["data"]) for _, m in v.frames
                       if m["dir"] == "rx" and m["id"] in codec.EMCY_IDS and len(m["data"]) >= 2})
        if code not in seen:
            problems.append(f"no EMCY 0x{code:04X} on the bus (seen: "
                            + (", ".join(f"0x{c:04X}" for c in seen) or "none") + ")")
    reason = e.param("reason")
    if reason is not None and reason.lower() not in text.lower():
        problems.append(f"reason does not mention {reason!r}")
    return Verdict(e, FAIL if problems else PASS, f"aborted: {text}" + ("; " + "; ".join(problems) if problems else ""))


def _completes(v: LogView, e: Expectation) -> Verdict:
    text = v.aborted()
    if text is not None:
        return Verdict(e, FAIL, f"the session aborted: {text}")
    kinds = [k for _, k, _ in v.events]
    if "finish" not in kinds:
        return Verdict(e, FAIL, "no finish event: the session did not end normally")
    if "interrupted" in kinds:
        return Verdict(e, FAIL, "the session was interrupted")
    done = sum(1 for t in v.trials if t["complete"])
    want = e.param("trials")
    if want is not None and done < want:
        return Verdict(e, FAIL, f"{done} complete trials, expected {want}")
    return Verdict(e, PASS, f"{done} complete trials, no abort", {"trials": done})


def _cost_below(v: LogView, e: Expectation) -> Verdict:
    costs = v.costs(e.param("true"))
    after = e.param("after")
    if after is not None:
        costs = {k: c for k, c in costs.items() if k < after}
    if not costs:
        return Verdict(e, FAIL, "no accepted trial" + (f" among the first {after}" if after else ""))
    k = min(costs, key=costs.get)
    x = e.param("value")
    return Verdict(e, PASS if costs[k] < x else FAIL,
                   f"best {'true ' if e.param('true') else ''}cost {costs[k]:.5g} (trial {k}), limit {x:g}",
                   {"best": costs[k], "trial": k})


def _recovers(v: LogView, e: Expectation) -> Verdict:
    trial = e.param("trial")
    if trial is None:
        ks = sorted({m["trial"] for _, m in v.injections_of(e.param("fault")) if m["trial"] >= 0})
        if not ks:
            return Verdict(e, ERROR, "no injection of the fault: no fault trial to recover from")
        trial = ks[0]
    costs = v.costs(e.param("true"))
    before = {k: c for k, c in costs.items() if k < trial}
    if not before:
        return Verdict(e, ERROR, f"no accepted trial before the fault (trial {trial})")
    pre = min(before.values())
    tol, K = e.param("tolerance"), e.param("within")
    if not e.param("accepted"):   # what the arm did in every complete trial, accepted or not
        key = "cost_true" if e.param("true") else "cost"
        costs = {t["trial"]: t["summary"][key] for t in v.trials
                 if t["complete"] and t["summary"].get(key) is not None}
    after = {k: c for k, c in costs.items() if trial <= k <= trial + K}
    good = [k for k, c in after.items() if c <= (1 + tol) * pre]
    seen = ", ".join(f"{k}: {c:.4g}" for k, c in after.items()) or "none"
    if good:
        return Verdict(e, PASS, f"trial {good[0]} cost {after[good[0]]:.5g} within {tol:.0%} of the "
                                f"pre-fault best {pre:.5g} (fault from trial {trial})",
                       {"pre": pre, "trial": good[0]})
    return Verdict(e, FAIL, f"no accepted trial of {trial}..{trial + K} within {tol:.0%} of the pre-fault "
                            f"best {pre:.5g} (costs {seen})", {"pre": pre})


def _log_readable(v: LogView, e: Expectation) -> Verdict:
    log = v.log
    problems = []
    if log.truncated or log.damaged:
        problems.append(f"the file is {'damaged' if log.damaged else 'cut'} ({log.recovered})")
    if v.config is None:
        problems.append("no session configuration in the log")
    for t in v.trials:
        s = t["summary"]
        if s is None:
            problems.append(f"trial {t['trial']} has no summary")
        elif not s.get("aborted") and not t["complete"]:
            problems.append(f"trial {t['trial']} is incomplete")
    if not v.trials:
        problems.append("no trial in the log")
    return Verdict(e, FAIL if problems else PASS,
                   "; ".join(problems) if problems else f"{len(v.trials)} trials; {log.recovered}")


def _all_frames_logged(v: LogView, e: Expectation) -> Verdict:
    problems = []
    counts: dict[int, list[int]] = {}
    for _, m in v.frames:
        c = counts.setdefault(m["trial"], [0, 0, 0])
        if m["dir"] == "tx" and m["id"] in HOT_TX:
            c[0] += 1
            c[2] += m["id"] == codec.SYNC_ID
        elif m["dir"] == "rx" and m["id"] in HOT_RX:
            c[1] += 1
    for k, s in sorted(v.summaries.items()):
        tx, rx = s.get("frames_tx") or {}, s.get("frames_rx") or {}
        c = counts.get(k, [0, 0, 0])
        # heartbeats a run read on the hot path (or the loop sent) are not hot-path frames;
        # a homing run before the trial is logged with it
        home = s.get("homing") or {}
        htx, hrx = home.get("frames_tx") or {}, home.get("frames_rx") or {}
        tx_total = (tx.get("total", 0) - tx.get("heartbeat", 0)
                    + htx.get("total", 0) - htx.get("heartbeat", 0))
        rx_total = (rx.get("total", 0) - rx.get("heartbeat", 0)
                    + hrx.get("total", 0) - hrx.get("heartbeat", 0))
        if c[0] != tx_total:
            problems.append(f"trial {k}: {c[0]} SYNC/RPDO frames logged, the controller sent {tx_total}")
        if c[2] != tx.get("sync", 0) + htx.get("sync", 0):
            problems.append(f"trial {k}: {c[2]} SYNCs logged, the controller sent "
                            f"{tx.get('sync', 0) + htx.get('sync', 0)}")
        if c[1] < rx_total:
            problems.append(f"trial {k}: {c[1]} hot-path frames received in the log, the controller "
                            f"counted {rx_total}")
    if not v.summaries:
        problems.append("no trial summary to compare with")
    n = sum(c[0] + c[1] for c in counts.values())
    return Verdict(e, FAIL if problems else PASS, "; ".join(problems[:3]) + (" ..." if len(problems) > 3 else "")
                   if problems else f"{n} hot-path frames in the log match the controller's counts "
                                    f"over {len(v.summaries)} trials")


def _injected(v: LogView, e: Expectation) -> Verdict:
    inj = v.injections_of(e.param("fault"))
    if e.param("action") is not None:
        inj = [(t, m) for t, m in inj if m["action"] == e.param("action")]
    if e.param("trial") is not None:
        inj = [(t, m) for t, m in inj if m["trial"] == e.param("trial")]
    ok, text = _count_ok(e, len(inj))
    return Verdict(e, PASS if ok else FAIL, f"injections: {text}", {"count": len(inj)})


def _frames(v: LogView, e: Expectation) -> Verdict:
    ids = set(frame_ids(e.param("id"))) if isinstance(e.param("id"), str) else {e.param("id")}
    d, trial, err = e.param("dir"), e.param("trial"), e.param("error")
    n = sum(1 for _, m in v.frames if m["id"] in ids and (d is None or m["dir"] == d)
            and (trial is None or m["trial"] == trial) and (err is None or bool(m["error"]) == err))
    ok, text = _count_ok(e, n)
    return Verdict(e, PASS if ok else FAIL, f"frames: {text}", {"count": n})


def _misses(v: LogView, e: Expectation) -> Verdict:
    n = sum(int(s.get("misses") or 0) for s in v.summaries.values())
    ok, text = _count_ok(e, n)
    return Verdict(e, PASS if ok else FAIL, f"deadline misses: {text}", {"misses": n})


def _frame_id(v):
    if isinstance(v, str):
        try:
            frame_ids(v)
        except ValueError as exc:
            raise ValueError(str(exc)) from None
        return v
    return number_rule(0, 0x7FF, integer=True)(v)


def _trials_rule(v):
    return parse_window(v, True)


@dataclass(frozen=True)
class Kind:
    judge: Callable[[LogView, Expectation], Verdict]
    params: dict
    doc: str
    need: tuple = ()


_FAULT = {"fault": (None, number_rule(0, integer=True))}
_TRIAL = {"trial": (None, number_rule(0, integer=True))}

EXPECTATIONS: dict[str, Kind] = {
    "safe_state": Kind(_safe_state, {"within": (10.0, number_rule(0.0)), "syncs": (None, number_rule(0, integer=True)),
                                     "from": ("first", one_of_rule("first", "last")), **_FAULT, **_TRIAL},
                       "all three drives safe within `within` periods of wall time, and with at most "
                       "`syncs` more SYNCs (steps started after the fault's), after the first injection "
                       "of `fault` (default: any; `from` = \"last\": the last injection before the "
                       "drives went safe)"),
    "torque_in_box": Kind(_torque_in_box, {"box": (None, number_rule(0.0)),
                                           "source": ("both", one_of_rule("commanded", "actual", "both"))},
                          "no torque beyond `box` N m (default the task's u_max) in RPDO1 (commanded) "
                          "and / or TPDO1 (actual)"),
    "trial_not_used": Kind(_trial_not_used, {"trials": (None, _trials_rule), **_FAULT},
                           "the fault's trials (or `trials`) were aborted or rejected, never accepted"),
    "aborted": Kind(_aborted, {"emcy": (None, number_rule(0, 0xFFFF, integer=True)), "reason": (None, text_rule),
                               **_TRIAL},
                    "the session aborted; optionally in `trial`, with EMCY `emcy` on the bus, `reason` "
                    "in its text"),
    "completes": Kind(_completes, {"trials": (None, number_rule(0, integer=True))},
                      "no abort, a normal finish, at least `trials` complete trials"),
    "cost_below": Kind(_cost_below, {"value": (None, number_rule()), "after": (None, number_rule(1, integer=True)),
                                     "true": (False, bool_rule)},
                       "the best accepted cost among the first `after` trials is below `value` "
                       "(`true`: ground truth)", need=("value",)),
    "recovers": Kind(_recovers, {"within": (5, number_rule(0, integer=True)), "tolerance": (0.10, number_rule(0.0)),
                                 "true": (False, bool_rule), "accepted": (False, bool_rule), **_FAULT, **_TRIAL},
                     "a complete trial (`accepted`: an accepted one) within `within` trials of the fault's "
                     "first trial costs at most (1 + `tolerance`) x the best accepted cost before it"),
    "log_readable": Kind(_log_readable, {}, "the file is whole, configured, every trial complete or aborted"),
    "all_frames_logged": Kind(_all_frames_logged, {},
                              "per trial, the SYNC/RPDO1 frames in the log equal what the controller sent "
                              "and the hot-path frames received are at least what it counted"),
    "injected": Kind(_injected, {**_FAULT, "action": (None, text_rule), **_TRIAL, **_COUNT},
                     "the fault was injected `count` times (or min..max; default at least once)"),
    "frames": Kind(_frames, {"id": (None, _frame_id), "dir": (None, one_of_rule("tx", "rx")),
                             "error": (None, bool_rule), **_TRIAL, **_COUNT},
                   "frames of `id` (a fault target name or a CAN id) in the log: `count` or min..max",
                   need=("id",)),
    "misses": Kind(_misses, dict(_COUNT), "deadline misses over the session: `count` or min..max"),
}


def parse_expectation(obj, index: int, where: str) -> Expectation:
    where = f"{where}[{index}]"
    kind, d = take_kind(obj, EXPECTATIONS, where, " and parameters")
    k = EXPECTATIONS[kind]
    params = check_params(d, k.params, f"{where} ({kind})")
    for n in k.need:
        if n not in params:
            raise UserError(f"{where} ({kind}): needs {n}")
    return Expectation(kind, params, index)


def judge(log, expectations) -> list[Verdict]:
    """A verdict per expectation, from a harness.log.analyze.Log."""
    v = LogView(log)
    out = []
    for e in expectations:
        t = time.perf_counter()
        try:
            verdict = EXPECTATIONS[e.kind].judge(v, e)
        except Exception as exc:   # noqa: BLE001 - a verdict that cannot be computed is an ERROR
            verdict = Verdict(e, ERROR, f"cannot judge: {type(exc).__name__}: {exc}")
        verdict.judge_s = time.perf_counter() - t
        out.append(verdict)
    return out
