"""Paper reproductions and timing benchmarks (`hil bench ...`).

- `lqr`: Fig. 1 of the paper (Section V): cost error of FF, FB, MPC(20), MPC(1) and HIL-OC
  against the directly solved optimum of the cLQR, over the model error s.
- `timing`: the online step and the offline sweep of HIL-OC, and one MPC(20) step.
- `arm` (harness.bench.arm): Section VI on the FMU plant.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
import time

import numpy as np

from controller.baselines import FB, FF, LinearMPC, LinearMPCPolicy, algorithm1
from controller.direct import solve_lqr_direct
from controller.hiloc import HILOC, HILOCSettings, OnlineStep, OpenLoop, offline_sweep
from controller.learning import LinearLearner
from controller.start import Excited, excitation
from controller.method import Hessian
from controller.problem import ArmDiscreteModel, ArmReachProblem, LinearModel, LQRProblem
from harness.bench.arm import trials_plot_path
from harness.campaign import engine_map, workers_of
from harness.inprocess import LTIPlant, run_method
from harness.outputs import Progress, output_file, prepare_outputs, report_stream, write_json
from plants.arm import ArmModel
from plants.errors import UserError
from plants.lti import LTIFamily
from plants.params import NOMINAL


# ---- Fig. 1 --------------------------------------------------------------------

@dataclass(frozen=True)
class LQRSetup:
    n: int = 20
    eig_range: tuple[float, float] = (-0.25, 0.25)
    seed: int = 0
    dt: float = 0.1
    N: int = 50
    max_trials: int = 50
    alpha0: float = 1.0
    hessians: tuple[str, ...] = tuple(h.value for h in Hessian)
    mpc_horizons: tuple[int, ...] = (20, 1)
    # the first trial of "HIL-OC" and "HIL-OC + learning" (controller.start): "model" runs
    # Algorithm 1's optimum on the model in closed loop (FB's policy), "zero" u = 0 open loop
    start: str = "model"
    tau0: float | None = 1.0    # the trust policy's first cap (None: its own TAU0 = 0.25)
    excite: float = 0.25        # "+ learning": excitation added to its first trial (x box half-width)

    def build(self):
        """(family, the problem discretised with the TRUE system): for I_opt and for the
        evaluation of trials only, never for a controller (see `controller`)."""

        fam = LTIFamily.make(n=self.n, eig_range=self.eig_range, seed=self.seed)
        return fam, self.problem(fam.true)

    def problem(self, system):
        """The cLQR with its cost discretised with `system` (ZOH, exact)."""

        eye = np.eye(self.n)
        return LQRProblem.make(system, eye, eye, np.linspace(-1.0, 1.0, self.n), -1.0, 1.0,
                               self.dt, self.N)

    def controller(self, model_system):
        """What a controller may know: its model alone (its problem's cost is discretised
        with the model too), as (problem, discrete model)."""

        return self.problem(model_system), LinearModel.from_system(model_system, self.dt)


# "unstable" is controller.metrics.diverged, for every method of both benches alike
from controller.metrics import DIVERGENCE_FACTOR, diverged, growth  # noqa: E402


def lqr_optimum(setup: LQRSetup) -> dict:
    fam, prob = setup.build()
    _, I_opt, kkt = solve_lqr_direct(prob, *fam.true.discretize(prob.dt))
    return {"I_opt": I_opt, "kkt_residual": kkt}


START_CHOICES = ("model", "zero")
EXCITATION_SEED = 0     # one fixed sign sequence for every system: nothing tuned per seed


@dataclass(frozen=True)
class Variant:
    name: str
    settings: HILOCSettings
    learner: object = None
    first: object = None        # the first trial's policy factory (None: u = 0 open loop)


def hiloc_variants(setup: LQRSetup, prob, model, sol=None) -> list[Variant]:
    """The HIL-OC columns: the paper's rule per QP Hessian (u = 0 first, as Algorithm 2 is
    stated), the trust-region step, and the trust-region step with the model re-identified
    per trial (its problem rebuilt with the learned system: the cost is discretised with the
    model). The last two start as `setup.start` says (controller.start): with "model" at
    Algorithm 1's closed loop on the model (`sol`, FB's policy); with learning, that first
    trial also carries an excitation of `setup.excite` of the box, so that it alone
    identifies [Ad Bd]."""

    out = []
    for hessian in setup.hessians:
        name = "HIL-OC (paper)" if hessian == setup.hessians[0] else f"HIL-OC (paper, {hessian})"
        out.append(Variant(name, HILOCSettings(hessian=hessian, alpha0=setup.alpha0,
                                               max_trials=setup.max_trials)))
    if setup.start not in START_CHOICES:
        raise ValueError(f"start: expected one of {', '.join(START_CHOICES)}, got {setup.start!r}")
    if setup.start == "model":
        if sol is None:
            raise ValueError("start 'model': Algorithm 1's solution on the model is needed")
        base = FB(prob, sol).next_policy
    else:
        base = None
    if setup.excite > 0:
        E = excitation(prob, setup.excite, EXCITATION_SEED)
        zero = np.zeros((prob.N, prob.m))
        excited = lambda: Excited(base() if base else OpenLoop(zero), prob, E)  # noqa: E731
    else:
        excited = base
    trust = HILOCSettings(alpha_policy="trust", learning="off", max_trials=setup.max_trials,
                          **({} if setup.tau0 is None else {"tau0": setup.tau0}))
    out.append(Variant("HIL-OC", trust, None, base))
    out.append(Variant("HIL-OC + learning", trust, LinearLearner(prob, model, rebuild=setup.controller), excited))
    return out


def lqr_point(args: tuple[LQRSetup, float, float]) -> dict:
    """Every method at one s; eps in % of I_opt. The methods see only the model's problem;
    each trial is evaluated with the true one (`truth`)."""

    setup, s, I_opt = args
    fam, truth = setup.build()
    prob, model = setup.controller(fam.model(s))
    plant = LTIPlant(fam.true, prob.dt, prob.x0)
    out: dict = {"s": s, "methods": {}}

    def record(name, trial, **extra):
        X, U, _ = trial
        cost = truth.cost(X, U) if np.all(np.isfinite(X)) else math.inf
        eps = (cost - I_opt) / I_opt * 100 if math.isfinite(cost) else math.inf
        out["methods"][name] = {"eps_pct": eps, "cost": cost, "growth": growth(X),
                                "status": "unstable" if diverged(X) else "ok", **extra}

    sol = algorithm1(prob, model, hessian=setup.hessians[0])
    out["algorithm1"] = {"converged": sol.converged, "iterations": sol.iterations,
                         "residual": sol.residual, "status": sol.status, "recoveries": sol.recoveries}
    for method in (FF(prob, sol), FB(prob, sol)):
        record(method.name, run_method(method, plant, prob)[-1])
    for horizon in setup.mpc_horizons:
        method = LinearMPC(prob, model.Ad, model.Bd, horizon)
        record(method.name, run_method(method, plant, prob)[-1])
    for v in hiloc_variants(setup, prob, model, sol):
        name = v.name
        h = HILOC(prob, model, settings=v.settings, learner=v.learner, first=v.first)
        trials = run_method(h, plant, prob)
        costs = [truth.cost(X, U) for X, U, _ in trials]

        def first_within(tol):
            ref = math.inf    # true cost of the method's reference: its last accepted trial
            for c, (_, _, o) in zip(costs, trials):
                ref = c if o.accepted else ref
                if ref <= I_opt * (1 + tol):
                    return o.trial + 1  # trials run, the initial one included
            return None

        best = [t for t in trials if t[2].accepted][-1]   # the reference it ends with
        record(name, best, trials=len(trials), accepted=sum(o.accepted for _, _, o in trials),
               trials_to_0_5pct=first_within(5e-3), trials_to_0_05pct=first_within(5e-4),
               reason=h.reason, costs=costs, accepted_per_trial=[o.accepted for _, _, o in trials])
    return out


def parse_floats(text: str, name: str, count: int | None = None) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if count is not None and len(vals) != count:
        raise UserError(f"{name}: expected {count} comma-separated numbers, got {text!r}")
    if not vals or not all(math.isfinite(v) for v in vals):
        raise UserError(f"{name}: expected finite numbers, got {text!r}")
    return vals


def run_lqr_bench(setup: LQRSetup, s_values: list[float], jobs: int, scheduler: str | None = None) -> dict:
    opt = lqr_optimum(setup)
    progress = Progress(len(s_values), "bench lqr")
    args = [(setup, s, opt["I_opt"]) for s in s_values]
    # on the campaign engine (Dask); one worker and no scheduler: in this process
    points = engine_map(lqr_point, args, workers=jobs, scheduler=scheduler,
                        on_result=lambda i, p: progress.step(f"s={p['s']:.3f}"))
    return {"setup": {k: getattr(setup, k) for k in setup.__dataclass_fields__}, **opt, "points": points}


def _fmt_eps(m: dict) -> str:
    if m["status"] == "unstable":
        return f"unstable({m['eps_pct']:.3g})"
    return f"{m['eps_pct']:.3g}"


def _fmt_alg1(a: dict) -> str:
    """Algorithm 1's convergence: yes/NO, iterations, projected-gradient residual."""
    return f"{'yes' if a['converged'] else 'NO'} {a['iterations']} {a['residual']:.0e}"


