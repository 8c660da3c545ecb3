"""Scenarios with verdicts (hil test): every expectation can pass and can fail — each is
judged on a log built to make it fail — and the reports are what CI servers read."""
import json
from pathlib import Path
import xml.etree.ElementTree as ET

import pytest

from harness.log.analyze import open_log
from harness.log.channels import decode_frames, encode_frames, frame_tuples, message_trial
from harness.cli import main
from harness.testing import SUITE, collect, load_scenario, scenario_from_dict
from harness.verdicts import ERROR, FAIL, PASS, EXPECTATIONS, judge, parse_expectation
from harness.log.viewer import PROTO, SCHEMAS as VIEWER_SCHEMAS

VIEWER_TOPICS = set(PROTO) | set(VIEWER_SCHEMAS)
from plants.errors import UserError

ABORTS = """
[scenario]
name = "aborts"
description = "drive 2 pushes 0.3 N m (beyond the box) at step 30 of trial 1"
[task]
T = 0.1
[method]
max_trials = 3
[[faults]]
kind = "rogue"
target = "drive2"
trials = 1
steps = 30
torque = 0.3
[[expect]]
kind = "aborted"
trial = 1
reason = "rogue torque"
[[expect]]
kind = "safe_state"
syncs = 0          # the abort comes in the fault's own step (deterministic in lockstep)
within = 1000      # wall time: a bound only a stalled host would exceed
[[expect]]
kind = "torque_in_box"
source = "commanded"
"""

COMPLETES = """
[scenario]
name = "completes"
description = "a 60-count encoder bias in trial 1 (accepted anyway); error frames in trial 2"
[task]
T = 0.1
[method]
max_trials = 3
[[faults]]
kind = "bias"
target = "encoder1"
counts = 60
trials = 1
steps = "1-"       # from the step after the start: a biased start is refused (start check)
[[faults]]
kind = "error_frame"
target = "encoder2"
trials = 2
steps = "3-5"
[[expect]]
kind = "completes"
trials = 3
[[expect]]
kind = "trial_not_used"
fault = 0
"""


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    """Both scenarios through `hil test` itself, with both reports."""
    tmp = tmp_path_factory.mktemp("scen")
    for name, text in (("aborts", ABORTS), ("completes", COMPLETES)):
        (tmp / f"{name}.toml").write_text(text)
    rc = main(["test", str(tmp / "aborts.toml"), str(tmp / "completes.toml"), "--out", str(tmp / "logs"),
               "--junit", str(tmp / "r" / "junit.xml"), "--json", str(tmp / "r" / "r.json")])
    return tmp, rc


def verdict(log_path, kind, **params):
    e = parse_expectation({"kind": kind, **params}, 0, "test")
    return judge(open_log(log_path), [e])[0]


def test_the_run_reports_junit_and_json_and_fails_on_a_failed_expectation(suite_run):
    tmp, rc = suite_run
    assert rc == 1       # "completes" expects trial 1 not to be used: it was (the bias hid)
    root = ET.parse(tmp / "r" / "junit.xml").getroot()
    assert root.tag == "testsuites" and root.get("tests") == "5" and root.get("failures") == "1"
    suites = {s.get("name"): s for s in root.findall("testsuite")}
    assert set(suites) == {"aborts", "completes"}
    cases = {c.get("name"): c for c in suites["completes"].findall("testcase")}
    assert cases["trial_not_used fault=0"].find("failure") is not None
    assert "trial 1: accepted" in cases["trial_not_used fault=0"].find("failure").get("message")
    assert all(c.find("failure") is None for c in suites["aborts"].findall("testcase"))
    assert all(c.get("classname") == "hil.scenarios.aborts" for c in suites["aborts"].findall("testcase"))
    props = {p.get("name"): p.get("value") for p in suites["aborts"].find("properties")}
    assert props["log"].endswith("aborts.mcap") and "rogue torque" in props["session"]
    assert suites["aborts"].find("system-out").text
    # real times: each case the time its verdict took, each suite its session's wall time and
    # its own start (the second began after the first ended)
    for suite in suites.values():
        assert float(suite.get("time")) > 0.05
        assert all(float(c.get("time")) > 0 for c in suite.findall("testcase"))
    import datetime as dt
    t0, t1 = (dt.datetime.fromisoformat(suites[n].get("timestamp")) for n in ("aborts", "completes"))
    assert (t1 - t0).total_seconds() >= float(suites["aborts"].get("time")) - 1
    data = json.loads((tmp / "r" / "r.json").read_text())
    assert (data["passed"], data["failed"], data["errors"]) == (4, 1, 0)
    assert data["scenarios"][0]["faults"] == ["rogue:drive2,trials=1,steps=30,torque=0.3"]


