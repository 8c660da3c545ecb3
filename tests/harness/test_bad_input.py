"""Bad input is one clear line, and nothing is lost: each test feeds one input of the safety
issue "Clear errors, nothing lost" (A1-A12) through the `hil` CLI in a subprocess (and the
Python API where that is the door), and checks the one-line `hil: error: ...` (status 2)
or that the output arrived where it was asked to go."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import can
import pytest

from can_bridge.wire.bus import VIRTUAL_OPTIONS, open_bus, parse_spec
from can_bridge.wire.settings import PlantSettings
from controller.problem import MAX_STEPS, MAX_WEIGHT, ArmTask, ModelSettings
from harness.config import Config
from harness.session import Session
from plants.errors import UserError
from plants.fields import SettingError

ROOT = Path(__file__).resolve().parents[2]
HIL = [sys.executable, "-m", "harness.cli"]


def hil(*args, timeout=120, **kw):
    return subprocess.run(HIL + [str(a) for a in args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, **kw)


def one_line_error(r, *fragments):
    """Status 2, exactly one stderr line `hil: error: ...` holding every fragment."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(lines) == 1 and lines[0].startswith("hil: error: "), r.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    return lines[0]


def quiet(*_):
    pass


def held(cmd, tmp_path, script):
    """A wrapper process (stdout, stderr piped; its first argument is tmp_path) killed after
    120 s whatever happens, so a line that never comes fails the test instead of hanging it."""
    f = tmp_path / "wrapper.py"
    f.write_text(script)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}   # buffered, as usual
    p = subprocess.Popen([sys.executable, str(f), str(tmp_path), *cmd], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    timer = threading.Timer(120, p.kill)
    timer.start()
    return p, timer


def short_config(tmp_path, bus, **sections):
    base = {"task": {"T": 0.2}, "method": {"max_trials": 2}, "output": {"dir": str(tmp_path)},
            "wire": {"bus": bus}}
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return Config().with_overrides(**base)


@pytest.fixture(scope="module")
def session_log(tmp_path_factory):
    """A complete 3-trial log of 0.2 s trials (the input of the analysis tests)."""
    d = tmp_path_factory.mktemp("log")
    cfg = short_config(d, f"virtual:bad-input-{os.getpid()}", method={"max_trials": 3},
                       output={"name": "a"})
    return Session(cfg, out=quiet).run().path


# ---- A1: negative parameters ---------------------------------------------------------------

def test_a1_negative_model_params_name_the_field():
    r = hil("run", "--set", "model.params={m1=-1.0}", "--trials", "1")
    one_line_error(r, "config model.params: arm parameter m1: expected >= 0, got -1.0")
    with pytest.raises(SettingError) as e:
        ModelSettings(params={"m1": -1.0})
    assert e.value.name == "params"
    with pytest.raises(SettingError, match="arm parameter l1: expected > 0"):
        ModelSettings(preset="TRUE", params={"l1": 0.0})
    m = ModelSettings(params={"m1": 2.0})
    assert m.arm_params().m1 == 2.0 and m.model(1e-3).model.params.m1 == 2.0


def test_a1_negative_params_in_a_toml_file_and_for_the_plant(tmp_path):
    f = tmp_path / "neg.toml"
    f.write_text("[model]\nparams = { m1 = -1.0 }\n")
    one_line_error(hil("config", "show", f), "config model.params: arm parameter m1: expected >= 0, got -1.0")
    f.write_text("[plant]\nparams = { b2 = -0.5 }\n")
    one_line_error(hil("run", "--config", f), "config plant.params: arm parameter b2: expected >= 0, got -0.5")
    one_line_error(hil("run", "--param", "m1=-1", "--out", tmp_path / "o"),
                   "config plant.params: arm parameter m1: expected >= 0, got -1.0")
    assert not (tmp_path / "o").exists()
    with pytest.raises(SettingError, match="arm parameter v_c: expected > 0"):
        PlantSettings(params={"v_c": 0.0})


# ---- A2: a trial too long to fit in memory ----------------------------------------------------

def test_a2_a_huge_T_is_refused_with_the_step_limit():
    r = hil("run", "--set", "task.T=100000", timeout=30)
    one_line_error(r, "config task.T: 100000 s at dt = 0.001 s is 100000000 steps; "
                      f"at most {MAX_STEPS} steps fit", "GiB per 100k steps")
    assert ArmTask(T=MAX_STEPS * 1e-3).problem().N == MAX_STEPS
    with pytest.raises(SettingError, match="steps fit"):
        ArmTask(T=(MAX_STEPS + 1) * 1e-3)
    with pytest.raises(SettingError, match="steps fit"):
        ArmTask(T=1.0, dt=1e-9)       # the same limit through a tiny period


# ---- A3: weights that overflow ---------------------------------------------------------------

def test_a3_huge_weights_are_refused_naming_the_entry():
    one_line_error(hil("run", "--set", "task.Q=[1e308, 1e308]"),
                   "config task.Q[0]: expected a weight of at most 1e+12, got 1e+308")
    one_line_error(hil("run", "--set", "task.R=[1, 1e13, 1]"), "config task.R[1]: expected a weight of at most")


def test_a3_the_largest_weights_still_run_a_session(tmp_path, virtual_bus):
    w = MAX_WEIGHT
    cfg = short_config(tmp_path, virtual_bus, task={"Q": [w, w], "R": [w, w, w]},
                       method={"max_trials": 3})
    res = Session(cfg, out=quiet).run()
    assert len(res.outcomes) == 3 and res.outcomes[0].accepted
    assert all(o.cost == o.cost and o.cost < float("inf") for o in res.outcomes)


# ---- A4: a python-can interface that raises anything ------------------------------------------

def test_a4_kvaser_without_its_library_is_one_line(tmp_path):
    r = hil("run", "--bus", "kvaser:0", "--trials", "1", "--out", tmp_path)
    one_line_error(r, "bus 'kvaser:0': cannot open (")
    assert "Traceback" not in r.stderr and not list(tmp_path.iterdir())


@pytest.mark.parametrize("exc", [NameError("name 'canGetNumberOfChannels' is not defined"),
                                 RuntimeError("driver crashed"), KeyError("channel"),
                                 AttributeError("no attribute 'x'"), can.CanInitializationError("init"),
                                 OSError(19, "No such device"), Exception()])
def test_a4_any_exception_of_a_bus_constructor_is_a_user_error(monkeypatch, exc):
    def bus(*a, **k):
        raise exc
    monkeypatch.setattr(can, "Bus", bus)
    with pytest.raises(UserError, match=r"^bus 'pcan:PCAN_USBBUS1': cannot open \(.+\)$") as e:
        open_bus("pcan:PCAN_USBBUS1")
    assert "\n" not in str(e.value)


# ---- A5: unknown virtual bus options -----------------------------------------------------------

def test_a5_unknown_virtual_options_are_refused_with_the_accepted_ones(tmp_path):
    r = hil("run", "--bus", "virtual,foo=1", "--trials", "1", "--out", tmp_path)
    one_line_error(r, "bus spec 'virtual,foo=1': unknown virtual bus option 'foo'; accepted: "
                      "receive_own_messages, preserve_timestamps")
    assert not list(tmp_path.iterdir())
    with pytest.raises(UserError, match="expects true or false"):
        parse_spec("virtual,receive_own_messages=1")
    with pytest.raises(UserError, match="unknown virtual bus option 'rx_queue_size'"):
        parse_spec("virtual:x,rx_queue_size=10")


def test_a5_the_accepted_virtual_options_work():
    spec = "virtual:opts-" + str(os.getpid()) + "," + ",".join(f"{o}=true" for o in VIRTUAL_OPTIONS)
    bus = open_bus(spec)
    try:
        assert bus.receive_own_messages and bus.preserve_timestamps
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False, timestamp=12.5))
        msg = bus.recv(1.0)
        assert msg.arbitration_id == 0x123 and msg.timestamp == 12.5
    finally:
        bus.shutdown()