def print_lqr_table(result: dict, rows: list[float] | None = None) -> None:
    every = result["points"]
    points = every
    if rows is not None:
        chosen = []
        for r in rows:
            p = min(points, key=lambda p: abs(p["s"] - r))
            if p not in chosen:
                chosen.append(p)
        points = chosen
    names = list(points[0]["methods"])
    print(f"I_opt = {result['I_opt']:.10g}   KKT residual of the direct solution = {result['kkt_residual']:.2e}")
    st = result["setup"]
    print("cost error eps = (I - I_opt) / I_opt in %; HIL-OC: trials run / accepted, and trials "
          "until within 0.5 % and 0.05 % (the first trial counted as 1)")
    first = ("Algorithm 1's closed loop on the model (FB)" if st.get("start", "zero") == "model" else "u = 0")
    print(f"first trial: HIL-OC (paper) u = 0; HIL-OC {first}; + learning {first}"
          + (f" + excitation +-{st['excite']:g} of the box" if st.get("excite", 0) > 0 else "")
          + f"; trust cap tau0 = {st.get('tau0')}")
    print(f"unstable: max_k |x_k| > {DIVERGENCE_FACTOR:g} |x_0| or not finite; Alg. 1 (FF and FB start "
          "there): converged, iterations, projected-gradient residual")
    width = {n: max(16, len(n)) for n in names}
    head = f"{'s':>6} {'Alg. 1':>14} " + " ".join(f"{n:>{width[n]}}" for n in names)
    print(head)
    for p in points:
        cells = [f"{_fmt_alg1(p['algorithm1']):>14}"]
        for n in names:
            m = p["methods"][n]
            cell = _fmt_eps(m)
            if "trials" in m:
                cell += f" {m['trials']}/{m['accepted']}"
            cells.append(f"{cell:>{width[n]}}")
        print(f"{p['s']:6.3f} " + " ".join(cells))
    bad = [p["s"] for p in every if not p["algorithm1"]["converged"]]
    print(f"Algorithm 1 converged at {len(every) - len(bad)} of {len(every)} s values, "
          f"iterations {min(p['algorithm1']['iterations'] for p in every)}-"
          f"{max(p['algorithm1']['iterations'] for p in every)}, residual at most "
          f"{max(p['algorithm1']['residual'] for p in every):.1e}"
          + (f"; NOT converged at s = {', '.join(f'{v:.3g}' for v in bad)}" if bad else ""))
    hil = [n for n in names if n.startswith("HIL-OC")]
    for n in hil:
        t05 = [p["methods"][n]["trials_to_0_5pct"] for p in points]
        t005 = [p["methods"][n]["trials_to_0_05pct"] for p in points]
        print(f"{n}: trials to 0.5 %: " + " ".join("-" if t is None else str(t) for t in t05))
        print(f"{n}: trials to 0.05 %: " + " ".join("-" if t is None else str(t) for t in t005))


