"""Campaigns on Dask distributed (harness.campaign): points, results, resume, failures, rigs,
an external scheduler. Short sessions (T = 0.1 s, 2 trials); everything on 127.0.0.1."""
from __future__ import annotations

import csv
import io
import itertools
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness import campaign_report
from harness.log.analyze import open_log
from harness.campaign import load_campaign, run_campaign
from plants.errors import UserError

HIL = [sys.executable, "-m", "harness.cli"]
DASK = [sys.executable, "-m", "distributed.cli.dask_scheduler"], [sys.executable, "-m", "distributed.cli.dask_worker"]
SHORT = '[set]\n"task.T" = 0.1\n"method.max_trials" = 2\n'


def campaign_file(tmp_path: Path, body: str, name: str = "c") -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(f'[campaign]\nname = "{name}"\n' + SHORT + body)
    return p


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded worker processes on loopback, shared by the tests that bring no
    cluster of their own."""
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                      scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"}) as c:
        yield c


def from_log(path: str) -> dict:
    """The independent truth: the log's own trial summaries, read record by record."""
    rows = [t["summary"] for t in open_log(path).trials() if t["summary"]]
    acc = [r for r in rows if r["accepted"]]
    return {"trials": len(rows), "best_cost": min(r["cost"] for r in acc),
            "best_cost_true": min(acc, key=lambda r: r["cost"])["cost_true"], "done": rows[-1]["done"]}


def test_four_points_on_a_local_cluster_of_two_workers(tmp_path):
    f = campaign_file(tmp_path, '[grid]\n"method.name" = ["hiloc", "fb"]\n"plant.params.m_ee" = [0.1, 0.2]\n')
    camp = load_campaign(f, tmp_path / "out")
    rows = run_campaign(camp, workers=2, dashboard=None, stream=io.StringIO())
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    assert sorted((r["method.name"], r["plant.params.m_ee"]) for r in rows) == \
        sorted(itertools.product(["hiloc", "fb"], [0.1, 0.2]))
    logs = sorted((tmp_path / "out" / "c").glob("*.mcap"))
    assert sorted(r["log"] for r in rows) == [str(p) for p in logs] and len(logs) == 4
    for r in rows:
        truth = from_log(r["log"])
        assert truth["done"] and r["trials"] == truth["trials"]
        assert r["best_cost"] == truth["best_cost"] and r["best_cost_true"] == truth["best_cost_true"]
        assert r["method"] == r["method.name"] and r["worker"].startswith("tcp://127.0.0.1:")
        # each session on a bus channel of its own, and the plant got the point's parameter
        cfg = open_log(r["log"]).metadata["config"]["toml"]
        assert f'bus = "virtual:campaign-{r["point"]}"' in cfg and f"m_ee = {r['plant.params.m_ee']}" in cfg
    table = list(csv.DictReader(open(camp.folder / "results.csv")))
    import pyarrow.parquet as pq
    par = pq.read_table(camp.folder / "results.parquet").to_pylist()
    for got in (table, par):
        assert [g["point"] for g in got] == [r["point"] for r in rows]
        assert [float(g["best_cost_true"]) for g in got] == [r["best_cost_true"] for r in rows]


