"""`hil bench session`: the speed of a whole logged session, measured in one run.

One default session (virtual bus, lockstep, the built-in task, or --config/--set) writes
its log to a temporary folder; then `hil analyze` reads it in a child process. Reported:

    sim s per wall s     simulated seconds (trials x T) per second of the session's wall time;
                         also per trial loop alone (T / the trial's wall time)
    trial wall           p50/max of one trial over the wire (reset, enable, N steps, disable)
    sweep                p50 of the offline step between trials (HIL-OC's sweep)
    encoding per trial   p50/max of the log writer's encoding and writing of one trial
    policy in session    p50/p99 of the policy call alone, every step of the trials after the
                         first (HIL-OC's QP), against the same calls out of the session: the
                         last trial's policy rebuilt from the log (as `hil replay` does) and
                         called on the states that trial measured, timed in this run; and
                         again with 1 MiB of memory written between two calls (cold caches)
    compute in session   p50/p99 of answer complete -> setpoints ready (judge, estimate, policy)
    a step, split        per lockstep step of the trials' loops: the burst send (setpoints and
                         SYNC onto the virtual bus; in the sender's thread the stand-in takes
                         them, steps and puts its answer on the bus) and the rest, the
                         controller's side (receive and judge the answer, estimate, policy,
                         encode, bookkeeping, the receive tap); the rest against FMPy's whole
                         step bounds the loop's ratio to FMPy were the stand-in and bus free
    log per trial        file size / trials
    analyze              wall time and peak memory (max RSS) of `hil analyze LOG`

and, measured in the same run on the same machine (named in the report), the anchors a user
would pick instead and the ratios to them, which compare across machines where absolute
times do not (they moved 2x between two machines of this kind):

    FMPy                 simulate_fmu of the same FMU, T at dt, every step's outputs kept:
                         sim s per wall s (best of 3); session / FMPy and one trial / FMPy
    daqp                 daqp.solve of a random 3-variable box QP (the policy's size), p50;
                         the policy in session / daqp
    sweep / trial        the sweep's p50 against the trial's duration T

No assertions: these machines are shared and noisy; ratios measured in one run hold best.
"""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness.config import load_config
from harness.log.analyze import open_log
from harness.replay import rebuild
from harness.session import Session
from plants.errors import UserError


def _pcts(a) -> dict:
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    if not len(a):
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def analyze_child(log: Path) -> dict:
    """`hil analyze LOG` in a child process: its wall time and peak RSS."""
    code = "import sys; from harness.cli import main; sys.exit(main(sys.argv[1:]))"
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code, "analyze", str(log)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    err = proc.stderr.read().decode(errors="replace").strip()
    proc.stderr.close()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f"hil analyze {log} failed ({proc.returncode}): {err}")
    return {"s": wall, "peak_mb": usage.ru_maxrss / 1024}   # ru_maxrss: KiB on Linux


def policy_alone(config, log, k: int, rounds: int = 3, evict_kb: int = 0) -> dict:
    """The session's own policy of trial k out of the session: the method rebuilt from the
    log (as `hil replay` does), its policy called on the states trial k measured; with
    `evict_kb`, that much memory written between two calls (what a step's other work does
    to the caches in a session), outside the timed call."""

    method, _ = rebuild(config, log, k)
    policy = method.next_policy()
    X = next(t for t in log.trials() if t["trial"] == k)["steps"]["x"]
    clock = time.perf_counter_ns
    junk = np.zeros(evict_kb * 128) if evict_kb else None    # 128 float64 per KiB
    times = []
    for _ in range(rounds):
        for j in range(len(X) - 1):
            x = X[j]
            if junk is not None:
                junk[::8] += 1.0          # one write per 64-byte cache line
            t0 = clock()
            policy(j, x)
            times.append(clock() - t0)
    return _pcts(np.asarray(times, float) / 1e3)


def machine() -> str:
    """The machine the figures were measured on: host, CPU model, cores, Python."""
    import platform
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()}: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def fmpy_anchor(fmu: str, T: float, dt: float, rounds: int = 3) -> float:
    """Sim s per wall s of FMPy's own loop over the same FMU (best of `rounds`)."""
    import fmpy
    best = float("inf")
    for _ in range(rounds):
        t = time.perf_counter()
        fmpy.simulate_fmu(fmu, stop_time=T, step_size=dt, output_interval=dt)
        best = min(best, time.perf_counter() - t)
    return T / best


def daqp_anchor(n: int = 3, calls: int = 3000, seed: int = 0) -> float:
    """p50 [us] of a bare daqp.solve of a random n-variable box QP, through its Python API."""
    import daqp
    rng = np.random.default_rng(seed)
    times = []
    A = np.zeros((0, n))
    up, lo = np.full(n, 0.2), np.full(n, -0.2)
    sense = np.zeros(n, dtype=np.int32)
    for _ in range(calls):
        M = rng.standard_normal((n, n))
        H, f = M @ M.T + np.eye(n), rng.standard_normal(n)
        t0 = time.perf_counter_ns()
        daqp.solve(H, f, A, up, lo, sense)
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times)) / 1e3


