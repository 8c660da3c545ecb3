"""The figures of session logs: one session in the style of the paper's Fig. 3 with the step
timing beside it (`hil analyze --plot`), and several sessions side by side (`hil compare`).

Trials are drawn in a colour ramp by trial number (a colour bar says which is which), the
best accepted trial in black, the desired path dashed on top, the torque box as labelled
lines; a figure names which trial it calls the best and says when the last one was rejected.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.log.analyze import arm_problem, open_log, summarize
from plants.errors import UserError

RAMP = "viridis"


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _ramp(plt, fig, axes, trials):
    """A colour per trial number and one colour bar for the panels `axes`."""
    import matplotlib as mpl
    lo, hi = trials[0]["trial"], max(trials[-1]["trial"], trials[0]["trial"] + 1)
    norm = mpl.colors.Normalize(lo, hi)
    cmap = plt.get_cmap(RAMP)
    bar = fig.colorbar(mpl.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes, shrink=0.9, pad=0.01)
    bar.set_label("trial")
    return lambda k: cmap(norm(k))


def _ee(prob, log, t) -> np.ndarray:
    """The end effector's path of trial t: from the ground truth when logged, else measured."""
    rows = log.truth.get(t["trial"])
    q = np.array(rows["q"]) if rows is not None else t["X"][:, :3]
    return prob.kinematics.ee(q)


