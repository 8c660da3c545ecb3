"""The session log writer (harness.log.writer.McapLog) without a session: every trial is on
disk when flush() returns, also after kill -9, and a write error (file-size limit, full
disk) is a one-line UserError from flush()/close(), never a hang, with the trials flushed
before it still readable.

Run as a script, this file is the child process of the kill -9 and file-size tests.
"""
from __future__ import annotations

import errno
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:          # the child processes run this file as a script
    sys.path.insert(0, str(ROOT))

from harness.log.analyze import open_log  # noqa: E402
from harness.log.writer import McapLog, stamp  # noqa: E402
from plants.errors import UserError  # noqa: E402

CONFIG = "[task]\nT = 0.02\n"
T0 = 1_700_000_000_000_000_000


def fake_bundle(k: int, N: int = 20, seed: int = 0) -> dict:
    """A trial's arrays shaped like session._log_trial's bundle (N steps, 3 drives)."""
    rng = np.random.default_rng(seed * 1000 + k)
    t0_ns = T0 + k * 10**9
    t_meas = np.arange(N + 1) * 1e-3
    frames = [(t0_ns + i * 10**6, "tx" if i % 2 else "rx", 0x180 + i % 4, False, False, 8,
               bytes(rng.integers(0, 256, 8, dtype=np.uint8)), False) for i in range(2 * N)]
    q = rng.standard_normal((N + 1, 3))
    return {"trial": k, "t0_ns": t0_ns, "t0_perf": 0.0, "frames": frames,
            "x": rng.standard_normal((N + 1, 6)), "x_ref": rng.standard_normal((N + 1, 6)),
            "u": rng.standard_normal((N, 3)), "u_sent": rng.standard_normal((N, 3)),
            "du": rng.standard_normal((N, 3)), "compute": rng.uniform(1e-5, 1e-4, N),
            "slack": rng.uniform(1e-4, 9e-4, N), "miss": np.zeros(N, bool), "t_meas": t_meas,
            "enc_raw": rng.integers(0, 4096, (N + 1, 3)), "enc_valid": np.ones((N + 1, 3), bool),
            "truth": {"q": q, "qd": rng.standard_normal((N + 1, 3)), "x_E": q[:, 0], "y_E": q[:, 1]}}


def fake_summary(k: int, N: int = 20) -> dict:
    t = T0 + k * 10**9 + N * 10**6
    return {"timestamp": stamp(t), "trial": k, "method": "hiloc", "cost": 1.0 / (k + 1),
            "cost_true": 1.0 / (k + 1) + 1e-3, "alpha": 0.03125, "accepted": True, "du_sum": 0.5,
            "cost_change": -0.1, "sweep_ms": 12.0, "steps": N, "wall_s": 0.3, "aborted": False,
            "abort_reason": "", "misses": 0, "filled_steps": 0, "compute_p50_us": 40.0,
            "compute_p99_us": 90.0, "compute_max_us": 99.0,
            "frames_tx": {"sync": N + 1, "rpdo": 3 * N, "total": 4 * N + 1},
            "frames_rx": {"tpdo": 3 * N + 3, "total": 6 * N + 6}, "done": False, "reason": ""}


def new_log(path, replace: bool = False) -> McapLog:
    return McapLog(path, CONFIG, {"method": "hiloc", "bus": "virtual"}, b"<fmiModelDescription/>",
                   replace=replace)


def log_trial(log: McapLog, k: int, N: int = 20, seed: int = 0) -> None:
    """As session._log_trial does it: the trial's arrays, then its summary, then flush."""
    log.put_trial(fake_bundle(k, N, seed))
    log.put("/trial/summary", T0 + k * 10**9 + N * 10**6, fake_summary(k, N))
    log.flush()


def complete(log) -> list[int]:
    return [t["trial"] for t in log.trials() if t["complete"]]


# ---- in process ---------------------------------------------------------------------------

def test_metadata_is_on_disk_when_the_constructor_returns(tmp_path):
    path = tmp_path / "m.mcap"
    log = new_log(path)
    try:
        got = open_log(path)      # a second reader of the file while it is being written
        assert got.metadata["config"] == {"toml": CONFIG}
        assert got.metadata["session"] == {"method": "hiloc", "bus": "virtual"}
        assert got.attachments == {"config.toml": CONFIG.encode(),
                                   "modelDescription.xml": b"<fmiModelDescription/>"}
        assert got.truncated and complete(got) == []
    finally:
        log.close()


def test_each_flush_puts_the_trial_on_disk(tmp_path):
    path = tmp_path / "f.mcap"
    log = new_log(path)
    for k in range(4):
        if k % 2:
            log_trial(log, k)
        else:                                         # as the session: ask now, wait later
            log.put_trial(fake_bundle(k))
            log.put("/trial/summary", T0 + k * 10**9 + 20 * 10**6, fake_summary(k))
            log.flush_begin()
            log.flush_wait()
        got = open_log(path)                          # while the writer is still open
        assert complete(got) == list(range(k + 1)), got.recovered
        assert got.truncated and "cut between records" in got.recovered
        assert len(got.topic("/plant/truth")) == 21 * (k + 1)
    log.put("/session/event", T0 + 10**10, {"timestamp": stamp(T0 + 10**10), "kind": "finish", "text": ""})
    log.close()
    got = open_log(path)
    assert not got.truncated and got.recovered.endswith("complete")
    assert complete(got) == [0, 1, 2, 3]
    assert [m["kind"] for _, m in got.topic("/session/event")] == ["finish"]
    assert len(log.encode_s) == 4 and all(t > 0 for t in log.encode_s)