@contextlib.contextmanager
def step_split(acc: dict):
    """Time the controller's burst sends and its trial loops (instrumentation of our own
    ports' send_many and run_loop for this run; a send nested in a send, the stand-in's
    answer in the sender's thread, counts in the outer one)."""
    from can_bridge.master import controller_node
    from can_bridge.wire import ports

    classes = [c for c in vars(ports).values()
               if isinstance(c, type) and issubclass(c, ports.Port) and "send_many" in vars(c)]
    originals = {c: c.send_many for c in classes}
    run_loop = controller_node.run_loop
    clock = time.perf_counter
    depth = [0]

    def timed(send_many):
        def timed_send(self, frames):
            if depth[0]:
                return send_many(self, frames)
            depth[0] = 1
            t = clock()
            try:
                return send_many(self, frames)
            finally:
                acc["send_s"] += clock() - t
                depth[0] = 0
        return timed_send

    def timed_loop(node, policy, n, *args, **kwargs):
        t, s0 = clock(), acc["send_s"]
        try:
            return run_loop(node, policy, n, *args, **kwargs)
        finally:
            if n >= 100:          # a trial's loop, not the homing or a probe
                acc["loops"].append((clock() - t, acc["send_s"] - s0, n))

    for c, f in originals.items():
        c.send_many = timed(f)
    controller_node.run_loop = timed_loop
    try:
        yield acc
    finally:
        for c, f in originals.items():
            c.send_many = f
        controller_node.run_loop = run_loop


def run(config, out_dir: Path, keep: bool = False) -> dict:
    t = time.perf_counter()
    aborted = ""
    path = out_dir / "bench-session.mcap"
    acc: dict = {"send_s": 0.0, "loops": []}
    try:
        with step_split(acc):
            result = Session(config, path, out=lambda *a: None, overwrite=True).run()
    except UserError as exc:      # an aborted session: its figures up to the abort
        aborted = str(exc)
        result = None
    wall = time.perf_counter() - t
    loops = acc["loops"][1:] or acc["loops"]      # the first trial warms up
    steps = sum(n for *_, n in loops) or 1
    send_us = sum(s for _, s, _ in loops) / steps * 1e6
    step_us = sum(w for w, _, _ in loops) / steps * 1e6
    log = open_log(path)
    trials = [t for t in log.trials() if t["summary"]]
    T = config.task.T
    walls = [t["summary"]["wall_s"] for t in trials]
    policy, compute = [], []
    for t in trials[1:] or trials:
        st = t["steps"][~t["steps"]["final"].astype(bool)]
        policy.append(st["policy_us"])
        compute.append(st["compute_us"])
    size = path.stat().st_size
    an = analyze_child(path)
    replayable = len(trials) > 1 and not trials[-1]["summary"]["aborted"]
    alone = policy_alone(config, log, trials[-1]["trial"]) if replayable else _pcts([])
    # the same with 1 MiB written between calls: more than this machine's L2 per core
    cold = policy_alone(config, log, trials[-1]["trial"], evict_kb=1024) if replayable else _pcts([])
    pol = _pcts(np.concatenate(policy)) if policy else _pcts([])
    misses = [int(t["summary"].get("misses", 0)) for t in trials]
    from fmus.build import ensure_fmu
    fmpy_rate = fmpy_anchor(str(config.plant.fmu or ensure_fmu()), T, config.task.dt)
    daqp_us = daqp_anchor()
    loop = T / float(np.median(walls)) if walls else float("nan")
    sweep = _pcts([t["summary"]["sweep_ms"] for t in trials[1:]])
    return {
        "machine": machine(),
        "fmpy_sim_s_per_wall_s": fmpy_rate, "daqp_solve_us": daqp_us,
        "step_us": {"all": step_us, "burst_send": send_us, "controller": step_us - send_us,
                    "fmpy": config.task.dt / fmpy_rate * 1e6},
        "ratios": {"session_vs_fmpy": len(trials) * T / wall / fmpy_rate, "loop_vs_fmpy": loop / fmpy_rate,
                   "loop_bound_vs_fmpy": config.task.dt / fmpy_rate * 1e6 / (step_us - send_us),
                   "policy_vs_daqp": pol["p50"] / daqp_us, "sweep_pct_of_trial": sweep["p50"] / (T * 1e3) * 100},
        "trials": len(trials), "T_s": T, "session_wall_s": wall,
        "timing": str(config.wire.effective_timing), "bus": config.wire.bus,
        "aborted": aborted, "misses_per_trial": misses,
        "miss_pct": 100.0 * sum(misses) / max(1, len(trials) * config.make_problem().N),
        "sim_s_per_wall_s": len(trials) * T / wall,
        "loop_sim_s_per_wall_s": loop,
        "trial_wall_s": _pcts(walls),
        "sweep_ms": sweep,
        "encode_per_trial_s": _pcts(result.encode_s),
        "policy_in_session_us": pol, "policy_alone_us": alone,
        "policy_ratio": pol["p50"] / alone["p50"] if alone["p50"] else float("nan"),
        "policy_alone_cold_us": cold,
        "compute_in_session_us": _pcts(np.concatenate(compute)) if compute else _pcts([]),
        "log_mb_per_trial": size / 1e6 / max(len(trials), 1), "log_mb": size / 1e6,
        "analyze_s": an["s"], "analyze_peak_mb": an["peak_mb"],
        "best_cost": result.best_cost if result is not None else float("nan"),
        "log": str(path) if keep else None,
    }


