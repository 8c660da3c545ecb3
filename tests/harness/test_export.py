"""`hil export`: a session's CAN traffic in the formats automotive tools read, checked by
independent readers: python-can's readers (BLF, ASC, candump, MF4), asammdf's bus-logging
extraction with the DBC (MF4), and cantools decoding the log's own frames with the DBC."""
from __future__ import annotations

import datetime as dt
import importlib.util
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from harness.config import Config
from harness.log.analyze import frame_dicts, open_log
from harness.session import Session

ROOT = Path(__file__).resolve().parents[2]
HIL = [sys.executable, "-m", "harness.cli"]
DBC = ROOT / "can_bridge" / "arm.dbc"


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Two 0.1 s trials, two error frames carrying encoder 1's id at step 10 of each."""
    d = tmp_path_factory.mktemp("export")
    cfg = Config().with_overrides(task={"T": 0.1}, method={"max_trials": 2}, output={"dir": str(d), "name": "s"},
                                  wire={"bus": "virtual:export-test"})
    cfg = cfg.with_faults("error_frame:encoder1,n=2,steps=10")
    return Session(cfg, out=lambda *_: None).run().path


def export(log, fmt, tmp_path):
    out = tmp_path / f"x.{fmt}"
    r = subprocess.run(HIL + ["export", str(log), "--format", fmt, "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out, r.stdout


HAVE_ASAMMDF = importlib.util.find_spec("asammdf") is not None


def test_every_format_holds_every_frame_and_says_how_many(session, tmp_path):
    frames = open_log(session).frames()
    readers = {"blf": can.BLFReader, "asc": can.ASCReader, "log": can.CanutilsLogReader}
    if HAVE_ASAMMDF:
        readers["mf4"] = can.io.MF4Reader
    for fmt, reader in readers.items():
        out, stdout = export(session, fmt, tmp_path)
        got = list(reader(str(out)))
        assert stdout.strip() == f"wrote {out} ({len(frames)} frames)", stdout
        assert len(got) == len(frames), fmt
        data = [m for m in got if not m.is_error_frame]
        want = [f for _, f in frame_dicts(frames) if not f["error"]]
        assert [m.arbitration_id for m in data] == [f["id"] for f in want], fmt
        assert [bytes(m.data) for m in data] == [bytes(f["data"]) for f in want], fmt
        assert sum(m.is_error_frame for m in got) == 4, fmt


@pytest.mark.skipif(not HAVE_ASAMMDF, reason="the mf4 extra (asammdf) is not installed: pip install -e '.[mf4]'")
def test_mf4_decodes_into_signals_with_the_dbc(session, tmp_path):
    """asammdf's bus-logging extraction of the MF4, with the DBC, gives per message the same
    physical values as cantools decoding the log's frames (drive torque, encoder angle)."""
    from asammdf import MDF
    out, _ = export(session, "mf4", tmp_path)
    ext = MDF(str(out)).extract_bus_logging({"CAN": [(str(DBC), 0)]})
    db = cantools.database.load_file(str(DBC))
    frames = open_log(session).frames()
    for fid, signal in ((0x181, "TorqueActual"), (0x191, "Angle"), (0x202, "TargetTorque")):
        msg = db.get_message_by_frame_id(fid)
        rows = frames[(frames["id"] == fid) & ((frames["flags"] & 0x08) == 0)]
        want = [msg.decode(bytes(r["data"][:r["dlc"]]))[signal] for r in rows]
        group = next(i for i, g in enumerate(ext.groups) if f"message {msg.name} " in (g.channel_group.comment or ""))
        got = ext.get(signal, group=group).samples
        assert len(want) > 100 and np.allclose(got, want), (fid, signal)


def test_asc_header_is_the_measurement_start_and_candump_names_the_bus(session, tmp_path):
    first = open_log(session).frames()["t_ns"].min() / 1e9
    asc, _ = export(session, "asc", tmp_path)
    head = asc.read_text().splitlines()[0]
    stamp = dt.datetime.fromtimestamp(first)
    assert head.startswith("date ") and stamp.strftime("%b %d") in head and stamp.strftime("%H:%M:%S") in head, head
    log, _ = export(session, "log", tmp_path)
    assert log.read_text().split(maxsplit=2)[1] == "export-test"      # virtual:export-test's channel


def test_error_frames_are_counted_as_errors_only(session):
    log = open_log(session)
    assert log.frame_counts["errors"] == 4
    rx_191 = int(np.count_nonzero((log.frames()["id"] == 0x191) & ((log.frames()["flags"] & 0x08) == 0)))
    assert log.frames_by_id[0x191] == rx_191
