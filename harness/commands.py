"""The harness's subcommands: `hil bench ...` (and, as the harness grows, run/analyze)."""
from __future__ import annotations


def register(sub) -> None:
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
    lqr.add_argument("--hessian", choices=("ddp", "literal", "both"), default="both",
                     help="per-step QP Hessian of HIL-OC (default both: ddp is primary)")
    lqr.add_argument("--max-trials", type=int, default=50, help="HIL-OC trial budget (default 50)")
    lqr.add_argument("--alpha0", type=float, default=1.0, help="HIL-OC's first alpha (default 1)")
    lqr.add_argument("--jobs", type=int, default=0, help="worker processes (default: all cores)")
    lqr.add_argument("--plot", default=None, metavar="FILE.png", help="write log eps against s")
    lqr.add_argument("--json", default=None, metavar="FILE", help="write every number as JSON")
    lqr.set_defaults(func=_bench_lqr)

    tim = bsub.add_parser("timing", help="online step, offline sweep and MPC step timings",
                          description="Medians and p99 of HIL-OC's online step (m = 3 arm, m = 20 cLQR), "
                                      "its offline sweep (arm n = 6, N = 4000; cLQR n = 20, N = 50) and "
                                      "one MPC(20) step.")
    tim.add_argument("--repeats", type=int, default=20, help="repetitions of the arm sweep (default 20)")
    tim.add_argument("--json", default=None, metavar="FILE", help="write the figures as JSON")
    tim.set_defaults(func=_bench_timing)


def _bench_lqr(args):
    from harness.bench import cmd_bench_lqr
    return cmd_bench_lqr(args)


def _bench_timing(args):
    from harness.bench import cmd_bench_timing
    return cmd_bench_timing(args)
