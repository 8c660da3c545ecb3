"""`hil bench arm`: the paper's Section VI comparison on the FMU plant, over the wire.

Every method runs as a logged session on the virtual bus (lockstep) against the FMU with
its default "hardware" parameters, using the controller's inexact NOMINAL model: HIL-OC
from u = 0; FF, FB and RTI-MPC from Algorithm 1's model optimum; and the ideal optimum,
Algorithm 1 with the exact model (the FMU's own parameters, TRUE) applied open loop.
Costs are the ground-truth costs of the plant's trajectory (the FMU's own states, which
the controller never sees), normalised as in Fig. 4(j): FF = 100 %, and as % of the
u = 0 trial (HIL-OC's trial 0). Each sensing mode (ideal state, 12-bit encoders with the
alpha-beta velocity estimator) is one column. "unstable" is controller.metrics.diverged
on the best trial's true states; RTI's per-instant phase times go to the JSON.
"""
from __future__ import annotations

import time
from pathlib import Path

from controller.metrics import diverged, growth
from harness.campaign import map_sessions, workers_of
from harness.config import Config, load_config
from harness.log.analyze import open_log
from harness.outputs import Progress, output_file, prepare_outputs, report_stream, write_json
from harness.session import Session
from plants.errors import UserError


class _KeepMethod(Session):
    """A session that keeps its method (RTI's phase times are on its last policy)."""

    method = None

    def _one_trial(self, method, *args, **kwargs):
        self.method = method
        return super()._one_trial(method, *args, **kwargs)


def _truth_states(log, trial: int):
    """The FMU's states (N+1, 6) of one trial from the log, or None."""
    import numpy as np

    rows = {m["j"]: list(m["q"]) + list(m["qd"]) for _, m in log.topic("/plant/truth") if m["trial"] == trial}
    return np.array([rows[j] for j in sorted(rows)], float) if rows else None


def _phase_stats(policy) -> dict | None:
    """p50/p99/max/mean in ms of each RTI phase, and what the feedback QPs needed."""
    import numpy as np
    from collections import Counter

    times = getattr(policy, "phase_times", None)
    if times is None:
        return None
    out = {}
    for phase, t in times.items():
        ms = np.asarray(t, float) * 1e3
        out[phase] = ({"p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
                       "max_ms": float(ms.max()), "mean_ms": float(ms.mean()), "n": len(ms)} if len(ms) else {"n": 0})
    out["feedback_qp"] = dict(Counter(policy.qp_methods))
    out.update(every=policy.every, horizon=policy.horizon, between=policy.between, failures=policy.failures)
    return out


def _run(cfg: Config) -> dict:
    session = _KeepMethod(cfg, out=lambda *_: None)
    res = session.run()
    log = open_log(res.path)
    rows = [t["summary"] for t in log.trials() if t["summary"]]
    accepted = [r for r in rows if r["accepted"]]
    best = min(accepted, key=lambda r: r["cost"])
    out = {"log": str(res.path), "cost": best["cost"], "cost_true": best["cost_true"],
           "trials": len(rows), "per_trial": [(r["cost"], r["cost_true"], r["accepted"], r["alpha"]) for r in rows]}
    X = _truth_states(log, best["trial"])
    out["q_end"] = X[-1, :3].tolist() if X is not None else None
    out["q_path"] = X[::PATH_EVERY, :3].tolist() if X is not None else None
    out["growth"] = growth(X) if X is not None else float("nan")
    out["unstable"] = bool(X is not None and diverged(X))
    phases = _phase_stats(getattr(session.method, "policy", None))
    if phases:
        out["rti_phases"] = phases
    return out


