"""What a campaign shows: each point's numbers
from its log, the results table (CSV, Parquet), a summary per method and the report's plots
(`--report DIR`). The campaign file and the engine are harness.campaign."""
from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

from harness.log.analyze import open_log
from harness.methods import label as method_label

COLUMNS = ("point", "repeat", "sample")   # then the axes, then RESULT_COLUMNS
RESULT_COLUMNS = ("method", "status", "error", "trials", "accepted", "rejected", "aborts", "best_cost",
                  "best_cost_true", "first_cost_true", "trials_to_90", "compute_p99_us", "session_s",
                  "wall_s", "worker", "log", "reason")


def _summaries(path: Path) -> list[dict]:
    """The trial summaries of a log, through the MCAP index: only the chunks that hold one,
    only those messages (each chunk's record by record: 20-70x slower); record by record
    through harness.log.analyze if the file was cut (no index)."""
    try:
        return _indexed(path, "/trial/summary")
    except Exception:   # cut, or written otherwise: the reader that follows any file
        return [m for _, m in open_log(path, columns=("final",), truth=False).topic("/trial/summary")]


def _indexed(path: Path, topic: str) -> list[dict]:
    import io
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message, MessageIndex
    import zstandard

    rows = []
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        ids = [c for c, ch in summary.channels.items() if ch.topic == topic]
        for ci in summary.chunk_indexes:
            where = [ci.message_index_offsets[c] for c in ids if c in ci.message_index_offsets]
            if not where:
                continue
            fh.seek(ci.chunk_start_offset + 9)   # past the opcode and the record length
            chunk = Chunk.read(ReadDataStream(fh))
            if chunk.compression not in ("zstd", ""):
                raise ValueError(f"chunk compression {chunk.compression!r}")
            data = io.BytesIO(chunk.data if not chunk.compression else zstandard.ZstdDecompressor()
                              .decompress(chunk.data, max_output_size=chunk.uncompressed_size))
            for offset in where:
                fh.seek(offset + 9)
                for _, pos in MessageIndex.read(ReadDataStream(fh)).records:
                    data.seek(pos + 1)
                    rec = ReadDataStream(data)
                    rows.append(json.loads(Message.read(rec, rec.read8()).data))
    return sorted(rows, key=lambda r: r.get("trial", 0))


def log_metrics(path: Path) -> dict:
    """A point's numbers from its log's trial summaries (best = the accepted trial of lowest
    measured cost, the controller's choice; its true cost beside)."""
    out = {"trials": 0, "accepted": 0, "rejected": 0, "aborts": 0, "best_cost": math.nan,
           "best_cost_true": math.nan, "first_cost_true": math.nan, "trials_to_90": None,
           "compute_p99_us": math.nan, "reason": "", "costs_true": [], "accepted_trials": []}
    rows = _summaries(path) if path.is_file() else []
    if not rows:
        return out
    nan = math.nan   # an aborted trial's summary may carry no costs
    acc = [r for r in rows if r.get("accepted")]
    out.update(trials=len(rows), accepted=len(acc), aborts=sum(bool(r.get("aborted")) for r in rows),
               rejected=sum(not r.get("accepted") and not r.get("aborted") for r in rows),
               compute_p99_us=max(r.get("compute_p99_us", nan) for r in rows), reason=rows[-1].get("reason", ""),
               costs_true=[r.get("cost_true", nan) for r in rows], accepted_trials=[bool(r.get("accepted")) for r in rows])
    if acc:
        best = min(acc, key=lambda r: r["cost"])
        out.update(best_cost=best["cost"], best_cost_true=best.get("cost_true", nan))
    first = out["first_cost_true"] = rows[0].get("cost_true", nan)
    if first == first and not rows[0].get("aborted"):
        best_true = math.inf
        for k, r in enumerate(rows):
            if r.get("accepted"):
                best_true = min(best_true, r.get("cost_true", nan))
            if best_true <= 0.1 * first:
                out["trials_to_90"] = k + 1   # trials run, the first included
                break
    return out


