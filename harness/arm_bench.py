"""`hil bench arm`: the paper's Section VI comparison on the FMU plant, over the wire.

Every method runs as a logged session on the virtual bus (lockstep) against the FMU with
its default "hardware" parameters, using the controller's inexact NOMINAL model: HIL-OC
from u = 0; FF, FB and RTI-MPC from Algorithm 1's model optimum; and the ideal optimum,
Algorithm 1 with the exact model (the FMU's own parameters, TRUE) applied open loop.
Costs are the ground-truth costs of the plant's trajectory (the FMU's own states, which
the controller never sees), normalised as in Fig. 4(j): FF = 100 %. Each sensing mode
(ideal state, 12-bit encoders with the alpha-beta velocity estimator) is one column.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from harness.bench import Progress
from harness.config import Config
from harness.session import Session


def _run(cfg: Config, label: str, progress: Progress):
    res = Session(cfg, out=lambda *_: None).run()
    progress.step(label)
    from harness.analyze import open_log
    log = open_log(res.path)
    rows = [t["summary"] for t in log.trials() if t["summary"]]
    accepted = [r for r in rows if r["accepted"]]
    best = min(accepted, key=lambda r: r["cost"])
    return {"log": str(res.path), "cost": best["cost"], "cost_true": best["cost_true"],
            "trials": len(rows), "per_trial": [(r["cost"], r["cost_true"], r["accepted"], r["alpha"]) for r in rows]}


def run(out: Path, trials: int, sensings: list[str], rti: bool, base: Config | None = None) -> dict:
    base = base or Config()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    methods = [("HIL-OC", {"method": {"name": "hiloc", "max_trials": trials}}),
               ("FF", {"method": {"name": "ff"}}),
               ("FB", {"method": {"name": "fb"}})]
    if rti:
        methods.append(("RTI", {"method": {"name": "rti"}}))
    methods.append(("ideal", {"method": {"name": "ff"}, "model": {"preset": "TRUE"}}))
    progress = Progress(len(methods) * len(sensings), "bench arm")
    result = {"trials": trials, "columns": {}}
    for sensing in sensings:
        col = {}
        for label, over in methods:
            sec = {k: dict(v) for k, v in over.items()}
            sec.setdefault("wire", {})["sensing"] = sensing
            sec["output"] = {"dir": str(out), "name": f"{stamp}-{label.lower()}-{sensing}"}
            sec["output"]["dir"] = str(out)
            cfg = base.with_overrides(**sec)
            col[label] = _run(cfg, f"{label} ({sensing})", progress)
        ff = col["FF"]["cost_true"]
        for v in col.values():
            v["pct_of_ff"] = v["cost_true"] / ff * 100
        result["columns"][sensing] = col
    return result


def print_table(result: dict) -> None:
    cols = list(result["columns"])
    print("ground-truth cost of the best accepted trial, % of FF (cost)")
    print(f"{'method':<8}" + "".join(f"{c:>28}" for c in cols))
    for label in result["columns"][cols[0]]:
        cells = []
        for c in cols:
            v = result["columns"][c][label]
            cells.append(f"{v['pct_of_ff']:9.3g} % ({v['cost_true']:.4g})")
        print(f"{label:<8}" + "".join(f"{x:>28}" for x in cells))
    for c in cols:
        h = result["columns"][c]["HIL-OC"]
        seq = " ".join(f"{ct:.3g}{'' if acc else 'x'}" for _, ct, acc, _ in h["per_trial"])
        print(f"HIL-OC per trial ({c}, true cost, x = rejected): {seq}")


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
        line, = axes[1].semilogy([r[1] for r in h], "o-", mfc="none", label=f"HIL-OC ({c})")
        axes[1].axhline(result["columns"][c]["FB"]["cost_true"], ls="--", lw=1, color=line.get_color(),
                        label=f"FB ({c})")
    axes[1].set_xlabel("trial")
    axes[1].set_ylabel("cost (ground truth)")
    axes[1].set_title("HIL-OC cost per trial")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd(args) -> int:
    from harness.config import load_config
    from plants.errors import UserError

    sensings = [s.strip() for s in args.columns.split(",") if s.strip()]
    for s in sensings:
        if s not in ("ideal", "encoders"):
            raise UserError(f"--sensing {args.columns!r}: expected a list of ideal, encoders")
    base = load_config(args)
    out = Path(args.out)
    result = run(out, args.trials, sensings, not args.no_rti, base)
    print_table(result)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)
        print(f"wrote {args.json}")
    if args.plot:
        plot(result, args.plot)
        print(f"wrote {args.plot}")
    return 0