# The HIL-OC rows: the paper's rule (with the arm's h_floor/coupling/alpha0 of [method]),
# the trust-region step, and the trust-region step with the model learned between trials,
# from u = 0 and from the model's optimum.
HILOC_VARIANTS = {
    "HIL-OC (paper)": {"alpha_policy": "paper", "learning": "off"},
    "HIL-OC": {"alpha_policy": "trust", "learning": "off", "mu0": 0.3, "stop_margin": 0.5},
    "HIL-OC + learning": {"alpha_policy": "trust", "learning": "on", "mu0": 0.3, "stop_margin": 0.5},
    # trial 0 at the model's optimum (FF's inputs), trial 1 the optimum of the model learned
    # from it with its feedback (controller.replan), then HIL-OC with learning
    "HIL-OC + learning, from FF, replanned": {"alpha_policy": "trust", "learning": "on", "mu0": 0.3,
                                              "stop_margin": 0.5, "start": "model", "replan": 1},
}


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in label.lower().replace("+", "plus")).strip("-").replace("--", "-")


PATH_EVERY = 20     # steps between the joint-path samples kept for the basin


def path_distance(path, exact) -> float:
    """The basin, as the RMS over time of the joint-space distance [rad] between a method's
    best trial and the exact model's optimum (the "ideal" row), both the FMU's own states:
    near 0 in the optimum's basin. The end pose does not tell (the same end-effector target
    is reached folded either way), and the cost alone does not either (two basins here
    cost 0.0041 and 0.0042, a third 0.0127)."""
    if path is None or exact is None:
        return float("nan")
    import numpy as np
    d = np.asarray(path, float) - np.asarray(exact, float)
    return float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))


def start_label(label: str, counts: float, velocity: float) -> str:
    return f"{label}, start +-{counts:g} counts" + (f" +-{velocity:g} rad/s" if velocity else "")


def trial_stats(per_trial: list, u0: float) -> dict:
    """From (cost, cost_true, accepted, alpha) per trial: trials (initial included) until the
    reference's true cost is 90 % below the u = 0 trial's, and the worst trial's true cost
    over its reference's (the last accepted trial before it)."""
    ref, t90, worst = None, None, 0.0
    for i, (_, ct, acc, _) in enumerate(per_trial):
        if ref is not None and ref > 0:
            worst = max(worst, ct / ref)
        if acc:
            ref = ct
        if t90 is None and ref is not None and ref <= 0.1 * u0:
            t90 = i + 1
    return {"trials_to_90pct": t90, "worst_over_reference": worst}


def run(out: Path, trials: int, sensings: list[str], rti: bool, base: Config | None = None,
        workers: int = 1, scheduler: str | None = None, start_error: float = 0.0,
        start_velocity: float = 0.0) -> dict:
    """Every method per sensing column; with a start error, the HIL-OC rows once more with
    every bench reset landing up to start_error counts (and start_velocity rad/s) from x0."""
    base = base or Config()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    methods = [(label, {"method": {"name": "hiloc", "max_trials": trials, **over}})
               for label, over in HILOC_VARIANTS.items()]
    if start_error or start_velocity:
        methods += [(start_label(label, start_error, start_velocity),
                     {**over, "plant": {"start_error": start_error, "start_velocity": start_velocity}})
                    for label, over in list(methods)]
    hiloc_rows = {label for label, _ in methods}
    methods += [("FF", {"method": {"name": "ff"}}),
               ("FB", {"method": {"name": "fb"}})]
    if rti:
        methods.append(("RTI", {"method": {"name": "rti"}}))
    methods.append(("ideal", {"method": {"name": "ff"}, "model": {"preset": "TRUE"}}))
    progress = Progress(len(methods) * len(sensings), "bench arm")
    result = {"trials": trials, "columns": {}, "start_error": start_error, "start_velocity": start_velocity}
    jobs = []   # (sensing, label, config): all sessions at once on the campaign engine
    for sensing in sensings:
        for label, over in methods:
            sec = {k: dict(v) for k, v in over.items()}
            sec.setdefault("wire", {})["sensing"] = sensing
            sec["output"] = {"dir": str(out), "name": f"{stamp}-{_slug(label)}-{sensing}"}
            sec["output"]["dir"] = str(out)
            jobs.append((sensing, label, base.with_overrides(**sec)))
    runs = map_sessions(_run, [c for _, _, c in jobs], workers=workers, scheduler=scheduler,
                        on_result=lambda i, _: progress.step(f"{jobs[i][1]} ({jobs[i][0]})"))
    for sensing in sensings:
        col = {label: r for (s, label, _), r in zip(jobs, runs) if s == sensing}
        ff = col["FF"]["cost_true"]
        u0 = col["HIL-OC"]["per_trial"][0][1] if "HIL-OC" in col else float("nan")  # u = 0, true
        result.setdefault("u0_cost_true", {})[sensing] = u0
        exact = col["ideal"].get("q_path")
        for label, v in col.items():
            v["pct_of_ff"] = v["cost_true"] / ff * 100
            v["pct_of_u0"] = v["cost_true"] / u0 * 100
            v["path_to_exact_rad"] = path_distance(v.get("q_path"), exact)
            if label in hiloc_rows:
                v.update(trial_stats(v["per_trial"], u0))
        result["columns"][sensing] = col
    return result