# ---- the results table --------------------------------------------------------------------

def write_results(rows: list[dict], folder: Path, axes=()) -> tuple[Path, Path]:
    """results.csv and results.parquet: one row per point, the scalar columns (the per-trial
    costs are in each point's JSON)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = list(dict.fromkeys([*COLUMNS, *axes, *RESULT_COLUMNS]))
    csv_path, pq_path = folder / "results.csv", folder / "results.parquet"
    tmp = folder / f"results.csv.tmp-{os.getpid()}"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else r.get(k) for k in cols})
    os.replace(tmp, csv_path)   # a reader sees the old table or the whole new one
    tmp = folder / f"results.parquet.tmp-{os.getpid()}"
    pq.write_table(pa.table({c: _arrow_column([r.get(c) for r in rows]) for c in cols}), tmp)
    os.replace(tmp, pq_path)
    return csv_path, pq_path


def _arrow_column(values: list):
    import pyarrow as pa

    real = [v for v in values if v is not None]
    if real and all(isinstance(v, bool) for v in real):
        return pa.array(values, pa.bool_())
    if real and all(isinstance(v, int) and not isinstance(v, bool) for v in real):
        return pa.array(values, pa.int64())
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in real):
        return pa.array([None if v is None else float(v) for v in values], pa.float64())
    return pa.array([None if v is None else v if isinstance(v, str) else json.dumps(v) for v in values],
                    pa.string())


# ---- the summary and the plots --------------------------------------------------------------

def _cost(r: dict) -> float:
    """The best trial's true cost; its measured cost where there is no ground truth (a real arm)."""
    c = r.get("best_cost_true", math.nan)
    return c if c == c else r.get("best_cost", math.nan)