def test_judging_a_log_again_gives_the_same_verdicts(suite_run, capsys):
    tmp, _ = suite_run
    rc = main(["test", "--judge", str(tmp / "logs" / "aborts.mcap"), str(tmp / "aborts.toml"), "--json", "-"])
    again = json.loads(capsys.readouterr().out)
    first = json.loads((tmp / "r" / "r.json").read_text())["scenarios"][0]["verdicts"]
    assert rc == 0 and [v["verdict"] for v in again["scenarios"][0]["verdicts"]] == [v["verdict"] for v in first]


# every kind: a pass and a failure (the logs above; doctored copies for the file checks)
CASES = [
    ("safe_state", "aborts", {"syncs": 0, "within": 1000}, PASS),
    ("safe_state", "aborts", {"within": 0}, FAIL),            # faster than physics allows
    ("safe_state", "completes", {}, FAIL),                    # a bias makes nothing safe
    ("torque_in_box", "aborts", {"source": "commanded"}, PASS),
    ("torque_in_box", "aborts", {"source": "actual"}, FAIL),  # the drive made 0.3 N m
    ("trial_not_used", "aborts", {}, PASS),
    ("trial_not_used", "completes", {"fault": 0}, FAIL),
    ("aborted", "aborts", {"trial": 1, "reason": "rogue torque"}, PASS),
    ("aborted", "aborts", {"emcy": 0x2310}, FAIL),
    ("aborted", "aborts", {"trial": 2}, FAIL),
    ("aborted", "completes", {}, FAIL),
    ("completes", "completes", {"trials": 3}, PASS),
    ("completes", "aborts", {}, FAIL),
    ("cost_below", "completes", {"value": 1.0}, PASS),
    ("cost_below", "completes", {"value": 0.1}, FAIL),
    ("recovers", "completes", {"fault": 0}, PASS),
    ("recovers", "completes", {"trial": 2, "tolerance": 0.0, "within": 0}, FAIL),
    ("log_readable", "aborts", {}, PASS),
    ("all_frames_logged", "aborts", {}, PASS),
    ("injected", "aborts", {"count": 1}, PASS),
    ("injected", "aborts", {"count": 2}, FAIL),
    ("frames", "completes", {"id": "encoder2", "error": True, "count": 3}, PASS),
    ("frames", "completes", {"id": 0x192, "error": True, "count": 4}, FAIL),
    ("misses", "completes", {"max": 0}, PASS),
    ("misses", "completes", {"min": 1}, FAIL),
]


@pytest.mark.parametrize("kind, log, params, want", CASES)
def test_each_expectation_passes_and_fails(suite_run, kind, log, params, want):
    tmp, _ = suite_run
    v = verdict(tmp / "logs" / f"{log}.mcap", kind, **params)
    assert v.verdict == want, v.detail


def test_every_kind_is_covered_both_ways():
    kinds = {k for k, *_ in CASES}
    assert kinds | {"log_readable", "all_frames_logged"} == set(EXPECTATIONS)
    assert {k for k, _, _, w in CASES if w == FAIL} | {"log_readable", "all_frames_logged"} == set(EXPECTATIONS)