def plot_session(log, out_dir: str | Path) -> list[Path]:
    """session.png: (a) cost per trial, accepted and rejected; (b, c) x_E and y_E of every
    trial against the desired path; (d-f) the three torques in their box. compute_hist.png:
    the step's compute time and the policy's share of it, on log axes, against the period."""
    plt = _pyplot()
    trials = [t for t in log.trials() if t["complete"]]
    cut = f" (the file was cut short: {log.recovered})" if log.truncated else ""
    if not trials:
        raise UserError(f"{log.path}: no complete trial to plot{cut}")
    if "config" not in log.metadata:
        raise UserError(f"{log.path}: no session configuration in the log, nothing to plot{cut}")
    _, prob = arm_problem(log)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    accepted = [t for t in trials if t["summary"].get("accepted")]
    best = min(accepted or trials, key=lambda t: t["summary"]["cost"])
    best_name = f"best accepted (trial {best['trial']})" if accepted else f"best (trial {best['trial']})"
    last = trials[-1]
    t_grid = np.arange(prob.N + 1) * prob.dt

    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5), layout="constrained")
    colour = _ramp(plt, fig, axes[:, 1:], trials)
    ax = axes[0, 0]
    ks = [t["trial"] for t in trials]
    ax.semilogy(ks, [t["summary"]["cost"] for t in trials], "-", color="0.6", lw=1)
    ax.semilogy([t["trial"] for t in accepted], [t["summary"]["cost"] for t in accepted], "o", color="k",
                mfc="none", label="accepted")
    rej = [t for t in trials if not t["summary"].get("accepted")]
    if rej:
        ax.semilogy([t["trial"] for t in rej], [t["summary"]["cost"] for t in rej], "rx", label="rejected")
    ax.semilogy([best["trial"]], [best["summary"]["cost"]], "k*", ms=12, label=best_name)
    ax.set_xlabel("trial")
    ax.set_ylabel("cost (measured)")
    ax.set_title("(a) cost per trial")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.legend(fontsize=8)
    for col, (i, lab) in enumerate(((0, "x_E [m]"), (1, "y_E [m]")), start=1):
        ax = axes[0, col]
        for t in trials:
            if t is not best:
                ee = _ee(prob, log, t)[:, i]
                ax.plot(t_grid[: len(ee)], ee, color=colour(t["trial"]), lw=0.8)
        ee = _ee(prob, log, best)[:, i]
        ax.plot(t_grid[: len(ee)], ee, "k", lw=2, label=best_name)
        ax.plot(t_grid[:-1], prob.r_des[:, i], "--", color="tab:red", lw=1.5, zorder=5, label="desired")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(lab)
        ax.set_title(f"({'bc'[col - 1]}) end effector {lab[:3]}")
        ax.legend(fontsize=8)
    for i in range(3):
        ax = axes[1, i]
        for t in trials:
            if t is not best:
                ax.plot(t_grid[:-1], t["U"][:, i], color=colour(t["trial"]), lw=0.6)
        ax.plot(t_grid[:-1], best["U"][:, i], "k", lw=1.5, label=best_name)
        ax.axhline(prob.hi[i], color="tab:red", ls=":", lw=1.2,
                   label=f"torque box +-{prob.hi[i]:g} N m")
        ax.axhline(prob.lo[i], color="tab:red", ls=":", lw=1.2)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"u{i + 1} [N m]")
        ax.set_title(f"({'def'[i]}) motor torque {i + 1}")
        if i == 0:
            ax.legend(fontsize=8, loc="lower right")
    tail = "" if last["summary"].get("accepted") or last is best else f"; the last, trial {last['trial']}, was rejected"
    fig.suptitle(f"{log.path.name}: {len(trials)} trials, {best_name} cost {best['summary']['cost']:.4g}{tail}"
                 + (" (file cut short: the complete trials)" if log.truncated else ""))
    paths = [out / "session.png"]
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    steps = [t["steps"][~t["steps"]["final"].astype(bool)] for t in trials]
    comp = np.concatenate([s["compute_us"] for s in steps])
    pol = np.concatenate([s["policy_us"] for s in steps]) if "policy_us" in steps[0].dtype.names else np.zeros(0)
    comp, pol = comp[np.isfinite(comp) & (comp > 0)], pol[np.isfinite(pol) & (pol > 0)]
    fig, ax = plt.subplots(figsize=(7, 4.8), layout="constrained")
    period_us = prob.dt * 1e6
    lo = max(min(comp.min(), pol.min() if len(pol) else comp.min()) * 0.8, 0.1)
    bins = np.geomspace(lo, max(comp.max(), period_us) * 1.25, 80)
    ax.hist(comp, bins=bins, color="0.3", label=f"step (measurement in to setpoint out): p50 {np.median(comp):.1f} us, "
            f"p99 {np.percentile(comp, 99):.1f} us, max {comp.max():.0f} us")
    if len(pol):
        ax.hist(pol, bins=bins, color="tab:blue", alpha=0.6,
                label=f"of it the policy (the QP): p50 {np.median(pol):.1f} us, p99 {np.percentile(pol, 99):.1f} us")
    ax.axvline(period_us, color="tab:red", ls="--", label=f"deadline: the period, {period_us:g} us")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("compute per step [us]")
    ax.set_ylabel("steps")
    ax.set_title(f"{log.path.name}: compute per step, {len(comp)} steps of {len(trials)} trials")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", fontsize=7)
    paths.append(out / "compute_hist.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    if "/arm/transforms" in log.encodings:
        paths.append(plot_arm(log, out))
    return paths


def compare(paths: list[str], plot: str | None = None) -> list[dict]:
    """A cost table of several session logs (best against FF's when one is FF), and with
    `plot` a figure: cost per trial of each, and each best accepted trial's end effector
    against the desired path."""
    rows, bests = [], []
    for p in paths:
        log = open_log(p)
        s = summarize(log)
        rows.append({"file": p, "method": s["method"], "trials": len(s["trials"]),
                     "first": s["first_cost"], "best": s["best_cost"],
                     "best_true": min((r["cost_true"] for r in s["trials"] if r.get("accepted")
                                       and r.get("cost_true") is not None), default=float("nan"))})
        trials = [t for t in log.trials() if t["complete"]]
        if trials and "config" in log.metadata:
            acc = [t for t in trials if t["summary"].get("accepted")] or trials
            bests.append((p, s["method"], trials, min(acc, key=lambda t: t["summary"]["cost"]), log))
    ref = next((r["best"] for r in rows if r["method"] == "ff"), None)
    print(f"{'file':<40} {'method':>7} {'trials':>6} {'first':>10} {'best':>10} {'best (true)':>11}"
          + ("  % of FF" if ref else ""))
    for r in rows:
        pct = f"  {r['best'] / ref * 100:7.2f}" if ref else ""
        print(f"{Path(r['file']).name:<40} {r['method']:>7} {r['trials']:>6} {r['first']:10.5g} "
              f"{r['best']:10.5g} {r['best_true']:11.5g}{pct}")
    if plot and not bests:
        raise UserError(f"--plot {plot}: no complete trial in {', '.join(map(str, paths))} to plot")
    if plot:
        _compare_plot(bests, plot)
        print(f"wrote {plot}")
    return rows


def _compare_plot(bests, plot: str) -> None:
    plt = _pyplot()
    Path(plot).parent.mkdir(parents=True, exist_ok=True)   # a missing folder is made
    _, prob = arm_problem(bests[0][4])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), layout="constrained")
    t = np.arange(prob.N + 1) * prob.dt
    for n, (p, meth, trials, best, log) in enumerate(bests):
        c = plt.get_cmap("tab10")(n % 10)
        label = f"{meth} ({Path(p).stem})"
        ks = [tr["trial"] for tr in trials]
        axes[0].semilogy(ks, [tr["summary"]["cost"] for tr in trials], "o-", color=c, ms=3, mfc="none", label=label)
        ee = _ee(prob, log, best)
        for i in range(2):
            axes[i + 1].plot(t[: len(ee)], ee[:, i], color=c)
    axes[0].set_xlabel("trial")
    axes[0].set_ylabel("cost (measured)")
    axes[0].set_title("cost per trial")
    axes[0].xaxis.get_major_locator().set_params(integer=True)
    for i in range(2):
        axes[i + 1].plot(t[:-1], prob.r_des[:, i], "--", color="k", lw=1.2, zorder=5)
        axes[i + 1].set_xlabel("t [s]")
        axes[i + 1].set_ylabel("xy"[i] + "_E [m]")
        axes[i + 1].set_title(f"{'xy'[i]}_E of each best accepted trial")
    handles, labels = axes[0].get_legend_handles_labels()
    handles.append(plt.Line2D([], [], ls="--", color="k"))
    labels.append("desired")
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 4), fontsize=8)
    fig.suptitle(f"{len(bests)} sessions compared")
    fig.savefig(plot, dpi=110)
    plt.close(fig)


