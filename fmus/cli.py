"""`hil fmu ...`: build, inspect, simulate and benchmark the arm FMU.

    hil fmu build [--force]        build fmus/three_link_arm.fmu if stale (always with --force)
    hil fmu info                   variables, value references, parameters and their defaults
    hil fmu simulate [--stop 4.0] [--step 0.001] [--torque a,b,c] [--param NAME=VALUE ...]
    hil fmu bench [--steps 4000]   time per doStep: FMPy wrappers vs. preallocated ctypes
"""
from __future__ import annotations

import argparse
import math
import time

from fmus.bench_fmu import main
from fmus.build import INTERNAL_STEP, build_fmu_report, ensure_fmu
from fmus.fmu_file import read_arm_model_description
from fmus.runtime import ArmFMU, check_step
from plants.errors import UserError
from plants.params import NOMINAL, parse_overrides


def register(subparsers) -> None:
    p = subparsers.add_parser("fmu", help="build, inspect and simulate the arm FMU",
                              description="The plant FMU (FMI 3.0 Co-Simulation) that stands in for the arm.")
    sub = p.add_subparsers(dest="fmu_command", metavar="ACTION")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    b = sub.add_parser("build", help="build the FMU if its sources changed (or always, with --force)")
    b.add_argument("--force", action="store_true", help="rebuild even if up to date")
    b.set_defaults(func=_cmd_build)

    i = sub.add_parser("info", help="list the FMU's variables, parameters and defaults")
    i.set_defaults(func=_cmd_info)

    s = sub.add_parser("simulate", help="simulate under constant torque and print the final state")
    s.add_argument("--stop", type=float, default=4.0, help="stop time [s] (default 4.0)")
    s.add_argument("--step", type=float, default=1e-3, help="communication step [s] (default 0.001)")
    s.add_argument("--torque", default="0,0,0", metavar="A,B,C", help="joint torques [N m] (default 0,0,0)")
    s.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override a physical parameter (repeatable); see `hil fmu info`")
    s.set_defaults(func=_cmd_simulate)

    r = sub.add_parser("bench", help="time one doStep through FMPy's wrappers and through ctypes")
    r.add_argument("--steps", type=int, default=4000, help="steps per measurement (default 4000)")
    r.add_argument("--build", action="store_true", help="also time a clean build of the FMU")
    r.set_defaults(func=_cmd_bench)


def _cmd_build(args: argparse.Namespace) -> int:

    path, seconds = build_fmu_report(force=args.force)
    if seconds is None:
        print(f"{path} (up to date)")
    else:
        print(f"{path} (built in {seconds:.2f} s)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:

    path = ensure_fmu()
    md = read_arm_model_description(path)
    nominal = NOMINAL.as_dict()
    print(f"{path}")
    print(f"FMI {md.fmiVersion} Co-Simulation, model {md.modelName}, "
          f"fixed internal step {md.coSimulation.fixedInternalStepSize} s (RK4)")
    groups = [("inputs", "input"), ("outputs", "output"), ("parameters", "parameter"), ("time", "independent")]
    for title, causality in groups:
        vs = [v for v in md.modelVariables if v.causality == causality]
        print(f"\n{title}:")
        if causality == "parameter":
            print(f"  {'vr':>4}  {'name':<10} {'unit':<10} {'default (TRUE)':>16} {'NOMINAL':>12}  description")
        for v in vs:
            if causality == "parameter":
                nom = nominal.get(v.name)
                nom_s = f"{nom:12.6g}" if nom is not None else f"{'':12}"
                print(f"  {v.valueReference:>4}  {v.name:<10} {v.unit or '':<10} {float(v.start):16.6g} "
                      f"{nom_s}  {v.description or ''}")
            else:
                start = f" start {v.start}" if v.start is not None else ""
                print(f"  {v.valueReference:>4}  {v.name:<10} {v.unit or '':<10}{start}  {v.description or ''}")
    return 0


def _parse_torque(text: str) -> list[float]:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise UserError(f"--torque: expected three numbers a,b,c, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise UserError(f"--torque: expected three finite numbers a,b,c, got {text!r}")
    return values


def _cmd_simulate(args: argparse.Namespace) -> int:

    tau = _parse_torque(args.torque)
    params = parse_overrides(args.param)
    check_step(args.step, INTERNAL_STEP)  # the FMU checks again; this is the clearer message
    if not (math.isfinite(args.stop) and args.stop > 0):
        raise UserError(f"--stop: expected a positive time, got {args.stop}")
    n = round(args.stop / args.step)
    if n < 1 or abs(n * args.step - args.stop) > 1e-9 * args.stop:
        raise UserError(f"--stop {args.stop} is not a whole number of --step {args.step}")
    with ArmFMU(params=params, step=args.step) as arm:
        arm.reset()
        t0 = time.perf_counter()
        for _ in range(n):
            arm.step(tau)
        wall = time.perf_counter() - t0
        y = arm.outputs()
        print(f"{arm.path.name}: {n} steps of {args.step * 1e3:g} ms, tau = {tau} N m"
              + (f", params {params}" if params else ", default (TRUE) parameters"))
        print(f"t     = {arm.time:.6g} s")
        print(f"q     = [{y[0]:.9f}, {y[1]:.9f}, {y[2]:.9f}] rad")
        print(f"qd    = [{y[3]:.9f}, {y[4]:.9f}, {y[5]:.9f}] rad/s")
        print(f"r_E   = [{y[6]:.9f}, {y[7]:.9f}] m")
        print(f"E_kin = {y[8]:.9g} J")
        print(f"({wall:.3f} s wall, {wall / n * 1e6:.1f} us per step)")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:

    return main(steps=args.steps, build=args.build)