def print_table(result: dict) -> None:
    cols = list(result["columns"])
    print("ground-truth cost of the best accepted trial: % of FF, % of the u = 0 trial (cost); "
          "unstable = max_k |x_k| > 10 |x_0|")
    print(f"{'method':<18}" + "".join(f"{c:>40}" for c in cols))
    for label in result["columns"][cols[0]]:
        cells = []
        for c in cols:
            v = result["columns"][c][label]
            flag = " unstable" if v.get("unstable") else ""
            cells.append(f"{v['pct_of_ff']:8.3g} % FF {v.get('pct_of_u0', float('nan')):8.3g} % u0 "
                         f"({v['cost_true']:.4g}){flag}")
        print(f"{label:<18}" + "".join(f"{x:>40}" for x in cells))
    for c in cols:
        ph = result["columns"][c].get("RTI", {}).get("rti_phases")
        if ph:
            f = lambda p: (f"p50 {ph[p]['p50_ms']:.3g} ms p99 {ph[p]['p99_ms']:.3g} ms max {ph[p]['max_ms']:.3g} ms"
                           if ph[p].get("n") else "-")
            print(f"RTI ({c}, every {ph['every']} steps, horizon {ph['horizon']} steps): feedback {f('feedback')}; "
                  f"preparation {f('preparation')}; feedback QPs {ph['feedback_qp']}, failures {ph['failures']}")
    print()
    print("per method and column: the trial at which the true cost is 90 % below the u = 0 trial's "
          "(trials counted from 1, the first included), the worst trial over its reference, and the "
          "basin: the RMS joint distance of the best trial's path from the exact model's optimum's")
    for c in cols:
        col = result["columns"][c]
        width = max(map(len, col))
        print(f"  {c}:")
        for label, v in col.items():
            t90 = v.get("trials_to_90pct")
            worst = v.get("worst_over_reference")
            print(f"    {label:<{width}} {v['pct_of_ff']:8.3g} % FF {v['pct_of_u0']:8.3g} % u0  "
                  f"90 % at {t90 if t90 else '-':>3}  worst {f'{worst:5.2f}x' if worst is not None else '    -'}  "
                  f"path {v['path_to_exact_rad']:.3f} rad from the optimum's")
    e, ev = result.get("start_error", 0.0), result.get("start_velocity", 0.0)
    if e or ev:
        print()
        for c in cols:
            col = result["columns"][c]
            for label in HILOC_VARIANTS:
                moved = start_label(label, e, ev)
                if label in col and moved in col:
                    a, b = col[label]["cost_true"], col[moved]["cost_true"]
                    print(f"{label} ({c}): exact resets {a:.4g}, {moved.split(', ', 1)[1]} {b:.4g} "
                          f"({(b / a - 1) * 100:+.1f} %)")
    for c in cols:
        for label in (k for k in result["columns"][c] if "trials_to_90pct" in result["columns"][c][k]):
            h = result["columns"][c][label]
            seq = " ".join(f"{ct:.3g}{'' if acc else 'x'}" for _, ct, acc, _ in h["per_trial"])
            print(f"{label} ({c}): 90 % below u = 0 after {h.get('trials_to_90pct') or '-'} trials, worst "
                  f"trial {h.get('worst_over_reference', float('nan')):.2f} x its reference; "
                  f"per trial (true cost, x = rejected): {seq}")


