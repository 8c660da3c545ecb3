"""`hil plant` and `hil loop`: the stand-in arm on a bus, and the PD demo over the wire.

    hil plant --bus socketcan:vcan0 [--fmu PATH] [--param NAME=VALUE ...]
        the stand-in hardware in the foreground until Ctrl-C / SIGTERM
    hil loop --bus virtual                     plant thread + controller in one process
    hil loop --bus socketcan:vcan0             starts `hil plant` as a separate process
    hil loop --bus socketcan:vcan0 --no-plant  uses a plant already on the bus

Also runnable as `python -m can_bridge.cli plant|loop ...` (how `hil loop` starts the
plant process, so it does not depend on the console script being installed).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from typing import Optional

from plants.errors import UserError
from plants.params import parse_overrides


def _floats(text: Optional[str], n: int, what: str) -> Optional[list[float]]:
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"{what} {text!r}: expected {n} comma-separated numbers") from None
    if len(vals) != n:
        raise UserError(f"{what} {text!r}: expected {n} comma-separated numbers, got {len(vals)}")
    return vals


def _plant_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fmu", metavar="PATH", help="arm FMU (default: the project's, built on demand)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="override an FMU parameter (plants.params); repeatable")
    p.add_argument("--setpoint-timing", choices=("ideal", "delayed"), default="ideal",
                   help="ideal: a setpoint acts in the period right after the SYNC it answers "
                        "(default); delayed: one period later, as real CST drives do")
    p.add_argument("--encoder-noise", type=float, default=0.0, metavar="RAD",
                   help="Gaussian angle noise before 12-bit quantisation (default 0)")
    p.add_argument("--seed", type=int, default=None, help="seed of the encoder noise")
    p.add_argument("--sched", choices=("default", "batch"), default="default",
                   help="process scheduling: batch = SCHED_BATCH, fewer context switches on "
                        "a single CPU (see can_bridge.bus.set_scheduling)")


def register(subparsers) -> None:
    p = subparsers.add_parser("plant", help="run the stand-in arm (drives + encoders + FMU) on a bus",
                              description="The stand-in hardware: three CiA 402 drives and three "
                              "AS5045 encoders around the arm FMU, answering SYNC on the bus.")
    p.add_argument("--bus", default="socketcan:vcan0",
                   help="bus spec: socketcan:vcan0 (default), INTERFACE:CHANNEL, config[:CONTEXT]")
    p.add_argument("--period", type=float, default=1e-3, help="control period = FMU step [s]")
    _plant_args(p)
    p.add_argument("--x0", metavar="Q1,Q2,Q3,QD1,QD2,QD3", help="start state (default: Q0 at rest)")
    p.add_argument("--truth", action="store_true", help="stream bench truth frames from the start")
    p.add_argument("--sync-timeout", type=float, default=1.0, metavar="S",
                   help="SYNC watchdog of enabled drives [s] (default 1.0)")
    p.add_argument("--rpdo-timeout", type=int, default=10, metavar="N",
                   help="consecutive SYNCs without a setpoint before a drive faults (default 10)")
    p.add_argument("--null-plant", action="store_true", help=argparse.SUPPRESS)  # benchmarks
    p.set_defaults(func=cmd_plant)

    p = subparsers.add_parser("loop", help="closed-loop PD demo over the wire (hold x0, then a step in q)",
                              description="Closed loop over CAN: the controller end with a PD "
                              "policy against the stand-in arm.")
    p.add_argument("--bus", default="virtual",
                   help="virtual (default, one process) or a real bus spec, e.g. socketcan:vcan0")
    p.add_argument("--no-plant", action="store_true",
                   help="do not start a plant: one is already on the bus (hil plant)")
    p.add_argument("--timing", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--period", type=float, default=1e-3, help="control period [s] (default 1e-3)")
    p.add_argument("--duration", type=float, default=4.0, help="run length [s] (default 4)")
    p.add_argument("--t-step", type=float, default=0.5, help="time of the step in q [s]")
    p.add_argument("--step", default="0.1,-0.1,0.1", metavar="DQ1,DQ2,DQ3", help="step in q [rad]")
    p.add_argument("--sensing", choices=("encoders", "ideal"), default="encoders")
    p.add_argument("--estimator", choices=("alpha-beta", "lowpass", "diff"), default="alpha-beta")
    p.add_argument("--bandwidth", type=float, default=50.0, help="estimator bandwidth [Hz]")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")
    _plant_args(p)
    p.set_defaults(func=cmd_loop)


def _check_period(period: float) -> None:
    if not (period > 0):
        raise UserError(f"--period {period!r}: expected > 0 seconds")


def cmd_plant(args) -> int:
    from can_bridge.plant_node import PlantNode

    from can_bridge.bus import set_scheduling

    _check_period(args.period)
    set_scheduling(args.sched)
    x0 = _floats(args.x0, 6, "--x0")
    plant = None
    if args.null_plant:
        from can_bridge.bench import NullPlant
        plant = NullPlant(args.period)
    node = PlantNode(args.bus, plant, fmu=args.fmu, params=parse_overrides(args.param), x0=x0,
                     period=args.period, setpoint_timing=args.setpoint_timing,
                     sync_timeout=args.sync_timeout, rpdo_timeout=args.rpdo_timeout,
                     truth_stream=args.truth, encoder_noise=args.encoder_noise, seed=args.seed)

    def on_signal(signum, frame):
        node.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    print(f"hil plant: ready on {node.spec.text} (period {args.period:g} s, setpoint timing "
          f"{args.setpoint_timing}); Ctrl-C to stop", flush=True)
    try:
        node.serve_forever()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        stats = node.snapshot_stats()
        node.close()
    print(f"hil plant: stopped after {stats['sync']} SYNCs, {stats['rpdo']} setpoints, "
          f"{stats['faults']} faults", flush=True)
    return 0


def start_plant_process(bus: str, period: float, extra: Optional[list[str]] = None,
                        quiet: bool = True) -> subprocess.Popen:
    """`hil plant` as a child process (python -m can_bridge.cli plant ...)."""
    cmd = [sys.executable, "-m", "can_bridge.cli", "plant", "--bus", bus, "--period", repr(period)]
    cmd += extra or []
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL if quiet else None,
                            stderr=None)


def stop_plant_process(proc: subprocess.Popen, timeout: float = 5.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def cmd_loop(args) -> int:
    from can_bridge.bus import parse_spec, set_scheduling
    from can_bridge.controller_node import ControllerNode
    from can_bridge.demo import SETTLE_TOL, PDStep, X0, settled
    from plants.params import Q0

    _check_period(args.period)
    set_scheduling(args.sched)
    spec = parse_spec(args.bus)
    step = _floats(args.step, 3, "--step")
    n = int(round(args.duration / args.period))
    if n < 1:
        raise UserError(f"--duration {args.duration!r}: shorter than one period")
    params = parse_overrides(args.param)
    plant = proc = None
    if spec.is_virtual:
        if args.no_plant:
            raise UserError("--no-plant: the virtual bus lives in this process, so its plant must too")
        from can_bridge.plant_node import PlantNode
        plant = PlantNode(spec.text, fmu=args.fmu, params=params, x0=X0, period=args.period,
                          setpoint_timing=args.setpoint_timing, encoder_noise=args.encoder_noise,
                          seed=args.seed).start()
    elif not args.no_plant:
        extra = ["--setpoint-timing", args.setpoint_timing, "--encoder-noise",
                 repr(args.encoder_noise), "--sched", args.sched]
        if args.fmu:
            extra += ["--fmu", args.fmu]
        if args.seed is not None:
            extra += ["--seed", str(args.seed)]
        for k, v in params.items():
            extra += ["--param", f"{k}={v!r}"]
        proc = start_plant_process(spec.text, args.period, extra)
    try:
        with ControllerNode(spec.text, period=args.period, timing=args.timing,
                            sensing=args.sensing, estimator=args.estimator,
                            bandwidth=args.bandwidth) as ctl:
            try:
                ctl.connect(timeout=30.0 if proc else 5.0)
            except UserError:
                if proc is not None and proc.poll() is not None:
                    raise UserError(f"the plant process exited with status {proc.returncode} "
                                    "before it answered (see its messages above)") from None
                raise
            if ctl.has_bench:
                ctl.configure_bench(setpoint_timing=args.setpoint_timing)
                ctl.reset_plant(X0)
            policy = PDStep(args.period, t_step=args.t_step, step=step, q0=Q0)
            t = time.perf_counter()
            rec = ctl.run(policy, n, x0_hint=X0)
            wall = time.perf_counter() - t
    finally:
        if plant is not None:
            plant.close()
        if proc is not None:
            stop_plant_process(proc)
    s = rec.summary()
    t_settle = settled(rec.x[:, :3], policy.q1, tol=SETTLE_TOL, period=args.period)
    s["settled_at_s"] = t_settle
    s["final_q"] = [round(float(v), 5) for v in rec.x[-1, :3]]
    s["target_q"] = [round(float(v), 5) for v in policy.q1]
    s["wall_s"] = wall
    if args.json:
        print(json.dumps(s, indent=2, default=str))
    else:
        print(f"hil loop: {args.bus}, {args.timing}, {n} steps of {args.period * 1e3:g} ms "
              f"in {wall:.2f} s ({n / wall:.0f} steps/s)")
        print(f"  frames tx {s['frames_tx']}  rx {s['frames_rx']}")
        if args.timing == "realtime":
            pe = s.get("sync_period_error_us", {})
            print(f"  deadline misses {s['misses']}; SYNC period error p50 {pe.get('p50', 0):.0f} us, "
                  f"p99 {pe.get('p99', 0):.0f} us, max {pe.get('max', 0):.0f} us")
        print(f"  final q {s['final_q']} (target {s['target_q']}), settled to {SETTLE_TOL:g} rad at "
              + (f"{t_settle:.3f} s" if t_settle is not None else "never"))
        if rec.aborted:
            print(f"  ABORTED: {rec.abort_reason}")
    return 0 if (rec.ok and t_settle is not None) else 1


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m can_bridge.cli")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