def _by_method(rows: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in rows:
        out.setdefault(r["method"], []).append(r)
    return out


def _q(values: list[float], q: float) -> float:
    import numpy as np
    v = [x for x in values if x == x]
    return float(np.quantile(v, q)) if v else math.nan


def print_summary(rows: list[dict], total: int) -> None:
    bad = [r for r in rows if r["status"] != "ok"]
    print(f"{len(rows)} of {total} points have results, {len(bad)} failed or aborted")
    print(f"{'method':<8} {'points':>6} {'failed':>6}  {'best true cost: median [p10, p90]':>36}  "
          f"{'trials to 90 %: median (reached)':>32}")
    for m, rs in _by_method(rows).items():
        ok = [r for r in rs if r["status"] == "ok"]
        c = [_cost(r) for r in ok]
        t = [r["trials_to_90"] for r in ok if r["trials_to_90"] is not None]
        cost = f"{_q(c, 0.5):.4g} [{_q(c, 0.1):.4g}, {_q(c, 0.9):.4g}]" if c else "-"
        tt = f"{_q(t, 0.5):.3g} ({len(t)}/{len(ok)})" if t else f"- (0/{len(ok)})"
        print(f"{method_label(m):<8} {len(rs):>6} {len(rs) - len(ok):>6}  {cost:>36}  {tt:>32}")
    for r in bad[:5]:
        print(f"  {r['point']} {r['method']} {r['status']}: {r.get('error') or r.get('reason')}")
    if len(bad) > 5:
        print(f"  ... and {len(bad) - 5} more (status, error in results.csv)")


def plot(rows: list[dict], camp, out_dir: str | Path) -> list[Path]:
    """campaign_<name>.png: (a) the best true cost per method across the variants, (b) the
    true cost per trial, (c) the share of points 90 % below their first trial, by trial."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ok = [r for r in rows if r["status"] == "ok"]
    methods = _by_method(ok)
    variants = [a for a in camp.grid if a != "method.name"]
    colors = {m: plt.cm.tab10(i) for i, m in enumerate(methods)}
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.8))
    # (a): one box per method, one group per combination of the other grid axes
    groups = sorted({tuple(r.get(a) for a in variants) for r in ok}, key=str)
    width = 0.8 / max(len(methods), 1)
    rng = np.random.default_rng(0)
    for i, (m, rs) in enumerate(methods.items()):
        for g, key in enumerate(groups):
            c = [_cost(r) for r in rs if tuple(r.get(a) for a in variants) == key and _cost(r) == _cost(r)]
            if not c:
                continue
            x = g + (i - (len(methods) - 1) / 2) * width
            ax[0].boxplot([c], positions=[x], widths=width * 0.8, showfliers=False,
                          medianprops={"color": colors[m]})
            ax[0].plot(x + rng.uniform(-0.25, 0.25, len(c)) * width, c, "o", ms=3, mfc="none",
                       color=colors[m], label=method_label(m) if g == 0 else None)
    if variants:
        ax[0].set_xticks(range(len(groups)), [", ".join(f"{a.split('.')[-1]}={v:g}" if isinstance(v, float)
                                                        else f"{a.split('.')[-1]}={v}" for a, v in zip(variants, k))
                                              for k in groups])
    else:   # one group: a tick per method, under its box
        ax[0].set_xticks([(i - (len(methods) - 1) / 2) * width for i in range(len(methods))],
                         [method_label(m) for m in methods])
    ax[0].set_yscale("log")
    ax[0].set_ylabel("best trial's true cost")
    ax[0].set_title(f"best cost per method ({len(ok)} points)")
    ax[0].legend(fontsize=8)
    # (b): every point's true cost per trial; one-trial methods as their median and spread
    for m, rs in methods.items():
        curves = [r.get("costs_true") or [] for r in rs]
        if max((len(c) for c in curves), default=0) > 1:
            for c in curves:
                ax[1].semilogy(range(1, len(c) + 1), c, color=colors[m], lw=0.6, alpha=0.35)
            n = max(len(c) for c in curves)
            med = [_q([c[k] for c in curves if len(c) > k], 0.5) for k in range(n)]
            ax[1].semilogy(range(1, n + 1), med, color=colors[m], lw=2, label=f"{method_label(m)} (median)")
        else:
            c = [_cost(r) for r in rs]
            ax[1].axhline(_q(c, 0.5), color=colors[m], ls="--", label=f"{method_label(m)} (median, one trial)")
            ax[1].axhspan(_q(c, 0.1), _q(c, 0.9), color=colors[m], alpha=0.12)
    ax[1].set_xlabel("trial")
    ax[1].set_ylabel("true cost")
    ax[1].set_title("true cost per trial (band: p10-p90)")
    ax[1].legend(fontsize=8)
    # (c): trials-to-threshold, for the methods that iterate
    drawn = reached = 0
    for m, rs in methods.items():
        n = max((r["trials"] for r in rs), default=1)
        if n < 2:
            continue
        t = sorted(r["trials_to_90"] for r in rs if r["trials_to_90"] is not None)
        xs = np.arange(1, n + 1)
        share = [sum(v <= x for v in t) / len(rs) for x in xs]
        ax[2].step(xs, share, where="post", color=colors[m],
                   label=f"{method_label(m)} ({len(t)}/{len(rs)} reach it)")
        drawn, reached = drawn + 1, reached + len(t)
    if not reached:   # a flat line at 0 would look like a plotting fault
        ax[2].text(0.5, 0.5, "no point of an iterating method got 90 % below its first trial"
                   if drawn else "no method here iterates (one trial each)",
                   transform=ax[2].transAxes, ha="center", va="center", wrap=True, fontsize=9)
    ax[2].set_ylim(-0.02, 1.02)
    for a in ax[1:]:
        a.xaxis.get_major_locator().set_params(integer=True)
    ax[2].set_xlabel("trials run")
    ax[2].set_ylabel("share of points")
    ax[2].set_title("90 % below the first trial's true cost")
    if drawn:
        ax[2].legend(fontsize=8)
    fig.suptitle(f"campaign {camp.name}")
    fig.tight_layout()
    path = out / f"campaign_{camp.name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