def plot(result: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cols = list(result["columns"])
    labels = list(result["columns"][cols[0]])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    w = 0.8 / len(cols)
    for i, c in enumerate(cols):
        vals = [result["columns"][c][m]["pct_of_ff"] for m in labels]
        axes[0].bar(np.arange(len(labels)) + i * w, vals, w, label=c)
    axes[0].set_xticks(np.arange(len(labels)) + w * (len(cols) - 1) / 2, labels)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("cost, % of FF")
    axes[0].set_title("Fig. 4(j): cost by method (ground truth)")
    axes[0].legend()
    for c in cols:
        h = result["columns"][c]["HIL-OC"]["per_trial"]
        line, = axes[1].semilogy(_reference_costs(h), "o-", mfc="none", label=f"HIL-OC ({c})")
        axes[1].axhline(result["columns"][c]["FB"]["cost_true"], ls="--", lw=1, color=line.get_color(),
                        label=f"FB ({c})")
    axes[1].set_xlabel("trial")
    axes[1].set_ylabel("cost (ground truth)")
    axes[1].set_title("HIL-OC cost per trial")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _reference_costs(per_trial: list) -> list[float]:
    """The true cost of the reference (last accepted trial) after each trial."""
    out, ref = [], float("nan")
    for _, ct, acc, _ in per_trial:
        ref = ct if acc else ref
        out.append(ref)
    return out


def plot_trials(result: dict, path: str) -> None:
    """Cost against trial: the HIL-OC variants per sensing column (the reference's true cost
    as a line, every trial's as dots), FB and the exact-model optimum for scale."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = list(result["columns"])
    fig, axes = plt.subplots(1, len(cols), figsize=(6.5 * len(cols), 4.5), squeeze=False, sharey=True)
    colors = {"HIL-OC (paper)": "tab:gray", "HIL-OC": "tab:blue", "HIL-OC + learning": "tab:red",
              "HIL-OC + learning, from FF, replanned": "tab:green"}
    for ax, c in zip(axes[0], cols):
        col = result["columns"][c]
        for label in (k for k in col if k in HILOC_VARIANTS):
            h = col[label]["per_trial"]
            color = colors.get(label)
            ax.semilogy(_reference_costs(h), "-", color=color, label=label)
            ax.semilogy([r[1] for r in h], ".", color=color, ms=4)
        for label, ls in (("FB", "--"), ("ideal", ":")):
            if label in col:
                ax.axhline(col[label]["cost_true"], ls=ls, lw=1, color="k", label=label)
        u0 = result.get("u0_cost_true", {}).get(c)
        if u0:
            ax.axhline(0.1 * u0, ls="-.", lw=0.8, color="tab:green", label="90 % below u = 0")
        ax.set_title(f"arm, {c} sensing: true cost per trial")
        ax.set_xlabel("trial")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("cost (ground truth); dots: every trial")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def trials_plot_path(path: str) -> str:
    p = Path(path)
    return str(p.with_name(p.stem + "_trials" + (p.suffix or ".png")))


def cmd(args) -> int:
    sensings = [s.strip() for s in args.columns.split(",") if s.strip()]
    for s in sensings:
        if s not in ("ideal", "encoders"):
            raise UserError(f"--sensing {args.columns!r}: expected a list of ideal, encoders")

    prepare_outputs(args.json, args.plot)   # before minutes of sessions, not after
    base = load_config(args)
    out = Path(args.out)
    for name, v in (("--start-error", args.start_error), ("--start-velocity", args.start_velocity)):
        if not 0.0 <= v < float("inf"):
            raise UserError(f"{name} {v!r}: expected a finite number >= 0")
    result = run(out, args.trials, sensings, not args.no_rti, base, workers_of(args), getattr(args, "scheduler", None),
                 args.start_error, args.start_velocity)
    with report_stream(args.json) as stdout:
        print_table(result)
        if args.json:
            write_json(args.json, result, stdout)
        if args.plot:
            plot(result, str(output_file(args.plot)))
            plot_trials(result, trials_plot_path(str(output_file(args.plot))))
            print(f"wrote {args.plot} and {trials_plot_path(args.plot)}")
    return 0