def test_a_dead_writer_is_a_one_line_error_at_the_next_flush_and_close(tmp_path):
    path = tmp_path / "e.mcap"
    log = new_log(path)
    log_trial(log, 0)
    log_trial(log, 1)
    os.kill(log._proc.pid, signal.SIGKILL)   # the writer process dies (OOM killer, a bug)
    log._proc.wait(timeout=10)
    t = time.monotonic()
    with pytest.raises(UserError) as e:
        log.put_trial(fake_bundle(2))
        log.flush()
    msg = str(e.value)
    assert msg == f"log {path}: the writer process stopped" and "\n" not in msg
    with pytest.raises(UserError, match="writer process stopped"):
        log.close()
    assert time.monotonic() - t < 5
    got = open_log(path)
    assert complete(got) == [0, 1] and got.truncated


def test_an_unwritable_file_is_a_user_error_at_once():
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    with pytest.raises(UserError, match=r"^log /dev/full: cannot write \(No space left on device\)$"):
        new_log("/dev/full", replace=True)     # a full disk (the file may be replaced)


# ---- child processes: kill -9 and a file-size limit ---------------------------------------

def _child(mode: str, path: str) -> int:
    if mode == "kill":
        log = new_log(path)
        print(f"writer {log._proc.pid}", flush=True)
        k = 0
        while True:            # until killed; bigger trials so the kill lands mid-write
            log_trial(log, k, N=400)
            print(f"flushed {k + 1}", flush=True)
            k += 1
    # mode "fsize": a limit a few kB past the end of a file of two trials (the writer
    # process inherits it); the same trials written once to measure that size
    dry = new_log(path + ".dry")
    for k in range(2):
        log_trial(dry, k, N=400)
    limit = os.path.getsize(path + ".dry") + 3000
    dry.close()
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # write() then fails with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    log = new_log(path)
    try:
        for k in range(6):
            log_trial(log, k, N=400)
            print(f"flushed {k + 1}", flush=True)
        log.close()
    except UserError as exc:
        try:
            log.close()
        except UserError:
            pass
        print(exc, flush=True)
        return 2
    return 0


def _spawn(mode: str, path: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, __file__, mode, str(path)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _kill_after_three_flushes(path: Path, writer_too: bool):
    p = _spawn("kill", path)
    flushed = writer = 0
    try:
        deadline = time.monotonic() + 30
        while flushed < 3 and time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            key, value = line.split()
            if key == "writer":
                writer = int(value)
            else:
                flushed = int(value)
        assert writer > 0, "the child did not name its writer process"
        if writer_too:        # both at once: the file is cut wherever the writer was
            os.kill(writer, signal.SIGKILL)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert flushed >= 3, p.stderr.read()
    assert p.returncode == -signal.SIGKILL
    return writer


def _check_flushed_trials(got) -> None:
    done = complete(got)
    assert done[:3] == [0, 1, 2] and done == list(range(len(done))), got.recovered
    assert got.metadata["config"] == {"toml": CONFIG}
    for t in got.trials():
        if t["complete"]:
            assert t["X"].shape == (401, 6) and t["U"].shape == (400, 3)


def test_kill_9_of_the_session_keeps_every_flushed_trial_and_the_writer_finishes_the_file(tmp_path):
    path = tmp_path / "k.mcap"
    writer = _kill_after_three_flushes(path, writer_too=False)
    deadline = time.monotonic() + 20          # the orphaned writer: end of its pipe, then done
    while time.monotonic() < deadline:
        try:
            os.kill(writer, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    got = open_log(path)
    assert not got.truncated, got.recovered
    _check_flushed_trials(got)


def test_kill_9_of_the_session_and_its_writer_keeps_every_flushed_trial(tmp_path):
    path = tmp_path / "k2.mcap"
    _kill_after_three_flushes(path, writer_too=True)
    got = open_log(path)
    assert got.truncated
    _check_flushed_trials(got)


def test_file_size_limit_is_a_one_line_user_error(tmp_path):
    path = tmp_path / "z.mcap"
    p = _spawn("fsize", path)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 2, out + err
    lines = out.strip().splitlines()
    assert lines[:2] == ["flushed 1", "flushed 2"], out
    assert lines[-1] == f"log {path}: cannot write (File too large)", out
    assert "Traceback" not in err, err
    got = open_log(path)
    assert complete(got) == [0, 1], got.recovered
    assert got.truncated and got.metadata["session"]["method"] == "hiloc"


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1], sys.argv[2]))