# ---- A6: plots of a cut log ---------------------------------------------------------------------

def test_a6_a_cut_log_plots_what_was_recovered(tmp_path, session_log):
    cut = tmp_path / "cut.mcap"
    data = session_log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = hil("analyze", cut, "--plot", tmp_path / "plots")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "plots" / "session.png").stat().st_size > 0
    assert "file was cut short" in r.stdout


@pytest.mark.parametrize("size", [9, 100, 600, 2000, 0.1])
def test_a6_a_log_cut_before_any_complete_trial_says_so(tmp_path, session_log, size):
    cut = tmp_path / "cut.mcap"
    data = session_log.read_bytes()
    cut.write_bytes(data[: int(size if size >= 1 else len(data) * size)])
    r = hil("analyze", cut, "--plot", tmp_path / "plots")
    one_line_error(r, f"{cut}: no complete trial to plot (the file was cut short: read ")
    assert not (tmp_path / "plots").exists()


def test_a6_compare_plot_of_cut_logs_says_so(tmp_path, session_log):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(session_log.read_bytes()[:600])
    one_line_error(hil("compare", cut, "--plot", tmp_path / "cmp.png"), "--plot", "no complete trial")


# ---- A7 + A8: missing folders are made; --json - is stdout ---------------------------------------

def test_a7_analyze_export_compare_create_missing_folders(tmp_path, session_log):
    out = tmp_path / "new" / "deeper"
    r = hil("analyze", session_log, "--json", out / "a" / "s.json", "--plot", out / "b" / "plots")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "a" / "s.json").read_text())["accepted"] >= 1
    assert (out / "b" / "plots" / "session.png").is_file()
    r = hil("export", session_log, "--format", "asc", "--out", out / "c" / "x.asc")
    assert r.returncode == 0 and (out / "c" / "x.asc").stat().st_size > 0, r.stderr
    r = hil("compare", session_log, session_log, "--plot", out / "d" / "cmp.png")
    assert r.returncode == 0 and (out / "d" / "cmp.png").is_file(), r.stderr


