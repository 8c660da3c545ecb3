"""The harness's subcommands: run, config, analyze, compare, export, bench.

Output files follow harness.outputs (a missing folder is created, `--json -` pipes).
"""
from __future__ import annotations

import sys

from can_bridge.rig import open_rig
from can_bridge.wire.settings import Sensing, TimingSetting
from controller.method import Hessian
from harness.bench import wire as wire_bench
from harness.bench import arm as arm_bench, safety as safety_bench
from harness.bench.lqr import cmd_bench_lqr, cmd_bench_timing
from harness.bench.session import register as register_session_bench
from harness.campaign import add_engine_options, register as register_campaign
from harness.config import load, load_config, parse_sets
from harness.homing import home, start_check
from harness.log.analyze import (EXPORT_FORMATS, SUMMARY_COLUMNS, damage_line, export, open_log, print_summary,
                                  summarize)
from harness.log.plots import compare, plot_session
from harness.methods import entry as method_entry
from harness.log.viewer import layout_json
from harness.outputs import file_errors, output_file, report_stream, write_json
from harness.replay import register as register_replay
from harness.session import Session
from harness.testing import register as register_testing
from plants.errors import UserError
from plants.fields import choices


def _add_run_options(p) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML configuration (default: the built-in Section VI task)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override one field, e.g. --set task.T=1.0 (repeatable)")
    p.add_argument("--method", metavar="NAME", help="controller: hiloc (default), ff, fb, rti or a method an "
                   "installed package registers (harness.methods)")
    p.add_argument("--bus", help="virtual (default), socketcan:vcan0, or any python-can INTERFACE:CHANNEL")
    p.add_argument("--timing", choices=choices(TimingSetting),
                   help="SYNC timing (default auto: lockstep with the stand-in the harness starts, "
                        "realtime with --no-plant)")
    p.add_argument("--sensing", choices=choices(Sensing), help="state from 12-bit encoders or bench truth")
    p.add_argument("--trials", type=int, help="trial budget")
    p.add_argument("--param", action="append", metavar="NAME=VALUE", help="plant (FMU) parameter override")
    p.add_argument("--no-plant", action="store_true", help="do not start a stand-in plant: real hardware answers")


