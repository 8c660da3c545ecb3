"""`hil plant`: the stand-in arm on a bus, in the foreground.

    hil plant --bus socketcan:vcan0 [--fmu PATH] [--param NAME=VALUE ...]
        the stand-in hardware until Ctrl-C / SIGTERM
    hil plant --device fmu [--bus-fmu PATH]   the same devices as the LS-BUS network FMU
    hil bus-fmu build [--force]               build fmus/arm_bus.fmu (FMI-LS-BUS network FMU)
    hil bus-fmu bench [--syncs N]             us per SYNC: PlantNode against FmuNode

Also runnable as `python -m can_bridge.cli plant ...`: how `can_bridge.rig` starts the plant
as a child process (with the whole specification as one `--spec-json` blob), so it does not
depend on the console script being installed.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
from typing import Optional

from can_bridge import host
from can_bridge.host import set_scheduling
from can_bridge.rig import PlantProcess
from can_bridge.wire.settings import AnswerOrder, PlantDevice, PlantSettings, Scheduling, SetpointTiming
from plants.errors import UserError, run_command
from plants.fields import choices
from plants.params import parse_overrides


def floats(text: Optional[str], n: int, what: str) -> Optional[list[float]]:
    """`a,b,c` as n floats (None stays None); a one-line UserError otherwise."""
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"{what} {text!r}: expected {n} comma-separated numbers") from None
    if len(vals) != n:
        raise UserError(f"{what} {text!r}: expected {n} comma-separated numbers, got {len(vals)}")
    return vals


def add_plant_options(p: argparse.ArgumentParser) -> None:
    """The stand-in's options shared by `hil plant` and `hil loop`."""
    p.add_argument("--fmu", metavar="PATH", help="arm FMU (default: the project's, built on demand)")
    p.add_argument("--device", choices=choices(PlantDevice), default=PlantDevice.PYTHON.value,
                   help="python: the drives and encoders in Python around the arm FMU (default); "
                        "fmu: all of it as the FMI-LS-BUS network FMU")
    p.add_argument("--bus-fmu", metavar="PATH", help="with --device fmu: the network FMU "
                   "(default: the project's arm_bus.fmu, built on demand)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="override an FMU parameter (plants.params); repeatable")
    p.add_argument("--setpoint-timing", choices=choices(SetpointTiming), default=SetpointTiming.IDEAL.value,
                   help="ideal: a setpoint acts in the period right after the SYNC it answers "
                        "(default); delayed: one period later, as real CST drives do")
    p.add_argument("--encoder-noise", type=float, default=0.0, metavar="RAD",
                   help="Gaussian angle noise before 12-bit quantisation (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the encoder noise and the start error (default 0)")
    p.add_argument("--start-error", type=float, default=0.0, metavar="COUNTS",
                   help="a bench reset lands up to COUNTS encoder counts from q0 per joint, as homing "
                        "leaves a robot (default 0: exactly at x0)")
    p.add_argument("--start-velocity", type=float, default=0.0, metavar="RAD/S",
                   help="and moving at up to RAD/S per joint (default 0)")
    p.add_argument("--sched", choices=choices(Scheduling), default=Scheduling.AUTO.value,
                   help="process scheduling: auto = SCHED_FIFO where permitted (default), "
                        "batch = SCHED_BATCH (see can_bridge.host.set_scheduling)")
    p.add_argument("--no-reset", action="store_true",
                   help="refuse bench resets, as a robot does: the arm stays where each trial "
                        "left it and the controller homes it")
    p.add_argument("--answer-order", choices=choices(AnswerOrder), default=AnswerOrder.ARBITRATION.value,
                   help="order of the answer to SYNC on the wire (default arbitration: by CAN id, "
                        "the drives' TPDOs first, as on a real bus)")


def plant_settings(args) -> PlantSettings:
    return PlantSettings(fmu=args.fmu or "", device=args.device, bus_fmu=args.bus_fmu or "",
                         params=parse_overrides(args.param),
                         encoder_noise=args.encoder_noise, seed=args.seed,
                         start_error=args.start_error, start_velocity=args.start_velocity,
                         reset=not args.no_reset, answer_order=args.answer_order,
                         sched=args.sched)


def register(subparsers) -> None:
    p = subparsers.add_parser("plant", help="run the stand-in arm (drives + encoders + FMU) on a bus",
                              description="The stand-in hardware: three CiA 402 drives and three "
                              "AS5045 encoders around the arm FMU, answering SYNC on the bus.")
    p.add_argument("--bus", default="socketcan:vcan0",
                   help="bus spec: socketcan:vcan0 (default), INTERFACE:CHANNEL, config[:CONTEXT]")
    p.add_argument("--period", type=float, default=1e-3, help="control period = FMU step [s]")
    add_plant_options(p)
    p.add_argument("--x0", metavar="Q1,Q2,Q3,QD1,QD2,QD3", help="start state (default: Q0 at rest)")
    p.add_argument("--truth", action="store_true", help="stream bench truth frames from the start")
    p.add_argument("--sync-timeout", type=float, default=1.0, metavar="S",
                   help="SYNC watchdog of enabled drives when the master sets no communication "
                        "cycle, as in lockstep [s] (default 1.0)")
    p.add_argument("--sync-loss-cycles", type=int, default=8, metavar="N",
                   help="SYNC lost after N communication cycles 0x1006 (as the master configures "
                        "it; default 8: 8 ms at 1 kHz)")
    p.add_argument("--rpdo-timeout", type=int, default=10, metavar="N",
                   help="consecutive SYNCs without a setpoint before a drive faults (default 10)")
    p.add_argument("--null-plant", action="store_true", help=argparse.SUPPRESS)  # benchmarks
    p.add_argument("--spec-json", help=argparse.SUPPRESS)   # a whole PlantProcess (can_bridge.rig)
    p.set_defaults(func=cmd_plant)

    b = subparsers.add_parser("bus-fmu", help="build or benchmark the arm as an FMI-LS-BUS network FMU",
                              description="fmus/arm_bus.fmu: the drives, encoders and physics behind "
                              "an FMI-LS-BUS 1.0 CAN network terminal (docs/ls-bus.md).")
    sub = b.add_subparsers(dest="bus_fmu_command", metavar="ACTION")
    b.set_defaults(func=lambda args: (b.print_help(), 2)[1])
    build = sub.add_parser("build", help="build it if its sources changed (or always, with --force)")
    build.add_argument("--force", action="store_true", help="rebuild even if up to date")
    build.set_defaults(func=cmd_bus_build)
    bench = sub.add_parser("bench", help="us per SYNC in lockstep: PlantNode against FmuNode")
    bench.add_argument("--syncs", type=int, default=5000, help="SYNCs per round (default 5000)")
    bench.set_defaults(func=cmd_bus_bench)


def _spec(args):

    if args.spec_json:
        return PlantProcess.from_json(args.spec_json)
    if not (args.period > 0):
        raise UserError(f"--period {args.period!r}: expected > 0 seconds")
    x0 = floats(args.x0, 6, "--x0")
    return PlantProcess(bus=args.bus, period=args.period, plant=plant_settings(args),
                        setpoint_timing=SetpointTiming(args.setpoint_timing),
                        x0=None if x0 is None else tuple(x0), truth_stream=args.truth,
                        sync_timeout=args.sync_timeout, sync_loss_cycles=args.sync_loss_cycles,
                        rpdo_timeout=args.rpdo_timeout,
                        null_plant=args.null_plant, sched=Scheduling(args.sched))   # = plant.sched


def cmd_bus_build(args) -> int:
    from can_bridge.device.bus_fmu import build_bus_fmu_report

    path, seconds = build_bus_fmu_report(force=args.force)
    print(f"{path} (up to date)" if seconds is None else f"{path} (built in {seconds:.2f} s)")
    return 0


def cmd_bus_bench(args) -> int:
    from can_bridge.device.bench_bus import main

    return main(args.syncs)


def cmd_plant(args) -> int:


    spec = _spec(args)
    parent = os.environ.get("HIL_PARENT_PID")
    if args.spec_json and parent and os.getppid() != int(parent):
        return 0    # started for a parent that is already gone: no orphan
    set_scheduling(spec.sched)
    host.place("device")     # before any thread starts: they inherit it
    host.lock_memory()
    node = spec.node()
    host.freeze_heap()

    def on_signal(signum, frame):
        node.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    print(f"hil plant: ready on {node.spec.text} (period {spec.period:g} s, setpoint timing "
          f"{spec.setpoint_timing}); Ctrl-C to stop", flush=True)
    try:
        node.serve_forever()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        stats = node.snapshot_stats()
        node.close()
    faults = f", {stats['faults']} faults" if "faults" in stats else ""   # the FMU does not count them
    print(f"hil plant: stopped after {stats['sync']} SYNCs, {stats['rpdo']} setpoints{faults}", flush=True)
    return 0


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m can_bridge.cli")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return run_command(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