def print_table(r: dict) -> None:
    q = r["ratios"]
    def p(d, unit, scale=1.0, fmt=".1f"):
        return f"p50 {d['p50'] * scale:{fmt}} {unit}, p99 {d['p99'] * scale:{fmt}}, max {d['max'] * scale:{fmt}}"
    rows = [
        ("trials x T", f"{r['trials']} x {r['T_s']:g} s in {r['session_wall_s']:.2f} s of wall time "
                       f"({r['bus']}, {r['timing']})"),
        ("deadline misses", f"{r['miss_pct']:.3f} % of the steps; per trial {r['misses_per_trial']}"
                            + (f"; ABORTED: {r['aborted']}" if r["aborted"] else "")),
        ("sim s per wall s", f"{r['sim_s_per_wall_s']:.2f} (session), {r['loop_sim_s_per_wall_s']:.2f} (one trial's loop)"),
        ("trial wall", p(r["trial_wall_s"], "s", fmt=".3f")),
        ("sweep", p(r["sweep_ms"], "ms")),
        ("encoding per trial", p(r["encode_per_trial_s"], "s", fmt=".3f")),
        ("policy in session", p(r["policy_in_session_us"], "us")),
        ("policy alone", p(r["policy_alone_us"], "us") + f"  (in session / alone: {r['policy_ratio']:.2f})"),
        ("policy, cold caches", p(r["policy_alone_cold_us"], "us") + "  (alone, 1 MiB of memory written "
                              "between two calls: the caches as a step's other work leaves them)"),
        ("compute in session", p(r["compute_in_session_us"], "us")),
        ("a step, split", f"{r['step_us']['all']:.1f} us: burst send (the stand-in and the bus) "
                          f"{r['step_us']['burst_send']:.1f} us, the controller's side {r['step_us']['controller']:.1f} us; "
                          f"FMPy's whole step {r['step_us']['fmpy']:.1f} us"),
        ("log per trial", f"{r['log_mb_per_trial']:.2f} MB ({r['log_mb']:.1f} MB in all)"),
        ("analyze", f"{r['analyze_s']:.2f} s, peak {r['analyze_peak_mb']:.0f} MB"),
        ("machine", r["machine"]),
        ("anchors", f"FMPy simulate_fmu {r['fmpy_sim_s_per_wall_s']:.1f} sim s per wall s; "
                    f"daqp.solve (3 variables) p50 {r['daqp_solve_us']:.1f} us"),
        ("ratios", f"session / FMPy {q['session_vs_fmpy']:.3f}, one trial's loop / FMPy {q['loop_vs_fmpy']:.3f}, "
                   f"policy / daqp {q['policy_vs_daqp']:.2f}, sweep {q['sweep_pct_of_trial']:.1f} % of a trial; "
                   f"a loop with a free stand-in and bus / FMPy at most {q['loop_bound_vs_fmpy']:.2f}"),
    ]
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


def register(bsub) -> None:
    b = bsub.add_parser("session", help="speed of a whole logged session: sim s per wall s, encoding, "
                                          "policy in session, log size, analyze time and memory",
                        description="One session (default: the built-in task, 30 trials, virtual bus, "
                                    "lockstep) and `hil analyze` of its log, measured in one run.")
    b.add_argument("--config", metavar="FILE", help="TOML configuration (default: the built-in one)")
    b.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override one field")
    b.add_argument("--trials", type=int, default=None, help="trial budget (default: the configuration's)")
    b.add_argument("--keep", metavar="DIR", default=None, help="keep the log in DIR (default: a temporary folder)")
    b.add_argument("--json", default=None, metavar="FILE", help="write the figures as JSON (- for stdout)")
    b.set_defaults(func=_cmd)


def _cmd(args) -> int:
    cfg = load_config(args)      # --config, --set, --trials
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)
        r = run(cfg, Path(args.keep), keep=True)
    else:
        with tempfile.TemporaryDirectory(prefix="hil-bench-session-") as d:
            r = run(cfg, Path(d))
    if args.json == "-":
        print(json.dumps(r, indent=2))
        return 0
    print_table(r)
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))
    return 0