def plot_lqr(result: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = result["points"]
    s = [p["s"] for p in points]
    style = {"FF": ("r*", "FF (Algorithm 1, open loop)"), "FB": ("b^", "FB (Algorithm 1 + feedback)"),
             "MPC(20)": ("gs", "MPC (n_t = 20)"), "HIL-OC (paper)": ("ko", "HIL-OC (Algorithm 2)"),
             "HIL-OC": ("kd", "HIL-OC (trust region, Riccati sweep)"),
             "HIL-OC + learning": ("m.", "HIL-OC + model learning")}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in points[0]["methods"]:
        ms = [p["methods"][name] for p in points]
        if all(m["status"] == "unstable" for m in ms):
            continue  # MPC(1): unstable at every s, as in the paper (not drawn there either)
        eps = [m["eps_pct"] for m in ms]
        fmt, label = style.get(name, ("x", name))
        ax.semilogy(s, np.maximum(eps, 1e-12), fmt, ms=4, mfc="none", label=label)
    ax.set_xlabel("model error s")
    ax.set_ylabel("cost error eps [%]")
    ax.set_title(f"cLQR n = m = {result['setup']['n']}: cost error against the exact optimum")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_lqr_trials(result: dict, path: str, s_show=(0.1, 0.3, 0.5)) -> None:
    """Cost error of the reference (last accepted trial) against trial, per HIL-OC variant,
    at a few model errors s."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = result["points"]
    shown = []
    for s in s_show:
        p = min(points, key=lambda p: abs(p["s"] - s))
        if p not in shown:
            shown.append(p)
    I_opt = result["I_opt"]
    fig, axes = plt.subplots(1, len(shown), figsize=(4.6 * len(shown), 4.2), squeeze=False, sharey=True)
    colors = {"HIL-OC (paper)": "k", "HIL-OC (paper, literal)": "tab:gray", "HIL-OC": "tab:blue",
              "HIL-OC + learning": "tab:red"}
    for ax, p in zip(axes[0], shown):
        for name, m in p["methods"].items():
            if "costs" not in m:
                continue
            ref, eps = math.inf, []
            for c, acc in zip(m["costs"], m.get("accepted_per_trial", [True] * len(m["costs"]))):
                ref = c if acc else ref
                eps.append(max((ref - I_opt) / I_opt * 100, 1e-10))
            ax.semilogy(range(len(eps)), eps, "-", color=colors.get(name), label=name)
        for tol in (0.5, 0.05):
            ax.axhline(tol, ls=":", lw=0.8, color="tab:green")
        ax.set_title(f"s = {p['s']:.2f}")
        ax.set_xlabel("trial")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("cost error of the reference [%]")
    axes[0][-1].legend(fontsize=8)
    fig.suptitle(f"cLQR n = {result['setup']['n']}, eigenvalues {tuple(result['setup']['eig_range'])}: "
                 "HIL-OC per trial (dotted: 0.5 % and 0.05 %)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cmd_bench_lqr(args) -> int:
    lo_hi = parse_floats(args.eig_range, "--eig-range", 2)
    if lo_hi[0] > lo_hi[1]:
        raise UserError(f"--eig-range: expected lo <= hi, got {args.eig_range}")
    if args.s_values:
        s_values = parse_floats(args.s_values, "--s-values")
    else:
        if args.s_points < 1:
            raise UserError(f"--s-points: expected a positive count, got {args.s_points}")
        s_values = list(np.linspace(0.0, 0.5, args.s_points))
    if any(not 0 <= s < 1 for s in s_values):
        raise UserError("--s-values: expected model errors s in [0, 1)")
    if args.n < 1:
        raise UserError(f"--n: expected a positive state dimension, got {args.n}")
    hessians = LQRSetup.hessians if args.hessian == "both" else (args.hessian,)
    if not args.tau0 > 0:
        raise UserError(f"--tau0: expected a positive fraction of the cost, got {args.tau0}")
    if not 0 <= args.excite <= 1:
        raise UserError(f"--excite: expected a fraction of the box's half-width in [0, 1], got {args.excite}")
    setup = LQRSetup(n=args.n, eig_range=tuple(lo_hi), seed=args.seed, max_trials=args.max_trials,
                     alpha0=args.alpha0, hessians=hessians, start=args.start, tau0=args.tau0,
                     excite=args.excite)

    prepare_outputs(args.json, args.plot)   # before minutes of work, not after
    result = run_lqr_bench(setup, s_values, workers_of(args), getattr(args, "scheduler", None))
    rows = None if len(s_values) <= 12 else [0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5]
    with report_stream(args.json) as stdout:
        print_lqr_table(result, rows)
        if args.json:
            write_json(args.json, result, stdout, default=float)
        if args.plot:
            plot_lqr(result, str(output_file(args.plot)))
            plot_lqr_trials(result, trials_plot_path(str(output_file(args.plot))))
            print(f"wrote {args.plot} and {trials_plot_path(args.plot)}")
    return 0


# ---- timing ------------------------------------------------------------------------

def _stats(ns: list[int]) -> dict:
    a = np.asarray(ns, float) / 1e3
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max()), "samples": len(a)}


def timing(repeats: int = 20) -> dict:
    """HIL-OC online step (m = 3 and m = 20), offline sweep (arm and cLQR), one MPC(20) step."""
    rng = np.random.default_rng(0)
    clock = time.perf_counter_ns
    res: dict = {}

    # the arm: a reference from a smooth torque, then measured states near it
    arm = ArmReachProblem.paper()
    arm_model = ArmDiscreteModel(ArmModel(NOMINAL), arm.dt)
    t = arm.times()[:, None]
    U = 0.05 * np.sin(2 * np.pi * t / arm.T * np.array([1.0, 2.0, 3.0]))
    X = arm_model.rollout(arm.x0, U)
    dU = 0.01 * rng.standard_normal(U.shape)
    fam, lqr = LQRSetup().build()
    lqr_model = LinearModel.from_system(fam.model(0.2), lqr.dt)
    UL = 0.3 * rng.uniform(-1, 1, size=(lqr.N, lqr.m))
    XL = lqr_model.rollout(lqr.x0, UL)

    for name, prob, model, Xr, Ur in (("arm", arm, arm_model, X, U), ("lqr", lqr, lqr_model, XL, UL)):
        times = []
        for _ in range(repeats if name == "arm" else 5 * repeats):
            t0 = clock()
            sweep = offline_sweep(prob, model, Xr, Ur, dU if name == "arm" else 0 * Ur)
            times.append(clock() - t0)
        res[f"offline_sweep_{name}"] = _stats(times) | {"n": prob.n, "N": prob.N}
        step = OnlineStep(prob, sweep, Xr, Ur, 0.5)
        noise = 0.01 * rng.standard_normal(Xr.shape)
        Xm = Xr + noise
        times = []
        for _ in range(3 if name == "arm" else 100):
            for j in range(prob.N):
                x = Xm[j]
                t0 = clock()
                step(j, x)
                times.append(clock() - t0)
        res[f"online_step_m{prob.m}"] = _stats(times) | {"problem": name}

    mpc = LinearMPCPolicy(lqr, lqr_model.Ad, lqr_model.Bd, 20)
    mpc(0, lqr.x0)  # builds the horizon QP once
    times = []
    for _ in range(200):
        x = lqr.x0 + 0.1 * rng.standard_normal(lqr.n)
        t0 = clock()
        mpc(0, x)
        times.append(clock() - t0)
    res["mpc20_step"] = _stats(times) | {"variables": 20 * lqr.m}
    return res


TARGETS_US = {"online_step_m3": 10.0, "online_step_m20": 20.0,
              "offline_sweep_arm": 20000.0, "offline_sweep_lqr": 5000.0}
PAPER_US = {"online_step_m3": 30.0, "online_step_m20": 200.0,
            "offline_sweep_arm": 60000.0, "offline_sweep_lqr": 90000.0}


def cmd_bench_timing(args) -> int:
    prepare_outputs(args.json)
    res = timing(args.repeats)
    with report_stream(args.json) as stdout:
        print(f"{'what':<20} {'median':>11} {'p99':>11} {'target':>9} {'paper':>9}")
        for k, v in res.items():
            tgt = TARGETS_US.get(k)
            pap = PAPER_US.get(k)
            unit = 1e3 if "sweep" in k else 1.0
            u = "ms" if "sweep" in k else "us"
            f = lambda x: "-" if x is None else f"{x / unit:.3g} {u}"
            print(f"{k:<20} {v['median_us'] / unit:>8.3g} {u} {v['p99_us'] / unit:>8.3g} {u} {f(tgt):>9} {f(pap):>9}")
        if args.json:
            write_json(args.json, {"results": res, "targets_us": TARGETS_US, "paper_us": PAPER_US}, stdout)
    return 0