def test_a7_an_output_folder_that_cannot_be_made_is_one_line(tmp_path, session_log):
    blocker = tmp_path / "afile"
    blocker.write_text("")
    one_line_error(hil("analyze", session_log, "--json", blocker / "s.json"), "is a file, expected a folder")
    one_line_error(hil("bench", "timing", "--repeats", "1", "--json", blocker / "t.json"),
                   "is a file, expected a folder")


def test_a8_analyze_json_to_stdout(session_log):
    r = hil("analyze", session_log, "--json", "-")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)          # stdout holds only the JSON; the report went to stderr
    assert s["file"] == str(session_log) and len(s["trials"]) == 3
    assert "step compute" in r.stderr


def test_a7_a8_bench_timing_and_lqr(tmp_path):
    r = hil("bench", "timing", "--repeats", "1", "--json", "-")
    assert r.returncode == 0, r.stderr
    assert "online_step_m3" in json.loads(r.stdout)["results"]
    r = hil("bench", "timing", "--repeats", "1", "--json", tmp_path / "t" / "t.json")
    assert r.returncode == 0 and "results" in json.loads((tmp_path / "t" / "t.json").read_text())
    lqr = ["bench", "lqr", "--s-values", "0.1", "--n", "3", "--max-trials", "3", "--jobs", "1"]
    r = hil(*lqr, "--json", "-", "--plot", tmp_path / "l" / "f.png")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["points"][0]["s"] == 0.1
    assert (tmp_path / "l" / "f.png").is_file()
    r = hil(*lqr, "--json", tmp_path / "m" / "f.json")
    assert r.returncode == 0 and json.loads((tmp_path / "m" / "f.json").read_text())["points"]


def test_a_start_error_out_of_range_is_one_line(tmp_path):
    one_line_error(hil("bench", "arm", "--start-error", "-1", "--out", tmp_path), "--start-error -1.0: expected a finite number >= 0")
    one_line_error(hil("bench", "arm", "--start-error", "3", "--no-rti", "--out", tmp_path),
                   "config plant.start_error: expected at most homing.tolerance_counts - 0.5 = 2.5 counts")
    one_line_error(hil("run", "--set", "plant.start_velocity=1", "--out", tmp_path),
                   "config plant.start_velocity: expected at most homing.velocity_tolerance = 0.05 rad/s, got 1")


