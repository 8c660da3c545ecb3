"""A real session's log survives what a real rig does to it: cut at random bytes, `kill -9`
of `hil run` mid-session (its writer process then finishes the file); every completed
trial is recovered, and resume continues."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness.log.analyze import open_log
from harness.config import Config
from harness.log.writer import McapLog
from harness.session import Session

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def real_log(tmp_path_factory):
    """A 4-trial session, and the file size when each trial's flush returned."""
    tmp = tmp_path_factory.mktemp("real")
    sizes = []
    flush_wait = McapLog.flush_wait

    def recording(self):
        pending = self._pending
        flush_wait(self)
        if pending:
            sizes.append(os.path.getsize(self.path))

    mp = pytest.MonkeyPatch()
    mp.setattr(McapLog, "flush_wait", recording)
    try:
        cfg = Config().with_overrides(task={"T": 0.1}, method={"max_trials": 4, "alpha_policy": "paper"},
                                      output={"dir": str(tmp), "name": "real"},
                                      wire={"bus": "virtual:crash-safety"})
        res = Session(cfg, out=lambda *_: None).run()
    finally:
        mp.undo()
    # the flushes after the trials (the first one after the log's start is not a trial's)
    return res.path, sizes[-4:], cfg


def test_cuts_of_a_real_log_recover_exactly_the_trials_before_them(real_log, tmp_path):
    path, trial_end, _ = real_log
    data = path.read_bytes()
    rng = random.Random(7)
    for cut in sorted(rng.randrange(len(data)) for _ in range(20)):
        cut_file = tmp_path / f"cut{cut}.mcap"
        cut_file.write_bytes(data[:cut])
        if cut < 8:
            continue   # not even the magic: no log at all
        log = open_log(cut_file)
        done = [t["trial"] for t in log.trials() if t["complete"]]
        flushed = [k for k, end in enumerate(trial_end) if end <= cut]
        # every flushed trial; and the one being flushed if its chunk (not yet its index
        # records) is wholly before the cut
        assert done in (flushed, flushed + [len(flushed)]), (cut, trial_end, done)
        assert log.metadata.get("config") or cut < trial_end[0]


def test_resume_from_a_cut_log_continues(real_log, tmp_path):
    path, trial_end, cfg = real_log
    cut_file = tmp_path / "cut.mcap"
    cut_file.write_bytes(path.read_bytes()[: (trial_end[1] + trial_end[2]) // 2])
    s = Session.resume(cut_file, out=lambda *_: None)
    assert len(s.replay) == 2
    res = s.run()
    assert [o.trial for o in res.outcomes] == [0, 1, 2, 3]


def test_kill_9_of_hil_run_keeps_every_printed_trial(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "harness.cli", "run", "--set", "task.T=0.2",
                          "--trials", "30", "--out", str(tmp_path), "--name", "k9"],
                         cwd=ROOT, stdout=subprocess.PIPE, text=True, env=env)
    printed = 0
    for line in p.stdout:
        if line.startswith("trial "):
            printed += 1
            if printed == 3:
                break
    p.send_signal(signal.SIGKILL)
    p.wait()
    # the log's writer process outlives the session: it writes what it was given, then
    # finishes the file
    deadline = time.monotonic() + 20
    log = open_log(tmp_path / "k9.mcap")
    while log.truncated and time.monotonic() < deadline:
        time.sleep(0.1)
        log = open_log(tmp_path / "k9.mcap")
    assert not log.truncated, log.recovered
    assert sum(t["complete"] for t in log.trials()) >= 3
    r = subprocess.run([sys.executable, "-m", "harness.cli", "analyze", str(tmp_path / "k9.mcap")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "trials" in r.stdout


def test_a_damaged_trial_in_a_real_log(real_log, tmp_path):
    """One flipped byte in trial 1's chunk of a real session log: `hil analyze` reports every
    other trial, names trial 1 damaged and exits 1; resume goes on after trial 0 and says
    why it does not replay the intact trials 2 and 3."""
    import json
    from mcap.reader import make_reader

    path, _, _ = real_log
    whole = open_log(path)
    t1 = next(t for t, m in whole.topic("/trial/summary") if m["trial"] == 1)
    with open(path, "rb") as fh:    # mcap's own index: the chunk that holds trial 1's summary
        c = next(c for c in make_reader(fh).get_summary().chunk_indexes
                 if c.message_start_time <= t1 <= c.message_end_time)
    data = bytearray(path.read_bytes())
    data[c.chunk_start_offset + c.chunk_length // 2] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    r = subprocess.run([sys.executable, "-m", "harness.cli", "analyze", str(bad), "--json", str(tmp_path / "s.json")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r
    assert "damaged: trial 1 unreadable" in r.stderr and "the 3 other trials were read" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "DAMAGED" in r.stdout and "cut short" not in r.stdout
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["damaged"] and s["damaged_trials"] == [1]
    assert [t["trial"] for t in s["trials"] if t["cost"] is not None] == [0, 2, 3]
    said = []
    resumed = Session.resume(bad, out=said.append)
    assert [t["trial"] for t in resumed.replay] == [0]
    assert said == [f"{bad}: trial 1 is damaged: resuming after trial 0; "
                    "the 2 intact trial(s) after it are not replayed"]