def test_a_rerun_runs_only_the_point_without_a_result(tmp_path, cluster):
    f = campaign_file(tmp_path, '[grid]\n"plant.params.m_ee" = [0.1, 0.2, 0.3]\n')
    camp = load_campaign(f, tmp_path / "out")
    first = run_campaign(camp, scheduler=cluster.scheduler_address, stream=io.StringIO())
    assert [r["status"] for r in first] == ["ok"] * 3
    # interrupted mid-session: no result, a log cut in the middle
    lost = camp.points[1]
    lost.result.unlink()
    data = lost.log.read_bytes()
    lost.log.write_bytes(data[: len(data) // 2])
    # the numbers of a cut log (no index): what it holds, read record by record
    cut = campaign_report.log_metrics(lost.log)
    assert cut["trials"] == len([t for t in open_log(lost.log).trials() if t["summary"]]) < 2
    kept = {p.name: p.log.stat().st_mtime_ns for p in camp.points if p is not lost}
    err = io.StringIO()
    again = run_campaign(load_campaign(f, tmp_path / "out"), scheduler=cluster.scheduler_address, stream=err)
    assert "3 points, 2 with results, 1 to run" in err.getvalue()
    finished = [line for line in err.getvalue().splitlines() if "done," in line]
    assert len(finished) == 1 and lost.name in finished[0]
    assert {p.name: p.log.stat().st_mtime_ns for p in camp.points if p is not lost} == kept
    assert from_log(lost.log)["done"]
    assert [r["best_cost_true"] for r in again] == [r["best_cost_true"] for r in first]
    # nothing left to do: no session runs, the table is rewritten from the results
    err = io.StringIO()
    run_campaign(load_campaign(f, tmp_path / "out"), scheduler=cluster.scheduler_address, stream=err)
    assert "0 to run" in err.getvalue() and "engine:" not in err.getvalue()


def test_a_failing_point_is_recorded_and_the_campaign_finishes(tmp_path, cluster):
    bad = tmp_path / "broken.fmu"
    bad.write_bytes(b"not a zip file")   # passes the up-front check (a file), fails when loaded
    f = campaign_file(tmp_path, f'[grid]\n"plant.fmu" = ["", "{bad}"]\n')
    rows = run_campaign(load_campaign(f, tmp_path / "out"), scheduler=cluster.scheduler_address,
                        stream=io.StringIO())
    good, failed = rows
    assert good["status"] == "ok" and good["error"] == ""
    assert failed["status"] == "error" and "zip" in failed["error"].lower()
    assert failed["trials"] == 0 and math.isnan(failed["best_cost"])
    assert json.loads(load_campaign(f, tmp_path / "out").points[1].result.read_text())["status"] == "error"


def test_a_rig_point_runs_only_on_the_worker_holding_the_rig(tmp_path):
    from distributed import Client, Nanny, Scheduler, SpecCluster

    # no such interface here: the session fails as it opens the bus, after being placed
    f = campaign_file(tmp_path, '[grid]\n"wire.bus" = ["socketcan:x"]\n"plant.params.m_ee" = [0.1, 0.2, 0.3]\n')
    camp = load_campaign(f, tmp_path / "out")
    assert {p.rig for p in camp.points} == {"rig-socketcan-x"}
    opts = {"nthreads": 1, "host": "127.0.0.1", "dashboard": False}
    spec = {"plain-a": {"cls": Nanny, "options": opts}, "plain-b": {"cls": Nanny, "options": opts},
            "rig": {"cls": Nanny, "options": {**opts, "resources": {"rig-socketcan-x": 1}}}}
    with SpecCluster(workers=spec, scheduler={"cls": Scheduler, "options": {
            "host": "127.0.0.1", "dashboard": False, "dashboard_address": "127.0.0.1:0"}}) as c, Client(c) as client:
        rig = [a for a, w in client.scheduler_info()["workers"].items() if w["resources"]]
        rows = run_campaign(camp, scheduler=c.scheduler_address, stream=io.StringIO())
    assert len(rig) == 1
    assert [r["worker"] for r in rows] == rig * 3
    assert all(r["status"] == "error" and "socketcan:x" in r["error"] for r in rows)
    # a local cluster of the campaign's own: the first worker holds the rig
    rows = run_campaign(camp, workers=2, fresh=True, dashboard=None, stream=io.StringIO())
    assert len({r["worker"] for r in rows}) == 1


def _wait_for(predicate, what: str, timeout: float = 120.0):
    end = time.monotonic() + timeout   # a bound on a hang, not a performance claim
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.2)


def test_a_campaign_on_a_scheduler_and_worker_started_as_processes(tmp_path):
    from distributed import Client

    sched_file = tmp_path / "scheduler.json"
    logs = tmp_path / "dask.log"
    with open(logs, "w") as log:
        sched = subprocess.Popen([*DASK[0], "--host", "127.0.0.1", "--port", "0", "--scheduler-file",
                                  str(sched_file), "--dashboard-address", "127.0.0.1:0"], stdout=log, stderr=log)
        worker = None
        try:
            _wait_for(sched_file.is_file, "the scheduler file")
            worker = subprocess.Popen([*DASK[1], "--scheduler-file", str(sched_file), "--nthreads", "1",
                                       "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0"],
                                      stdout=log, stderr=log, cwd=tmp_path)
            with Client(scheduler_file=str(sched_file), timeout="30s") as client:
                _wait_for(lambda: client.scheduler_info()["workers"], "the worker")
                address = list(client.scheduler_info()["workers"])
            f = campaign_file(tmp_path, '[grid]\n"plant.params.m_ee" = [0.1, 0.2]\n')
            r = subprocess.run([*HIL, "campaign", str(f), "--scheduler", str(sched_file), "--out",
                                str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
        finally:
            for p in (worker, sched):
                if p is not None:
                    p.terminate()
                    p.wait(timeout=30)
    assert r.returncode == 0, r.stderr + logs.read_text()
    assert "engine: cluster tcp://127.0.0.1:" in r.stderr
    rows = list(csv.DictReader(open(tmp_path / "out" / "c" / "results.csv")))
    assert [row["worker"] for row in rows] == address * 2 and {row["status"] for row in rows} == {"ok"}
    for row in rows:
        assert float(row["best_cost"]) == from_log(row["log"])["best_cost"]


def test_bench_lqr_on_the_engine_gives_what_it_gives_in_process(cluster):
    from harness.bench.lqr import LQRSetup, run_lqr_bench

    setup = LQRSetup(n=3, max_trials=3)
    here = run_lqr_bench(setup, [0.1, 0.2], 1)
    there = run_lqr_bench(setup, [0.1, 0.2], 2, scheduler=cluster.scheduler_address)
    assert json.dumps(there, default=float) == json.dumps(here, default=float)


@pytest.mark.parametrize("body, message", [
    ('[grid]\n"task.X" = [1]\n', "[grid] task.X: unknown field"),
    ('[grid]\n"plant.params.m_ee" = [0.1, -1]\n', "[grid] plant.params.m_ee = -1: "),
    ('[sample]\nsamples = 3\n"plant.params.k2" = { normal = [0.0, 1.0] }\n', "[sample] plant.params.k2 (draw"),
    ('[sample]\nsamples = 3\n"plant.params.k2" = { gauss = [0.0, 1.0] }\n', "[sample] plant.params.k2: expected {"),
    ('[sample]\nsamples = 0\n"plant.params.k2" = { uniform = [0.0, 1.0] }\n', "[sample] samples: expected an integer"),
    ('[grid]\n"wire.bus" = ["nonsense:x"]\n', "[grid] wire.bus = 'nonsense:x': bus spec"),
    ('[grid]\n"method.name" = ["fb", "fb"]\n', "the same configuration"),
])
def test_bad_campaigns_are_one_line_errors_naming_file_table_and_key(tmp_path, body, message):
    f = campaign_file(tmp_path, body)
    with pytest.raises(UserError) as exc:
        load_campaign(f, tmp_path / "out")
    assert str(exc.value).startswith(f"campaign {f} ") and message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_samples_are_seeded_and_crossed_with_the_grid(tmp_path):
    import numpy as np

    body = ('[grid]\n"method.name" = ["hiloc", "fb"]\n[sample]\nsamples = 3\nseed = 7\n'
            '"plant.params.b1" = { uniform = [0.0, 0.01] }\nplant.params.k2 = { normal = [0.004, 0.0001] }\n')
    pts = load_campaign(campaign_file(tmp_path, body), tmp_path / "out").points
    rng = np.random.default_rng(7)
    draws = [(rng.uniform(0.0, 0.01), rng.normal(0.004, 0.0001)) for _ in range(3)]
    assert [(p.sample, p.axes["method.name"]) for p in pts] == [(s, m) for s in range(3) for m in ("hiloc", "fb")]
    for p in pts:
        b1, k2 = draws[p.sample]
        assert p.config.plant.params == {"b1": b1, "k2": k2}
    assert len({p.name for p in pts}) == 6   # file names differ, and stay the same when loaded again
    assert [p.name for p in pts] == [p.name for p in load_campaign(campaign_file(tmp_path, body),
                                                                   tmp_path / "out").points]


def test_the_shipped_example_is_valid(tmp_path):
    import harness
    camp = load_campaign(Path(harness.__file__).parent / "campaigns" / "robustness.toml", tmp_path)
    assert len(camp.points) == 60 and {p.config.method.name for p in camp.points} == {"hiloc", "fb", "rti"}
    quick = load_campaign(Path(harness.__file__).parent / "campaigns" / "quick.toml", tmp_path)
    assert len(quick.points) == 12 and {p.config.task.T for p in quick.points} == {1.0}


@pytest.fixture
def not_dask():
    """Two servers on loopback that are not Dask: one answers any connection with HTTP bytes,
    one accepts and never speaks."""
    import socket
    import threading
    servers, held = [], []

    def serve(sock, reply):
        while True:
            try:
                c, _ = sock.accept()
            except OSError:
                return
            held.append(c)
            if reply:
                c.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n" * 4)

    ports = {}
    for name, reply in (("bytes", True), ("silent", False)):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.listen(8)
        servers.append(s)
        ports[name] = s.getsockname()[1]
        threading.Thread(target=serve, args=(s, reply), daemon=True).start()
    yield ports
    for s in servers + held:
        s.close()


def test_a_scheduler_that_is_not_dask_is_one_line(tmp_path, not_dask):
    """It was `_ArrayMemoryError: Unable to allocate 3.07 EiB` (a peer's bytes read as a
    length), and a silent peer hung past 90 s despite the 10 s timeout."""
    f = campaign_file(tmp_path, '[grid]\n"method.name" = ["hiloc"]\n')
    r = subprocess.run(HIL + ["campaign", str(f), "--out", str(tmp_path / "out"),
                              "--scheduler", f"tcp://127.0.0.1:{not_dask['bytes']}"],
                       capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()     # the campaign's first line, then the error
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert [x for x in lines if x.startswith("hil: error:")] == lines[-1:], lines
    assert "something answered, but not a Dask scheduler" in lines[-1], lines


def test_a_silent_scheduler_is_given_up_on_at_the_timeout(not_dask, monkeypatch):
    from harness import campaign
    monkeypatch.setattr(campaign, "CONNECT_TIMEOUT_S", 0.5)
    with pytest.raises(UserError, match=r"no Dask scheduler answered within 0.5 s"):
        with campaign.engine(scheduler=f"tcp://127.0.0.1:{not_dask['silent']}"):
            pass


def test_a_grid_above_the_cap_is_refused_before_any_point_is_built(tmp_path):
    vals = ", ".join(str(0.1 + i * 1e-4) for i in range(1000))
    f = campaign_file(tmp_path, f'[grid]\n"plant.params.m_ee" = [{vals}]\n"plant.params.m1" = [{vals}]\n')
    r = subprocess.run(HIL + ["campaign", str(f), "--out", str(tmp_path / "out"), "--no-run"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"hil: error: campaign {f}: 1000000 points (1000 x 1000); at most 100000 in one campaign: "
        "split it, or sample the space ([sample] samples = ...)"]


def test_checking_many_points_says_how_far_it_got(tmp_path, monkeypatch):
    """2500 points (above PROGRESS_FROM): a line before, progress lines while (the interval
    set to 0 here: every point would print, so the test never waits on the clock), a line after."""
    from harness import campaign
    monkeypatch.setattr(campaign, "PROGRESS_S", -1.0)
    vals = ", ".join(str(0.1 + i * 1e-3) for i in range(50))
    f = campaign_file(tmp_path, f'[grid]\n"plant.params.m_ee" = [{vals}]\n"plant.params.m1" = [{vals}]\n')
    err = io.StringIO()
    camp = load_campaign(f, tmp_path / "out", stream=err)
    lines = err.getvalue().splitlines()
    assert len(camp.points) == 2500 and len({p.name for p in camp.points}) == 2500
    assert lines[0] == "campaign c: checking 2500 points ..." and lines[-1].startswith("campaign c: 2500 points checked in")
    assert lines[1].startswith("campaign c: checked 0/2500 points") and len(lines) == 2502


@pytest.mark.parametrize("sig, rc", [("SIGINT", 130), ("SIGTERM", 143)])
def test_an_interrupted_campaign_reports_what_it_finished(tmp_path, sig, rc):
    """Two points on the virtual bus finish; two on a rig no worker holds wait for ever (so the
    test waits for a state, never for the clock). Ctrl-C or SIGTERM then: the finished points'
    results.csv and report, one line saying so, exit 130 or 143."""
    import signal
    import threading
    f = campaign_file(tmp_path, '[grid]\n"wire.bus" = ["virtual", "socketcan:vcan9"]\n'
                                '"plant.params.m_ee" = [0.1, 0.2]\n')
    p = subprocess.Popen(HIL + ["campaign", str(f), "--out", str(tmp_path / "out"), "--workers", "1",
                                "--dashboard", "off", "--report", str(tmp_path / "rep")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    timer = threading.Timer(240, p.kill)
    timer.start()
    err = []
    for line in p.stderr:
        err.append(line)
        if "campaign c: 2/4 done" in line:
            break
    p.send_signal(getattr(signal, sig))
    out, rest = p.communicate()
    timer.cancel()
    err += rest.splitlines(keepends=True)
    assert p.returncode == rc, "".join(err)
    assert any("campaign c: interrupted: 2 of 4 points finished" in x for x in err), err
    assert "Traceback" not in "".join(err)
    with open(tmp_path / "out" / "c" / "results.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 2
    assert list((tmp_path / "rep").glob("*.png")) and "wrote " in out