def plot_arm(log, out_dir: str | Path) -> Path:
    """arm.png: the arm as the log's Foxglove channels draw it (harness/log/viewer.py),
    rendered here from those messages alone: the links at a few instants of the best
    accepted trial (composed from /arm/transforms), the true arm ghosted, the desired and
    the best path from /arm/scene. What Foxglove's 3D panel shows, for a README."""
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    plt = _pyplot()
    poses = {"/arm/transforms": {}, "/arm/true/transforms": {}}
    lines = {}
    for topic, t, raw in log.raw_records():
        if topic in poses:
            poses[topic][t] = FrameTransforms.FromString(raw)
        elif topic == "/arm/scene":
            for e in SceneUpdate.FromString(raw).entities:
                for ln in e.lines:
                    lines[e.id] = np.array([[p.x, p.y] for p in ln.points])
    if not poses["/arm/transforms"]:
        raise UserError(f"{log.path}: no /arm/transforms (a log from before the 3D arm was logged)")
    trials = [t for t in log.trials() if t["complete"]]
    acc = [t for t in trials if t["summary"].get("accepted")] or trials
    best = min(acc, key=lambda t: t["summary"]["cost"]) if acc else None
    times = sorted(poses["/arm/transforms"])
    if best is not None and len(best["steps"]):
        lo, hi = best["steps"]["_log_time"].min(), best["steps"]["_log_time"].max()
        times = [t for t in times if lo <= t <= hi] or times
    fig, ax = plt.subplots(figsize=(6.5, 6), layout="constrained")
    picks = [times[i] for i in np.linspace(0, len(times) - 1, 6).round().astype(int)]
    cmap = plt.get_cmap(RAMP)
    for n, t in enumerate(picks):
        for topic, style in (("/arm/true/transforms", dict(color="0.6", alpha=0.5, lw=7)),
                             ("/arm/transforms", dict(color=cmap(n / max(len(picks) - 1, 1)), lw=3))):
            msg = poses[topic].get(t)
            if msg is None:
                continue
            pos, ang, pts = np.zeros(2), 0.0, [np.zeros(2)]
            for tf in msg.transforms:
                pos = pos + np.array([np.cos(ang), np.sin(ang)]) * tf.translation.x
                ang += 2 * np.arctan2(tf.rotation.z, tf.rotation.w)
                pts.append(pos)
            pts = np.array(pts)
            ax.plot(pts[:, 0], pts[:, 1], "-o", ms=3, solid_capstyle="round", **style)
    if "desired path" in lines:
        ax.plot(*lines["desired path"].T, "--", color="tab:red", lw=1.5, label="desired path")
    if "best trial path" in lines:
        ax.plot(*lines["best trial path"].T, color="k", lw=1.2, label="best accepted trial's path")
    ax.plot([], [], color=cmap(0.5), lw=3, label="the arm (measured), 6 instants of the best trial")
    if poses["/arm/true/transforms"]:
        ax.plot([], [], color="0.6", alpha=0.5, lw=7, label="the true arm (ground truth)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title(f"{log.path.name}: the arm from its Foxglove channels\n(rendered by hil analyze --plot; "
                 "Foxglove's 3D panel draws the same messages)", fontsize=9)
    path = Path(out_dir) / "arm.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