def test_a7_a8_bench_arm(tmp_path):
    from can_bridge.wire.settings import WireSettings

    # the sessions may run side by side: a busy host must not fault the drives mid-test
    patient = {"heartbeat_timeout_ms": 65535, "measure_timeout": 10.0}
    sets = [a for k, v in patient.items() if k in WireSettings.field_names() for a in ("--set", f"wire.{k}={v}")]
    r = hil("bench", "arm", "--trials", "1", "--no-rti", "--sensing", "ideal", "--set", "task.T=0.1", *sets,
            "--out", tmp_path / "logs", "--json", "-", "--plot", tmp_path / "p" / "arm.png", timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert {"HIL-OC", "FF", "FB", "ideal"} <= set(res["columns"]["ideal"])
    assert (tmp_path / "p" / "arm.png").is_file()


# ---- A9: an existing log is not overwritten silently -----------------------------------------------

def test_a9_run_refuses_an_existing_name_unless_overwrite(tmp_path, virtual_bus):
    cfg = short_config(tmp_path, virtual_bus, method={"max_trials": 1}, output={"name": "a"})
    path = Session(cfg, out=quiet).run().path
    before = path.read_bytes()
    r = hil("run", "--set", "task.T=0.2", "--trials", "1", "--out", tmp_path, "--name", "a")
    one_line_error(r, f"log {path} exists; use --overwrite to replace it")
    assert path.read_bytes() == before
    r = hil("run", "--set", "task.T=0.2", "--trials", "1", "--out", tmp_path, "--name", "a", "--overwrite")
    assert r.returncode == 0, r.stderr
    assert path.read_bytes() != before


def test_a9_default_names_never_collide(tmp_path, virtual_bus):
    cfg = short_config(tmp_path, virtual_bus, method={"max_trials": 1})
    paths = {Session(cfg, out=quiet).run().path for _ in range(3)}   # within a second or two
    assert len(paths) == 3 and all(p.is_file() for p in paths)


# ---- A10: a refused rig leaves no file -------------------------------------------------------------

@pytest.mark.parametrize("args", [["--bus", "nosuchinterface:x"], ["--bus", "virtual", "--no-plant"],
                                  ["--bus", "socketcan:nosuchcan0"], ["--bus", "kvaser:0"]])
def test_a10_a_refused_bus_leaves_no_log(tmp_path, args):
    r = hil("run", *args, "--trials", "1", "--out", tmp_path / "logs", "--name", "x")
    one_line_error(r)
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").iterdir())


def test_a10_a_failure_before_the_first_trial_removes_the_log(tmp_path, virtual_bus, monkeypatch):
    import harness.session as session

    real = session.build_method

    def broken(*a, **k):
        m = real(*a, **k)
        def next_policy():
            raise RuntimeError("no policy")
        m.next_policy = next_policy
        return m
    monkeypatch.setattr(session, "build_method", broken)
    cfg = short_config(tmp_path, virtual_bus, output={"name": "x"})
    with pytest.raises(RuntimeError, match="no policy"):
        Session(cfg, out=quiet).run()
    assert not (tmp_path / "x.mcap").exists()


def _writer_children() -> list[int]:
    """This process's log writer children (harness.log.writer.spawn_writer), still running."""
    kids = []
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        kids += [int(p) for p in (task / "children").read_text().split()]
    out = []
    for pid in kids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if b"writer_boot" in cmd:
            out.append(pid)
    return out


@pytest.mark.parametrize("where", ["rig", "setup"])
def test_a10_the_writer_started_early_leaves_no_file_and_no_process(tmp_path, virtual_bus, monkeypatch, where):
    """The session starts its log writer before its set-up (the imports overlap it); a
    session refused before the log starts leaves neither a file nor that process."""
    import harness.session as session

    def refuse(*a, **k):
        raise UserError(f"refused in the {where}")
    monkeypatch.setattr(session, "open_rig" if where == "rig" else "build_method", refuse)
    before = _writer_children()
    cfg = short_config(tmp_path, virtual_bus, output={"name": "x"})
    with pytest.raises(UserError, match=f"refused in the {where}"):
        Session(cfg, out=quiet).run()
    assert not (tmp_path / "x.mcap").exists()
    assert _writer_children() == before


# ---- A11 + A12: through a wrapper that holds the process open or breaks the plant -------------------

# The wrappers wait for a file, not for stdin: reading stdin flushes stdout in CPython.
WAIT = """
import os, sys, time
HOLD_DIR = sys.argv.pop(1)
def wait(name):
    while not os.path.exists(os.path.join(HOLD_DIR, name)):
        time.sleep(0.01)
"""

HOLD = WAIT + textwrap.dedent("""
    import harness.session as session
    real = session.Session._settle
    def settle(self, *a):
        line = self._report
        real(self, *a)           # the last trial on disk, its line printed
        if line:
            wait("go")           # held here until the test has read the trial's line
    session.Session._settle = settle
    from harness.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def test_a11_progress_lines_reach_a_pipe_while_the_session_runs(tmp_path, virtual_bus):
    p, timer = held(["run", "--bus", virtual_bus, "--set", "task.T=0.2", "--trials", "2", "--out", tmp_path],
                    tmp_path, HOLD)
    try:
        # the process is blocked after trial 0, so these lines can only come from a flush
        assert p.stdout.readline().startswith("session ")
        assert p.stdout.readline().startswith("trial   0 ")
        assert p.poll() is None
        (tmp_path / "go").touch()
        out, err = p.communicate(timeout=120)
    finally:
        timer.cancel()
        p.kill()
    assert p.returncode == 0, err
    assert "trial   1 " in out


HOLD_BENCH = WAIT + textwrap.dedent("""
    import harness.bench.lqr as bench
    real = bench.lqr_point
    calls = []
    def point(a):
        if calls:
            wait("go")            # the second point waits until the first's progress was read
        calls.append(a)
        return real(a)
    bench.lqr_point = point
    from harness.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def test_a11_bench_progress_reaches_a_pipe_while_the_bench_runs(tmp_path):
    p, timer = held(["bench", "lqr", "--s-values", "0.1,0.2", "--n", "3", "--max-trials", "3", "--jobs", "1"],
                    tmp_path, HOLD_BENCH)
    try:
        line = p.stderr.readline()
        while line and "1/2" not in line:    # numpy warnings may come first
            line = p.stderr.readline()
        assert "bench lqr" in line and "1/2" in line
        assert p.poll() is None
        (tmp_path / "go").touch()
        out, err = p.communicate(timeout=120)
    finally:
        timer.cancel()
        p.kill()
    assert p.returncode == 0, err


SILENT_PLANT = textwrap.dedent("""
    import sys
    import harness.session as session
    real = session.prepare_start
    def prepare_start(rig, *a):
        rig.plant.close()        # the plant stops answering: the reset's SDO times out
        return real(rig, *a)
    session.prepare_start = prepare_start
    from harness.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def test_a12_canopen_log_lines_do_not_leak_beside_the_error(tmp_path, virtual_bus):
    script = tmp_path / "silent.py"
    script.write_text(SILENT_PLANT)
    args = ["run", "--bus", virtual_bus, "--set", "task.T=0.2", "--trials", "1", "--out", tmp_path,
            "--name", "x"]
    r = subprocess.run([sys.executable, str(script), *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    one_line_error(r, "did not answer SDO")
    assert (tmp_path / "x.mcap").is_file()       # a trial had started: its log is kept
    r = subprocess.run([sys.executable, str(script), "-v", *args, "--overwrite"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "canopen.sdo.client" in r.stderr   # what -v shows, and the default hides


# ---- one session per log file (issue: two `hil run --name same` both exited 0)

def test_a_log_being_written_is_never_replaced(tmp_path):
    from harness.log.writer import McapLog
    held = McapLog(tmp_path / "same.mcap", "", {"method": "hiloc"})    # a session writing it
    try:
        for extra in ((), ("--overwrite",)):
            r = hil("run", "--out", tmp_path, "--name", "same", "--trials", "1", "--set", "task.T=0.05", *extra)
            one_line_error(r, f"log {tmp_path / 'same.mcap'}",
                           "another session is writing it" if extra else "exists")
    finally:
        held.close()
    from harness.log.analyze import open_log
    assert open_log(tmp_path / "same.mcap").metadata["session"]["method"] == "hiloc"   # untouched


def test_two_sessions_started_together_one_file_one_session(tmp_path):
    cmd = HIL + ["run", "--out", str(tmp_path), "--name", "same", "--trials", "1", "--set", "task.T=0.05"]
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    assert sorted(rc for rc, _ in results) == [0, 2], results
    err = next(e for rc, e in results if rc == 2).strip()
    assert "\n" not in err and err.startswith("hil: error: log ") and "exists" in err, err
    from harness.log.analyze import open_log
    log = open_log(tmp_path / "same.mcap")
    assert not log.truncated and len(log.topic("/trial/summary")) == 1


def test_a_writer_that_cannot_start_leaves_no_file(tmp_path, monkeypatch):
    from harness.log import writer
    monkeypatch.setattr(writer, "_BOOT", "import sys; sys.exit(3)")      # dies before the header
    with pytest.raises(UserError):
        writer.McapLog(tmp_path / "x.mcap", "", {})
    assert not (tmp_path / "x.mcap").exists()


# ---- hil test: a scenario's name is a file name under --out, and no log is lost to it

SCENARIO = '[scenario]\nname = {name!r}\n[task]\nT = 0.05\n[method]\nmax_trials = 1\n[[expect]]\nkind = "log_readable"\n'


@pytest.mark.parametrize("name", ["../victim/precious", "/tmp/absolute", "a\x00b", ".hidden", "x/y"])
def test_a_scenario_name_that_is_not_a_file_name_is_refused(tmp_path, name):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO.format(name=name))
    r = hil("test", f, "--out", tmp_path / "out")
    one_line_error(r, f"scenario {f}", "[scenario] name: expected a file name")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_hil_test_replaces_no_log_it_did_not_write_in_this_run(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.mcap").write_bytes(b"precious")
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(SCENARIO.format(name="mine"))
    b.write_text(SCENARIO.format(name="mine"))
    one_line_error(hil("test", a, b, "--out", out, "--overwrite"), "scenario name 'mine' used by")
    one_line_error(hil("test", a, "--out", out), "mine.mcap exists from an earlier run", "--overwrite")
    assert (out / "mine.mcap").read_bytes() == b"precious"
    r = hil("test", a, "--out", out, "--overwrite", timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (out / "mine.mcap").read_bytes()[:8] != b"precious"


def test_an_output_name_that_is_not_a_file_name_is_refused(tmp_path):
    for name in ("../up", "a\x00b"):
        r = hil("run", "--out", tmp_path, "--name", name) if "\x00" not in name else \
            hil("run", "--out", tmp_path, "--set", "output.name='a\\u0000b'")
        one_line_error(r, "output.name: expected a file name")


def test_json_outputs_are_strict_json(tmp_path):
    import numpy as np
    from harness.outputs import write_json
    write_json(str(tmp_path / "x.json"), {"cost_true": float("nan"), "v": [np.float64("inf"), 1.5],
                                          "n": np.int64(3)})
    def refuse(c):
        raise AssertionError(f"not JSON: {c}")
    assert json.loads((tmp_path / "x.json").read_text(), parse_constant=refuse) == \
        {"cost_true": None, "v": [None, 1.5], "n": 3}


def test_a_toml_nested_too_deep_is_one_line(tmp_path):
    f = tmp_path / "deep.toml"
    f.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    one_line_error(hil("config", "show", f), f"config file {f}: not valid TOML")


def test_an_empty_log_left_by_a_dead_session_is_named_as_such(tmp_path):
    (tmp_path / "dead.mcap").write_bytes(b"")
    one_line_error(hil("run", "--out", tmp_path, "--name", "dead"), "exists (an empty file", "--overwrite")


@pytest.mark.parametrize("sig, rc", [(2, 130), (15, 143)])
def test_hil_test_stops_when_told_and_reports_what_it_finished(tmp_path, sig, rc):
    import signal as sg
    long = '[scenario]\nname = {name!r}\n[task]\nT = 4.0\n[method]\nmax_trials = 30\n' \
           '[[expect]]\nkind = "log_readable"\n'
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(long.format(name="first"))
    b.write_text(long.format(name="second"))
    out = tmp_path / "out"
    p = subprocess.Popen(HIL + ["test", str(a), str(b), "--out", str(out), "--junit", str(tmp_path / "j.xml"),
                                "--json", str(tmp_path / "r.json"), "-v"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    for line in p.stdout:         # the first scenario's first trial is on disk: it is running
        if line.startswith("trial   0"):
            break
    p.send_signal(sg.Signals(sig))
    p.stdout.read()
    assert p.wait(timeout=120) == rc, p.stderr.read()
    r = json.loads((tmp_path / "r.json").read_text())
    names = [s["name"] for s in r["scenarios"]] if "scenarios" in r else None
    assert names == ["first"], r
    junit = (tmp_path / "j.xml").read_text()
    assert "first" in junit and "second" not in junit and "interrupted" in junit
    from harness.log.analyze import open_log
    assert not open_log(out / "first.mcap").truncated
    assert not (out / "second.mcap").exists()


# ---- a session's log is checked before it is trusted (resume, replay)

@pytest.mark.parametrize("copy, message", [(0, "its config metadata and its config.toml attachment differ"),
                                           (1, "its config.toml attachment fails its CRC")])
def test_a_log_whose_stored_config_was_changed_is_refused(tmp_path, copy, message):
    r = hil("run", "--out", tmp_path, "--name", "s", "--trials", "2", "--set", "task.T=0.05", timeout=300)
    assert r.returncode == 0, r.stderr
    path = tmp_path / "s.mcap"
    data = path.read_bytes()
    at = [i for i in range(len(data)) if data.startswith(b"Q = [500", i)]
    assert len(at) == 2            # the metadata copy, then the attachment
    bad = bytearray(data)
    bad[at[copy] + 5] = ord("1")   # Q 500 -> 100, one byte
    path.write_bytes(bytes(bad))
    one_line_error(hil("run", "--resume", path, "--trials", "3"), str(path), message, "damaged")


def test_a_session_log_holds_its_model_file_not_a_path(tmp_path):
    import tomllib
    from harness.campaign import point_id
    from harness.config import from_dict
    from harness.log.analyze import open_log
    from plants.params_file import save_params_file
    model = tmp_path / "model.json"
    save_params_file(model, {"b1": 0.004})
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[task]\nT = 0.05\n[model]\nparams_file = "{model}"\nparams = {{b2 = 0.003}}\n')
    a = point_id(from_dict(tomllib.loads(cfg.read_text())))
    r = hil("run", "--config", cfg, "--out", tmp_path, "--name", "s", "--trials", "2", timeout=300)
    assert r.returncode == 0, r.stderr
    save_params_file(model, {"b1": 0.009})          # the file changes after the session
    assert point_id(from_dict(tomllib.loads(cfg.read_text()))) != a   # a campaign sees new contents
    r = hil("run", "--resume", tmp_path / "s.mcap", "--trials", "3", timeout=300)
    assert r.returncode == 0, r.stderr
    for name in ("s.mcap", "s.r1.mcap"):
        log = open_log(tmp_path / name)
        stored = tomllib.loads(log.config_toml())["model"]
        assert stored.get("params_file", "") == "" and stored["params"] == {"b1": 0.004, "b2": 0.003}, name
    assert open_log(tmp_path / "s.mcap").metadata["session"]["model.params_file"] == str(model)


# ---- a model file that passes the parameter checks cannot crash a session

def model_file(tmp_path, text: str, name="m.json") -> Path:
    p = tmp_path / name
    p.write_text('{"format": "hil-oc model parameters", "version": 1, "params": ' + text + "}")
    return p


@pytest.mark.parametrize("params, message", [
    ('{"m1": 1e300}', "mass matrix is not positive definite over the workspace"),
    ('{"b1": 50, "b2": 50, "b3": 50}', "one RK4 step of 1 ms grows by"),
    ('{"k1": 1e9}', "one RK4 step of 1 ms grows by"),
])
def test_a_model_no_sweep_could_use_is_refused_at_the_start(tmp_path, params, message):
    """These passed the parameter checks and crashed after trial 0 (LinAlgError)."""
    f = model_file(tmp_path, params)
    r = hil("run", "--set", f"model.params_file={f}", "--out", tmp_path, "--name", "s")
    one_line_error(r, "config model", str(f), "the model cannot be used", message)
    assert not (tmp_path / "s.mcap").exists()


def test_a_stiff_model_is_usable_with_enough_substeps():
    from harness.config import from_dict
    with pytest.raises(UserError, match="raise model.substeps"):
        from_dict({"model": {"params": {"b1": 5.0, "b2": 5.0, "b3": 5.0}}})
    from_dict({"model": {"params": {"b1": 5.0, "b2": 5.0, "b3": 5.0}, "substeps": 20}})   # RK4 at 50 us: stable


@pytest.mark.parametrize("text, message", [
    ('{"m1": ' + "9" * 400 + "}", "parameter m1: expected a finite number, got 999"),
    ("[" * 100_000 + "]" * 100_000, "not a usable JSON file (RecursionError)"),
])
def test_a_model_file_that_cannot_be_loaded_is_one_line(tmp_path, text, message):
    f = model_file(tmp_path, text)
    one_line_error(hil("run", "--set", f"model.params_file={f}", "--out", tmp_path), message)


def test_a_model_file_has_a_size_cap(tmp_path):
    big = tmp_path / "big.json"
    big.write_text(" " * (2 << 20) + "{}")
    for f in (big, "/dev/zero"):      # /dev/zero: was killed for memory
        one_line_error(hil("run", "--set", f"model.params_file={f}", "--out", tmp_path),
                       "larger than 1024 KiB")


def test_a_huge_integer_in_the_toml_model_table_is_one_line(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[model]\nparams = {m1 = " + "9" * 400 + "}\n")
    one_line_error(hil("run", "--config", cfg, "--out", tmp_path), "model.params.m1: expected a finite number")


def test_massless_links_learn_without_crashing(tmp_path, virtual_bus):
    """m1 = m2 = m3 = 0 (the motors' and the tip's masses remain) crashed the learner after
    trial 0 (c2x = inf: a COM from a first moment over zero mass)."""
    f = model_file(tmp_path, '{"m1": 0, "m2": 0, "m3": 0}')
    cfg = short_config(tmp_path, virtual_bus, model={"params_file": str(f)}, method={"max_trials": 3},
                       output={"name": "s"})
    res = Session(cfg, out=quiet).run()
    assert len(res.outcomes) == 3 and all(o.cost == o.cost for o in res.outcomes)


def test_a_numerical_failure_in_a_sweep_aborts_cleanly(tmp_path, virtual_bus, monkeypatch):
    """Injected: the sweep before trial 1 raises LinAlgError (as an unusable model did). The
    session stops with one line, trial 0 is in the log, complete, and after it the drives got
    nothing but the safe state (every RPDO after trial 0: controlword 0, torque 0)."""
    import numpy as np
    import harness.session as session
    from harness.log.analyze import open_log

    real = session.build_method

    def failing(*a, **k):
        m = real(*a, **k)
        policy = m.next_policy

        def next_policy():
            if m.outcomes:
                raise np.linalg.LinAlgError("Matrix is not positive definite")
            return policy()
        m.next_policy = next_policy
        return m
    monkeypatch.setattr(session, "build_method", failing)
    cfg = short_config(tmp_path, virtual_bus, output={"name": "s"}, method={"max_trials": 3})
    with pytest.raises(UserError, match=r"session aborted: before trial 1: the sweep failed numerically "
                                        r"\(LinAlgError: Matrix is not positive definite\)"):
        Session(cfg, out=quiet).run()
    log = open_log(tmp_path / "s.mcap")
    assert not log.truncated and not log.damaged
    assert [t["trial"] for t in log.trials() if t["complete"]] == [0]
    assert any(m["kind"] == "aborted" for _, m in log.topic("/session/event"))
    fr = log.frames()
    rpdo = fr[(fr["id"] >= 0x201) & (fr["id"] <= 0x203) & (fr["trial"] >= 1)]
    assert all(not any(bytes(r["data"][:r["dlc"]])) for r in rpdo), rpdo


def test_a_model_the_learner_did_not_identify_is_loaded_with_a_warning(tmp_path):
    from harness.log.analyze import open_log
    from plants.params_file import save_params_file
    f = tmp_path / "m.json"
    save_params_file(f, {"b1": 0.004}, trust={"identified": False, "why": "D11 known to +-16% only"})
    r = hil("run", "--set", f"model.params_file={f}", "--set", "task.T=0.05", "--trials", "1",
            "--out", tmp_path, "--name", "s")
    assert r.returncode == 0, r.stderr
    warn = [x for x in r.stderr.splitlines() if x.startswith("hil: warning: ")]
    assert len(warn) == 1 and "did not identify this model (D11 known to +-16% only)" in warn[0], r.stderr
    events = [m for _, m in open_log(tmp_path / "s.mcap").topic("/session/event") if m["kind"] == "warning"]
    assert [m["text"] for m in events] == [warn[0].removeprefix("hil: warning: ")]


# ---- a broken FMU of either kind, given by config ------------------------------------------------

def _cut_binary(src: Path, dst: Path) -> Path:
    """`src` with its shared library cut to a third (dlopen of it would be a SIGBUS)."""
    import zipfile
    with zipfile.ZipFile(src) as z, zipfile.ZipFile(dst, "w") as out:
        for info in z.infolist():
            data = z.read(info)
            out.writestr(info, data[:len(data) // 3] if info.filename.endswith(".so") else data)
    return dst


@pytest.mark.parametrize("device", ["python", "fmu"])
@pytest.mark.parametrize("broken", ["garbage", "cut binary"])
def test_a_broken_fmu_in_the_config_is_one_line_before_any_rig(tmp_path, device, broken):
    from can_bridge.device.bus_fmu import ensure_bus_fmu
    from fmus.build import ensure_fmu

    key = "plant.bus_fmu" if device == "fmu" else "plant.fmu"
    if broken == "garbage":
        bad = tmp_path / "x.fmu"
        bad.write_bytes(b"not an fmu")
        want = ["not a zip archive", str(bad)]
    else:
        bad = _cut_binary(ensure_bus_fmu() if device == "fmu" else ensure_fmu(), tmp_path / "cut.fmu")
        want = ["truncated", "expected a complete shared library"]
    r = hil("run", "--trials", "1", "--set", f"plant.device={device}", "--set", f"{key}={bad}",
            "--out", tmp_path / "logs", "--name", "x")
    one_line_error(r, *want)
    assert not (tmp_path / "logs" / "x.mcap").exists()
