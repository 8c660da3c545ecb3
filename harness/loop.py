"""`hil loop`: the PD demo (controller.pd) in closed loop over the wire.

    hil loop --bus virtual                     plant thread + controller in one process
    hil loop --bus socketcan:vcan0             starts `hil plant` as a separate process
    hil loop --bus socketcan:vcan0 --no-plant  uses a plant already on the bus
"""
from __future__ import annotations

import json
import sys
import time

from can_bridge.cli import add_plant_options, floats, plant_settings
from can_bridge.host import set_scheduling
from can_bridge.rig import RigSpec, open_rig
from can_bridge.wire.settings import EstimatorName, Sensing, Timing, TimingSetting, WireSettings
from controller.pd import SETTLE_TOL, PDStep, settled
from plants.errors import UserError
from plants.fields import choices
from plants.params import Q0, X0


def register(subparsers) -> None:
    p = subparsers.add_parser("loop", help="closed-loop PD demo over the wire (hold x0, then a step in q)",
                              description="Closed loop over CAN: the controller end with a PD "
                              "policy against the stand-in arm.")
    p.add_argument("--bus", default="virtual",
                   help="virtual (default, one process) or a real bus spec, e.g. socketcan:vcan0")
    p.add_argument("--no-plant", action="store_true",
                   help="do not start a plant: one is already on the bus (hil plant)")
    p.add_argument("--timing", choices=choices(TimingSetting), default=TimingSetting.AUTO.value,
                   help="auto (default): lockstep with the plant this command starts, realtime "
                        "with --no-plant")
    p.add_argument("--period", type=float, default=1e-3, help="control period [s] (default 1e-3)")
    p.add_argument("--duration", type=float, default=4.0, help="run length [s] (default 4)")
    p.add_argument("--t-step", type=float, default=0.5, help="time of the step in q [s]")
    p.add_argument("--step", default="0.1,-0.1,0.1", metavar="DQ1,DQ2,DQ3", help="step in q [rad]")
    p.add_argument("--sensing", choices=choices(Sensing), default=Sensing.ENCODERS.value)
    p.add_argument("--estimator", choices=choices(EstimatorName), default=EstimatorName.ALPHA_BETA.value)
    p.add_argument("--bandwidth", type=float, default=50.0, help="estimator bandwidth [Hz]")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")
    add_plant_options(p)
    p.set_defaults(func=cmd_loop)


def cmd_loop(args) -> int:
    if not (args.period > 0):
        raise UserError(f"--period {args.period!r}: expected > 0 seconds")
    if args.sched in ("batch", "fifo"):   # asked for: this process too (auto: the plant's only)
        set_scheduling(args.sched)
    step = floats(args.step, 3, "--step")
    n = int(round(args.duration / args.period))
    if n < 1:
        raise UserError(f"--duration {args.duration!r}: shorter than one period")
    wire = WireSettings(bus=args.bus, timing=args.timing, setpoint_timing=args.setpoint_timing,
                        sensing=args.sensing, estimator=args.estimator, bandwidth=args.bandwidth,
                        start_plant=not args.no_plant)
    spec = RigSpec(wire=wire, plant=plant_settings(args), period=args.period, x0=X0)
    timing = wire.effective_timing
    if wire.warning():
        print(f"hil: warning: {wire.warning()}", file=sys.stderr)
    with open_rig(spec) as rig:
        ctl = rig.ctl
        if ctl.has_bench:
            ctl.reset_plant(X0)
        policy = PDStep(args.period, t_step=args.t_step, step=step, q0=Q0)
        t = time.perf_counter()
        rec = ctl.run(policy, n, x0_hint=X0)
        wall = time.perf_counter() - t
    s = rec.summary()
    t_settle = settled(rec.x[:, :3], policy.q1, tol=SETTLE_TOL, period=args.period)
    s["settled_at_s"] = t_settle
    s["final_q"] = [round(float(v), 5) for v in rec.x[-1, :3]]
    s["target_q"] = [round(float(v), 5) for v in policy.q1]
    s["wall_s"] = wall
    if args.json:
        print(json.dumps(s, indent=2, default=str))
    else:
        print(f"hil loop: {args.bus}, {timing}, {n} steps of {args.period * 1e3:g} ms "
              f"in {wall:.2f} s ({n / wall:.0f} steps/s)")
        print(f"  frames tx {s['frames_tx']}  rx {s['frames_rx']}")
        if timing == Timing.REALTIME:
            pe = s.get("sync_period_error_us", {})
            print(f"  deadline misses {s['misses']}; SYNC period error p50 {pe.get('p50', 0):.0f} us, "
                  f"p99 {pe.get('p99', 0):.0f} us, max {pe.get('max', 0):.0f} us")
        print(f"  final q {s['final_q']} (target {s['target_q']}), settled to {SETTLE_TOL:g} rad at "
              + (f"{t_settle:.3f} s" if t_settle is not None else "never"))
        if rec.aborted:
            print(f"  ABORTED: {rec.abort_reason}")
    return 0 if (rec.ok and t_settle is not None) else 1