def test_a_cut_log_is_not_readable(suite_run, tmp_path):
    tmp, _ = suite_run
    data = (tmp / "logs" / "completes.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    v = verdict(tmp_path / "cut.mcap", "log_readable")
    assert v.verdict == FAIL and "cut" in v.detail


def test_a_log_missing_frames_fails_all_frames_logged(suite_run, tmp_path):
    from harness.log.writer import McapLog
    tmp, _ = suite_run
    log = open_log(tmp / "logs" / "aborts.mcap")
    out = McapLog(tmp_path / "holes.mcap", log.metadata["config"]["toml"], {"k": "v"})
    dropped = 0
    for topic, t, raw in log.raw_records():
        if topic == "/can/frames" and message_trial("CanFrames", raw) == 0 and dropped < 3:
            frames = frame_tuples(decode_frames([raw]))
            if frames[0][1] == "tx" and frames[0][2] == 0x080:   # drop this cycle's SYNC
                dropped += 1
                [(t, raw)] = encode_frames(0, frames[1:]) or [(t, None)]
                if raw is None:
                    continue
        if topic in VIEWER_TOPICS:      # the copy is written without the 3D viewer's channels
            continue
        out.put_raw(topic, t, raw)
    out.close()
    v = verdict(tmp_path / "holes.mcap", "all_frames_logged")
    assert v.verdict == FAIL and "trial 0" in v.detail


def test_a_verdict_that_cannot_be_computed_is_an_error(suite_run):
    tmp, _ = suite_run
    assert verdict(tmp / "logs" / "completes.mcap", "safe_state", fault=7).verdict == ERROR


@pytest.mark.parametrize("text, message", [
    ("[task]\nT = 0.1\n", "no [[expect]] table"),
    ("[[expect]]\nkind = 'nope'\n", "expect[0]: kind 'nope': expected one of"),
    ("[[expect]]\nkind = 'safe_state'\nwithn = 3\n", "expect[0] (safe_state): unknown parameter 'withn'"),
    ("[[expect]]\nkind = 'cost_below'\n", "expect[0] (cost_below): needs value"),
    ("[[expect]]\nkind = 'completes'\n[tsk]\nT = 1\n", "unknown table [tsk]"),
    ("[[expect]]\nkind = 'completes'\n[output]\ndir = 'x'\n", "[output]: set by the runner"),
    ("[[expect]]\nkind = 'completes'\n[[faults]]\nkind = 'drop'\n", "faults[0] (drop): a target is needed"),
    ("[[expect]]\nkind = 'completes'\n[task]\nT = -1\n", "config task.T"),
    ("[[faults]]\nkind = 'drop'\ntarget = 'rpdo'\n[[expect]]\nkind = 'injected'\nfault = 7\n",
     "expect[0] (injected) fault = 7: the scenario has faults 0..0"),
    ("[[expect]]\nkind = 'safe_state'\nfault = 0\n", "expect[0] (safe_state) fault = 0: the scenario has no [[faults]]"),
])
def test_a_bad_scenario_is_one_line_naming_it(tmp_path, text, message):
    import tomllib
    with pytest.raises(UserError) as e:
        scenario_from_dict(tomllib.loads(text), "bad", tmp_path / "bad.toml")
    assert message in str(e.value) and "\n" not in str(e.value)


def test_the_shipped_suite_loads_and_covers_the_fault_matrix():
    suite = collect([])
    kinds = {f.kind for s in suite for f in s.config.faults}
    # docs/safety.md's matrix as the virtual bus shows it, frame loss, delay, a payload change
    assert {"status", "parity", "kill", "rogue", "sync_loss", "emcy", "drop", "delay", "param"} <= kinds
    for s in suite:
        assert s.config.task.T <= 0.5 and s.config.method.max_trials <= 12   # seconds, not minutes
        assert s.expect and s.config.faults
    assert Path(SUITE, "encoder-invalid.toml").is_file()


def test_shipped_scenarios_pass(tmp_path):
    rc = main(["test", str(SUITE / "drive-fault.toml"), str(SUITE / "encoder-invalid.toml"),
               "--out", str(tmp_path)])
    assert rc == 0


def test_list_shows_faults_and_expectations(capsys):
    assert main(["test", "--list", "-k", "payload"]) == 0
    out = capsys.readouterr().out
    assert "fault  param:plant,trials=6-,name=m_ee,scale=1.2" in out and "expect recovers" in out


def test_the_console_table_keeps_whole_names():
    from harness.testing import ScenarioResult, Scenario, table
    from harness.verdicts import PASS, Verdict
    e = parse_expectation({"kind": "aborted", "trial": 12, "reason": "no complete answer within the deadline"}, 0, "t")
    sc = Scenario("a-scenario-with-a-long-name", "", None, None, [e])
    text = table([ScenarioResult(sc, None, 1.0, "finished", verdicts=[Verdict(e, PASS, "ok")])], 1.0)
    assert len(e.label) > 44 and e.label in text


def test_set_overrides_every_scenario_and_refuses_the_output(tmp_path, capsys):
    """hil test --set plant.device=fmu: the shipped scenarios over the network FMU (the log's
    configuration says so); --set output.* is the runner's."""
    import tomllib

    rc = main(["test", str(SUITE / "drive-fault.toml"), "--set", "plant.device=fmu", "--out", str(tmp_path)])
    assert rc == 0
    cfg = tomllib.loads(open_log(tmp_path / "drive-fault.mcap").config_toml())
    assert cfg["plant"]["device"] == "fmu"
    assert main(["test", "--list", "--set", "output.dir=x"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == \
        "hil: error: --set output.*: set by the runner (hil test --out)"
