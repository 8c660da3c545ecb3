"""Sessions end to end over the virtual bus (and vcan0 where it exists): the log agrees with
the session and with itself; resume, interruption, analysis and export."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from harness.log.analyze import export, open_log, summarize
from harness.config import Config, load
from harness.session import Session
from plants.errors import UserError

ROOT = Path(__file__).resolve().parents[2]
HIL = [sys.executable, "-m", "harness.cli"]


def short_config(tmp_path, bus="virtual", **sections):
    base = {"task": {"T": 0.5}, "method": {"max_trials": 3}, "output": {"dir": str(tmp_path)},
            "wire": {"bus": bus}}
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return Config().with_overrides(**base)


def quiet(*_):
    pass


def test_short_session_log_agrees_with_itself_and_the_session(tmp_path, virtual_bus):
    cfg = short_config(tmp_path, virtual_bus, output={"name": "s"})
    res = Session(cfg, out=quiet).run()
    assert res.path == tmp_path / "s.mcap" and not res.interrupted
    log = open_log(res.path)
    assert not log.truncated
    prob = cfg.make_problem()
    N = prob.N
    trials = log.trials()
    assert [t["trial"] for t in trials] == [0, 1, 2]
    assert all(t["complete"] for t in trials)
    for t, outcome in zip(trials, res.outcomes):
        s = t["summary"]
        # the logged internals reproduce the decision: cost from the logged x and u_sent
        assert prob.cost(t["X"], t["U"]) == pytest.approx(outcome.cost, rel=1e-12)
        assert s["cost"] == outcome.cost and s["accepted"] == outcome.accepted
        assert s["alpha"] == outcome.alpha and s["steps"] == N
        # ground truth is close to, but not the same as, the estimate
        truth = [m for _, m in log.topic("/plant/truth") if m["trial"] == t["trial"]]
        assert len(truth) == N + 1
        assert abs(s["cost_true"] - s["cost"]) < 0.05 * s["cost"]
        if t["trial"] > 0:  # moving: the 12-bit estimate is not the truth
            assert s["cost_true"] != s["cost"]
        # frames: exactly N + 1 SYNCs and N setpoints per drive in this trial
        frames = [m for _, m in log.topic("/can/frame") if m["trial"] == t["trial"]]
        count = lambda i, d: sum(1 for m in frames if m["id"] == i and m["dir"] == d)
        assert count(0x080, "tx") == N + 1
        for node in (1, 2, 3):
            assert count(0x200 + node, "tx") >= N          # + the enable/disable sequence
            assert count(0x180 + node, "rx") == N + 1       # TPDO on every SYNC
            assert count(0x190 + node, "rx") == N + 1       # encoder on every SYNC
        # every setpoint stayed in the box
        steps = t["steps"][~t["steps"]["final"].astype(bool)]
        u = steps["u_sent"]
        assert np.all(np.abs(u) <= cfg.task.u_max + 1e-12)
        du = steps["du"]
        if t["trial"] > 0:  # the HIL-OC internals: u = u_ref + du
            prev = trials[t["trial"] - 1] if trials[t["trial"] - 1]["summary"]["accepted"] else None
            if prev is not None:
                np.testing.assert_allclose(steps["u"], prev["U"] + du, atol=1e-12)
    costs = [o.cost for o in res.outcomes if o.accepted]
    assert costs == sorted(costs, reverse=True)
    assert {"config", "session"} <= set(log.metadata)
    assert {"config.toml", "modelDescription.xml"} <= set(log.attachments)
    s = summarize(log)
    assert s["accepted"] == sum(o.accepted for o in res.outcomes)
    assert s["frames"]["errors"] == 0


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path, virtual_bus):
    full = Session(short_config(tmp_path, virtual_bus, output={"name": "full"}, method={"max_trials": 4}),
                   out=quiet).run()
    part = Session(short_config(tmp_path, virtual_bus, output={"name": "part"}, method={"max_trials": 2}),
                   out=quiet).run()
    resumed = Session.resume(part.path, out=quiet, max_trials=4)
    assert len(resumed.replay) == 2
    res = resumed.run()
    assert res.path.name == "part.r1.mcap"
    assert [o.cost for o in res.outcomes] == [o.cost for o in full.outcomes]
    assert [o.alpha for o in res.outcomes] == [o.alpha for o in full.outcomes]
    log = open_log(res.path)
    assert [t["trial"] for t in log.trials() if t["complete"]] == [0, 1, 2, 3]


def test_sigint_mid_trial_leaves_a_readable_log_and_zero_torque(tmp_path):
    cmd = HIL + ["run", "--set", "task.T=2.0", "--trials", "50", "--out", str(tmp_path), "--name", "sig"]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = ""
    deadline = time.monotonic() + 120
    while "trial   1" not in seen and time.monotonic() < deadline:
        line = p.stdout.readline()
        if not line:
            break
        seen += line
    assert "trial   1" in seen, seen
    time.sleep(0.15)   # inside trial 2 (a trial takes a few tenths of a second)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 130, seen + out
    log = open_log(tmp_path / "sig.mcap")
    assert not log.truncated
    complete = [t["trial"] for t in log.trials() if t["complete"]]
    assert complete[:2] == [0, 1]
    events = [m["kind"] for _, m in log.topic("/session/event")]
    assert "interrupted" in events and events[-1] == "finish"
    # the last command to every drive: torque 0 and not Enable Operation
    for node in (1, 2, 3):
        last = [m for _, m in log.topic("/can/frame") if m["id"] == 0x200 + node and m["dir"] == "tx"][-1]
        data = bytes(last["data"])
        controlword = int.from_bytes(data[0:2], "little")
        torque = int.from_bytes(data[2:4], "little", signed=True)
        assert torque == 0 and controlword & 0x0F != 0x0F, (node, data.hex())
    # analyze and export work on the interrupted file
    r = subprocess.run(HIL + ["analyze", str(tmp_path / "sig.mcap"), "--plot", str(tmp_path / "plots")],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "plots" / "session.png").stat().st_size > 10000
    n_frames = len(log.topic("/can/frame"))
    for fmt, reader in (("blf", can.BLFReader), ("asc", can.ASCReader), ("log", can.CanutilsLogReader)):
        dest, n = export(str(tmp_path / "sig.mcap"), fmt)
        frames = list(reader(str(dest)))
        assert len(frames) == n_frames == n, fmt
    first = min(log.topic("/can/frame"), key=lambda tm: tm[0])[1]
    blf = list(can.BLFReader(str(tmp_path / "sig.blf")))
    assert blf[0].arbitration_id == first["id"] and list(blf[0].data) == first["data"]


def test_config_errors_are_one_line_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    cases = {
        "[task]\ndt = 'fast'\n": "config task.dt: expected a number",
        "[wire]\ntiming = 'soon'\n": "config wire.timing: expected one of auto, lockstep, realtime",
        "[plant]\nparams = { mass = 1.0 }\n": "unknown arm parameter 'mass'",
        "[method]\nname = 'magic'\n": "config method.name: expected one of",
        "[tsk]\n": "unknown section [tsk]",
        "this is not toml": "not valid TOML",
    }
    for text, msg in cases.items():
        bad.write_text(text)
        r = subprocess.run(HIL + ["config", "show", str(bad)], cwd=ROOT, capture_output=True, text=True)
        assert r.returncode == 2 and msg in r.stderr, (text, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    r = subprocess.run(HIL + ["run", "--bus", "nosuchinterface:x", "--trials", "1", "--out", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run(HIL + ["analyze", str(bad)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "not an MCAP file" in r.stderr
    with pytest.raises(UserError, match="config file not found"):
        load(tmp_path / "missing.toml")


def test_default_config_is_the_paper_task():
    cfg = Config()
    prob = cfg.make_problem()
    assert prob.N == 4000 and prob.dt == 1e-3
    np.testing.assert_array_equal(np.diag(prob.Q), [500, 100])
    np.testing.assert_array_equal(np.diag(prob.R), [1, 1, 50])
    np.testing.assert_array_equal(prob.hi, [0.2] * 3)
    assert cfg.wire.bus == "virtual" and cfg.wire.timing == "auto" and cfg.wire.effective_timing == "lockstep"
    r = subprocess.run(HIL + ["config", "show"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and "[method]" in r.stdout


@pytest.mark.vcan
@pytest.mark.parametrize("device", ["python", "fmu"])   # the stand-in, or the LS-BUS network FMU
def test_vcan_session_with_the_plant_in_another_process(tmp_path, vcan_channel, device):
    cfg = short_config(tmp_path, f"socketcan:{vcan_channel}", output={"name": "vcan"},
                       method={"max_trials": 2}, plant={"device": device})
    res = Session(cfg, out=quiet).run()
    log = open_log(res.path)
    trials = log.trials()
    assert [t["complete"] for t in trials] == [True, True]
    assert len([m for _, m in log.topic("/plant/truth") if m["trial"] == 1]) == cfg.make_problem().N + 1
    assert res.outcomes[1].cost < res.outcomes[0].cost


def test_a_missed_step_is_interpolated_and_its_setpoint_held():
    from types import SimpleNamespace
    from harness.trial import TrialData

    x = np.arange(12, dtype=float).reshape(6, 2) * [1.0, 10.0]
    x[2] = np.nan
    u = np.array([[1.0], [2.0], [np.nan], [np.nan], [5.0]])
    data = TrialData(SimpleNamespace(x=x, u=u), [], None, 0, 0.0, 0.0)
    X, U, filled = data.completed()
    np.testing.assert_allclose(X[2], [4.0, 50.0])          # halfway between its neighbours
    np.testing.assert_allclose(U[:, 0], [1, 2, 2, 2, 5])   # the drive held its last setpoint
    assert filled == 2


def test_bench_session_reports_every_figure_from_one_run(tmp_path, capsys):
    """`hil bench session`: one session and an analyze child; the figures are what the
    kept log and its summaries say."""
    import json
    from harness.cli import main
    assert main(["bench", "session", "--trials", "2", "--set", "task.T=0.2",
                 "--keep", str(tmp_path), "--json", "-"]) == 0
    r = json.loads(capsys.readouterr().out)
    log = open_log(r["log"])
    trials = log.trials()
    assert r["trials"] == len(trials) == 2 and r["T_s"] == 0.2
    assert r["log_mb"] == pytest.approx(Path(r["log"]).stat().st_size / 1e6)
    walls = [t["summary"]["wall_s"] for t in trials]
    assert r["trial_wall_s"]["max"] == pytest.approx(max(walls))
    st = trials[1]["steps"]
    pol = st["policy_us"][~st["final"].astype(bool)]
    assert r["policy_in_session_us"]["p50"] == pytest.approx(float(np.median(pol)))
    assert 0 < r["encode_per_trial_s"]["p50"] < r["session_wall_s"]
    assert r["analyze_s"] > 0 and r["analyze_peak_mb"] > 10      # a Python process at least
    assert r["sim_s_per_wall_s"] == pytest.approx(2 * 0.2 / r["session_wall_s"])
    # the step's split: the second trial's loop, within that trial's wall time, in two parts
    assert r["policy_alone_cold_us"]["p50"] > 0
    sp = r["step_us"]
    assert 0 < sp["burst_send"] < sp["all"] and sp["controller"] == pytest.approx(sp["all"] - sp["burst_send"])
    assert sp["all"] * 200 / 1e6 < walls[1]
    from can_bridge.master import controller_node, sync_loop
    from can_bridge.wire.ports import Port, VirtualPort
    assert controller_node.run_loop is sync_loop.run_loop
    assert Port.send_many.__name__ == VirtualPort.send_many.__name__ == "send_many"


def test_config_show_explain_says_what_every_field_is():
    """--explain is the same TOML (it parses to the same configuration) with a comment per
    field: its rule, its default when set otherwise, and the meaning its declaration gives."""
    import tomllib
    from harness.config import SECTIONS, from_dict
    from plants.fields import explain
    r = subprocess.run(HIL + ["config", "show", "--explain", "--set", "task.T=1.0"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert from_dict(tomllib.loads(r.stdout)) == Config().with_overrides(task={"T": 1.0})
    lines = [x for x in r.stdout.splitlines() if " = " in x]
    assert len(lines) == sum(len(explain(c)) for c in SECTIONS.values())
    assert all(" # " in x for x in lines)
    assert "T = 1.0" in r.stdout and "# number > 0, default 4.0: s, a trial's duration" in r.stdout
    undocumented = [(s, n) for s, c in SECTIONS.items() for n, _, note in explain(c) if not note]
    assert undocumented == []