def register(sub) -> None:
    run = sub.add_parser("run", help="run a session: the arm teaches itself the task, trial by trial",
                         description="Iterative HIL-OC (or a baseline) over CAN against the arm; every frame "
                                     "and decision goes to an MCAP file under logs/.")
    _add_run_options(run)
    run.add_argument("--out", help="output folder (default logs)")
    run.add_argument("--name", help="file name stem (default: date-time-method)")
    run.add_argument("--resume", metavar="LOG.mcap", help="continue the session in this log")
    run.add_argument("--overwrite", action="store_true", help="replace an existing log of the same --name")
    run.add_argument("--live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                     help="stream the session to Foxglove over WebSocket on 127.0.0.1:PORT (default 8765; 0: any)")
    run.add_argument("--fault", action="append", metavar="SPEC",
                     help="inject a fault: kind:target,key=value,... e.g. drop:rpdo1,p=0.01,trials=1- "
                          "(repeatable; kinds and keys: docs/testing.md)")
    run.set_defaults(func=_run)

    home = sub.add_parser("home", help="move the arm to x0 and check it (what precedes every trial "
                                       "on a robot)",
                          description="Home the arm alone: over the wire, in the rig's timing, "
                                      "with the [homing] settings and the [model] (a learned "
                                      "params_file included); even on a bench that could reset it.")
    _add_run_options(home)
    home.set_defaults(func=_home)

    cfg = sub.add_parser("config", help="show the effective configuration")
    csub = cfg.add_subparsers(dest="config_command", metavar="ACTION")
    cfg.set_defaults(func=lambda args: (cfg.print_help(), 2)[1])
    show = csub.add_parser("show", help="print the effective configuration as TOML")
    show.add_argument("file", nargs="?", help="TOML configuration (default: the built-in defaults)")
    show.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one field")
    show.add_argument("--explain", action="store_true",
                      help="each field with its rule, default and meaning (as TOML comments)")
    show.set_defaults(func=_config_show)

    an = sub.add_parser("analyze", help="summarise a session log (cost, timing, frames); --plot for figures")
    an.add_argument("log", help="session .mcap file")
    an.add_argument("--plot", metavar="DIR", help="write Fig. 3 style PNGs and a compute-time histogram")
    an.add_argument("--json", metavar="FILE", help="write the summary as JSON (- for stdout)")
    an.add_argument("--foxglove-layout", metavar="PATH",
                    help="write the Foxglove layout for this log (the 3D arm, cost, torques, errors, faults)")
    an.set_defaults(func=_analyze)

    cmp_ = sub.add_parser("compare", help="a cost table (and overlay plot) of several session logs")
    cmp_.add_argument("logs", nargs="+", help="session .mcap files")
    cmp_.add_argument("--plot", metavar="FILE.png", help="overlay of the end-effector paths")
    cmp_.set_defaults(func=_compare)

    ex = sub.add_parser("export", help="write a log's CAN traffic as BLF, ASC or candump .log")
    ex.add_argument("log", help="session .mcap file")
    ex.add_argument("--format", choices=EXPORT_FORMATS, required=True)
    ex.add_argument("--out", metavar="FILE", help="output file (default: the log's name with the format suffix)")
    ex.set_defaults(func=_export)

    bench = sub.add_parser("bench", help="paper reproductions and timing benchmarks",
                           description="Reproduce the paper's figures and time the controller.")
    bsub = bench.add_subparsers(dest="bench_command", metavar="BENCH")
    bench.set_defaults(func=lambda args: (bench.print_help(), 2)[1])

    lqr = bsub.add_parser("lqr", help="Fig. 1: cLQR cost error of FF, FB, MPC and HIL-OC over s",
                          description="Section V of the paper: n = m states and controls, x' = Ax + Bu "
                                      "with A = V'LV, model A + sI, (1 - s)B; cost error against the "
                                      "directly solved optimum.")
    lqr.add_argument("--s-points", type=int, default=100, help="grid points on s in [0, 0.5] (default 100)")
    lqr.add_argument("--s-values", default=None, metavar="A,B,C", help="explicit s values instead of the grid")
    lqr.add_argument("--seed", type=int, default=0, help="seed of the random orthogonal V (default 0)")
    lqr.add_argument("--n", type=int, default=20, help="states = controls (default 20)")
    lqr.add_argument("--eig-range", default="-0.25,0.25", metavar="LO,HI", help="eigenvalue range of A")
    lqr.add_argument("--hessian", choices=choices(Hessian) + ("both",), default="both",
                     help="per-step QP Hessian of HIL-OC (default both: ddp is primary)")
    lqr.add_argument("--max-trials", type=int, default=50, help="HIL-OC trial budget (default 50)")
    lqr.add_argument("--alpha0", type=float, default=1.0, help="HIL-OC's first alpha (default 1)")
    lqr.add_argument("--start", choices=("model", "zero"), default="model",
                     help="first trial of HIL-OC and + learning: Algorithm 1's closed loop on the model "
                          "(FB), or u = 0 (default model; HIL-OC (paper) always starts at u = 0)")
    lqr.add_argument("--tau0", type=float, default=1.0,
                     help="trust policy's first cap on the expected decrease, fraction of the cost "
                          "(default 1; 0.25 is the policy's own)")
    lqr.add_argument("--excite", type=float, default=0.25,
                     help="+ learning: excitation in its first trial, fraction of the box's half-width "
                          "(default 0.25; 0: none)")
    add_engine_options(lqr, jobs_alias=True)
    lqr.add_argument("--plot", default=None, metavar="FILE.png", help="write log eps against s")
    lqr.add_argument("--json", default=None, metavar="FILE", help="write every number as JSON (- for stdout)")
    lqr.set_defaults(func=_bench_lqr)

    arm = bsub.add_parser("arm", help="Section VI: HIL-OC, FF, FB, RTI and the ideal optimum on the FMU arm",
                          description="Every method as a logged session over the virtual bus against the FMU "
                                      "with the inexact NOMINAL model; costs from the ground truth, FF = 100 %.")
    arm.add_argument("--trials", type=int, default=30, help="HIL-OC trial budget (default 30)")
    arm.add_argument("--sensing", dest="columns", default="ideal,encoders",
                     help="columns: ideal, encoders (default both)")
    arm.add_argument("--no-rti", action="store_true", help="skip RTI-MPC (the slowest, minutes per trial)")
    arm.add_argument("--start-error", type=float, default=0.0, metavar="COUNTS",
                     help="also run the HIL-OC rows with every trial starting up to COUNTS encoder counts "
                          "from q0 per joint, as homing leaves a robot (default 0: not run)")
    arm.add_argument("--start-velocity", type=float, default=0.0, metavar="RAD/S",
                     help="and moving at up to RAD/S per joint (with --start-error; default 0)")
    arm.add_argument("--config", metavar="FILE", help="base configuration (default: the built-in one)")
    arm.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one field")
    arm.add_argument("--out", default="logs/bench-arm", help="folder for the sessions' logs")
    arm.add_argument("--json", default=None, metavar="FILE", help="write every number as JSON (- for stdout)")
    arm.add_argument("--plot", default=None, metavar="FILE.png", help="bar chart and cost per trial")
    add_engine_options(arm, jobs_alias=True)
    arm.set_defaults(func=_bench_arm)

    wire = bsub.add_parser("wire", help="CAN wire benchmarks: codec, lockstep wire overhead, real-time jitter",
                           description="Forwards to python -m harness.bench.wire: WHAT in codec, wire, realtime, "
                                       "estimator, all; --bus, --steps, --seconds, --sched, --json.")
    wire.add_argument("rest", nargs="*", metavar="ARG", help="arguments of harness.bench.wire (see -- --help)")
    wire.set_defaults(func=_bench_wire)

    saf = bsub.add_parser("safety", help="time to the safe state for each fault (docs/safety.md)",
                          description="Forwards to python -m harness.bench.safety: --bus (default "
                                      "socketcan:vcan0), --tries, --scenarios, --timings, --json.")
    saf.add_argument("rest", nargs="*", metavar="ARG", help="arguments of harness.bench.safety")
    saf.set_defaults(func=_bench_safety)

    tim = bsub.add_parser("timing", help="online step, offline sweep and MPC step timings",
                          description="Medians and p99 of HIL-OC's online step (m = 3 arm, m = 20 cLQR), "
                                      "its offline sweep (arm n = 6, N = 4000; cLQR n = 20, N = 50) and "
                                      "one MPC(20) step.")
    tim.add_argument("--repeats", type=int, default=20, help="repetitions of the arm sweep (default 20)")
    tim.add_argument("--json", default=None, metavar="FILE", help="write the figures as JSON (- for stdout)")
    tim.set_defaults(func=_bench_timing)

    register_session_bench(bsub)   # hil bench session
    register_campaign(sub)
    register_testing(sub)        # hil test: fault scenarios and verdicts
    register_replay(sub)         # hil replay: a logged trial through the controller again


def _run(args):
    if args.resume:
        if args.config or args.set or args.method or args.bus or args.param or args.fault:
            raise UserError("--resume: the session continues with the configuration in its log; "
                            "only --trials may raise its trial budget")
        session = Session.resume(args.resume, max_trials=args.trials)
        print(f"resuming {args.resume}: {len(session.replay)} completed trials replayed")
    else:
        cfg = load_config(args)
        if args.trials is not None and args.trials != 1 and method_entry(cfg.method.name).one_trial:
            print(f"hil: warning: --trials {args.trials}: {cfg.method.name} runs one trial (it does not "
                  "learn between trials); the budget does not apply", file=sys.stderr, flush=True)
        session = Session(cfg, overwrite=args.overwrite, live=args.live)
    res = session.run()
    print(f"{'interrupted' if res.interrupted else 'finished'}: {len(res.outcomes)} trials, "
          f"{sum(o.accepted for o in res.outcomes)} accepted, best cost {res.best_cost:.6g}"
          + (f", stopped: {res.reason}" if res.reason else ""))
    print(f"log: {res.path}   (hil analyze {res.path} --plot DIR)")
    return 130 if res.interrupted else 0


def _home(args):
    cfg = load_config(args)
    if cfg.wire.warning():
        print(f"hil: warning: {cfg.wire.warning()}", file=sys.stderr)
    problem, model = cfg.make_problem(), cfg.make_model()
    with open_rig(cfg.rig_spec(truth=False)) as rig:
        print(f"homing on {cfg.wire.bus} ({cfg.wire.effective_timing}) ...", flush=True)
        report = home(rig.ctl, problem.x0, model, cfg.homing, problem.dt)
        # the check a trial would make, on a fresh measurement
        rec = rig.ctl.run(lambda j, x: [0.0, 0.0, 0.0], 0, x0_hint=problem.x0,
                          start_check=start_check(problem.x0, cfg.homing))
    if rec.aborted:
        raise UserError(f"homing: {rec.abort_reason}")
    print(report.text() + "; the start check passes")
    return 0


def _config_show(args):
    cfg = load(args.file)
    sets = parse_sets(args.set)
    if sets:
        cfg = cfg.with_overrides(**sets)
    sys.stdout.write(cfg.to_toml(explain=args.explain))
    return 0


@file_errors
def _analyze(args):
    # the summary needs a few columns of the steps; the plots their states and controls
    log = open_log(args.log) if args.plot else open_log(args.log, SUMMARY_COLUMNS, truth=False)
    s = summarize(log)
    with report_stream(args.json) as stdout:
        print_summary(s)
        if args.json:
            write_json(args.json, s, stdout, default=str)
        if args.plot:
            for p in plot_session(log, args.plot):
                print(f"wrote {p}")
        if args.foxglove_layout:
            if "/arm/transforms" not in log.encodings:
                raise UserError(f"{args.log}: written before the 3D arm was logged (no /arm/transforms): "
                                "the layout would show no arm")
            dest = output_file(args.foxglove_layout)
            dest.write_text(layout_json() + "\n")
            print(f"wrote {dest} (Foxglove: Layouts, Import from file; then open {args.log})")
    if s["damaged"]:        # what was read is reported; the damage is an error
        print(damage_line(s), file=sys.stderr)
        return 1
    return 0


@file_errors
def _compare(args):
    compare(args.logs, args.plot)
    return 0


@file_errors
def _export(args):
    dest, n = export(args.log, args.format, args.out)
    print(f"wrote {dest} ({n} frames)")
    return 0


@file_errors
def _bench_lqr(args):
    return cmd_bench_lqr(args)


@file_errors
def _bench_arm(args):
    return arm_bench.cmd(args)


def _bench_wire(args):
    return wire_bench.main(args.rest)


def _bench_safety(args):
    return safety_bench.main(args.rest)


@file_errors
def _bench_timing(args):
    return cmd_bench_timing(args)
