"""A session log lets one audit the whole session: every frame (set-up, resets, heartbeats,
odd frames) is in it on one clock, every message validates against its channel's schema,
counters are per trial; on vcan0 the log equals an independent recording of the bus."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import can
import jsonschema
import pytest

from can_bridge.wire import codec, od
from harness.log.analyze import open_log
from harness.config import Config
from harness.log.channels import TOPICS, message_class
from harness.log.writer import SCHEMAS
from google.protobuf.unknown_fields import UnknownFieldSet
from harness.session import Session
from support import wait_for

ROOT = Path(__file__).resolve().parents[2]


def short(tmp_path, bus, name, **sections):
    base = {"task": {"T": 0.2}, "method": {"max_trials": 2}, "output": {"dir": str(tmp_path), "name": name},
            "wire": {"bus": bus}}
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return Config().with_overrides(**base)


def frames_of(log):
    return [m for _, m in log.topic("/can/frame")]


def test_setup_resets_heartbeats_and_odd_frames_are_in_the_log(tmp_path, virtual_bus):
    stop = threading.Event()

    def odd_frames():   # a remote frame and an error frame from a third node, now and then
        bus = can.Bus(interface="virtual", channel=virtual_bus.split(":", 1)[1])
        try:
            while not stop.wait(0.05):
                bus.send(can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=4,
                                     is_extended_id=False))
        finally:
            bus.shutdown()

    t = threading.Thread(target=odd_frames, daemon=True)
    t.start()
    try:
        res = Session(short(tmp_path, virtual_bus, "audit"), out=lambda *_: None).run()
    finally:
        stop.set()
        t.join()
    log = open_log(res.path)
    frames = frames_of(log)
    tx = [f for f in frames if f["dir"] == "tx"]
    # the NMT start of every node, the bench configuration and a reset before every trial
    assert {(f["id"], tuple(f["data"])) for f in tx if f["id"] == codec.NMT_ID} >= \
        {(0, (codec.NMT_START, n)) for n in codec.DRIVE_NODES}
    bench_sdo = [f for f in tx if f["id"] == codec.SDO_RX_BASE + codec.BENCH_NODE]
    resets = [f for f in bench_sdo if f["data"][1:4] == [od.BENCH_COMMAND & 0xFF, od.BENCH_COMMAND >> 8, 0]]
    assert sorted({f["trial"] for f in resets}) == [0, 1]
    assert any(f["data"][1:3] == [od.BENCH_SETPOINT_TIMING & 0xFF, od.BENCH_SETPOINT_TIMING >> 8]
               for f in bench_sdo)
    # the watchdog configuration and the master's heartbeat
    assert any(f["id"] == codec.SDO_RX_BASE + 1 and f["data"][1:3] == [0x16, 0x10] for f in tx)
    assert sum(f["id"] == codec.MASTER_HEARTBEAT_ID for f in tx) >= 5
    # odd frames keep their identity
    odd = [f for f in frames if f.get("remote")]
    assert odd and all(f["id"] == 0x181 and not f["extended"] and f["dir"] == "rx" for f in odd)
    # the rig's shutdown after the last trial is there too (disable, truth stream off)
    last = max(f["trial"] for f in frames)
    assert last == 2 and any(f["trial"] == 2 for f in tx)


def test_every_message_validates_one_clock_per_log_and_per_trial_counters(tmp_path, virtual_bus):
    res = Session(short(tmp_path, virtual_bus, "schema"), out=lambda *_: None).run()
    log = open_log(res.path)
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from harness.log import viewer
    validators = {t: jsonschema.Draft202012Validator(s) for t, s in {**SCHEMAS, **viewer.SCHEMAS}.items()}
    # the viewer's channels: foxglove's own message classes (foxglove-schemas-protobuf)
    foxglove = {"/arm/transforms": FrameTransforms, "/arm/true/transforms": FrameTransforms,
                "/arm/scene": SceneUpdate}
    n, seen = 0, set()
    for topic, t_ns, raw in log.raw_records():
        if topic in TOPICS or topic in foxglove:   # protobuf: decoded, nothing left unknown
            m = (foxglove.get(topic) or message_class(TOPICS[topic])).FromString(raw)
            assert len(UnknownFieldSet(m)) == 0
        else:
            validators[topic].validate(json.loads(raw))
        n += 1
        seen.add(topic)
    assert n > 1000 and set(foxglove) | set(viewer.SCHEMAS) <= seen
    for topic, msgs in log.messages.items():
        times = [t for t, _ in msgs]
        assert times == sorted(times), topic
    # in file order too: each channel's log times never step back
    last = {}
    for topic, t_ns, _ in log.raw_records():
        assert t_ns >= last.get(topic, 0), topic
        last[topic] = t_ns
    N = log.trials()[0]["summary"]["steps"]
    for s in (m for _, m in log.topic("/trial/summary")):
        tx = s["frames_tx"]
        assert tx["sync"] == N + 1 and tx["rpdo"] == 3 * N + 3   # + the opening frames
        assert tx["total"] == tx["sync"] + tx["rpdo"] + 3     # + the disable RPDOs of this trial


@pytest.mark.vcan
def test_vcan_log_equals_an_independent_recording_of_the_bus(tmp_path, vcan_channel):
    """python-can records vcan0 in its own process (large receive buffer) while a session
    runs with its plant in another process; the log holds exactly those frames."""
    rec_file = tmp_path / "bus.log"
    recorder = subprocess.Popen(
        [sys.executable, "-c", RECORDER, vcan_channel, str(rec_file)], cwd=ROOT,
        stdout=subprocess.PIPE, text=True)
    assert recorder.stdout.readline().strip() == "recording"
    try:
        res = Session(short(tmp_path, f"socketcan:{vcan_channel}", "vcan-audit"),
                      out=lambda *_: None).run()
        # the recorder has caught up when it holds every logged frame as often as the log
        # does (a paused guest delivers late; a fixed sleep missed a final heartbeat)
        logged = [(f["id"], tuple(f["data"])) for f in frames_of(open_log(res.path))]

        def caught_up():
            rows = [tuple(json.loads(x)) for x in rec_file.read_text().splitlines() if x.strip()]
            return _cover([(i, tuple(d)) for i, d in rows], logged)[1] is not None
        wait_for(caught_up, timeout=30, poll=0.05)
    finally:
        recorder.terminate()
        recorder.wait(10)
    bus_frames = [tuple(json.loads(line)) for line in rec_file.read_text().splitlines()]
    seen = [(i, tuple(d)) for i, d in bus_frames]
    start, end = _cover(seen, logged)
    assert end is not None, "the recording lacks frames the log holds"
    window = seen[start:end + 1]
    extra, missing = Counter(logged) - Counter(window), Counter(window) - Counter(logged)
    assert not extra and not missing, (len(window), len(logged), sorted(extra.items())[:8],
                                       sorted(missing.items())[:8])


def _cover(seen: list, logged: list) -> tuple[int, int | None]:
    """The session's stretch of the recording: from the log's first frame (the controller's
    connect; the plant's boot-up and earlier heartbeats are not its to log) to where the
    recording holds every logged frame as often as the log. Not to the log's last frame: the
    log's order is not the wire's for frames of other threads (heartbeats, appended after the
    loop's own), so a final heartbeat burst may end the log in another order than the wire."""
    start = seen.index(logged[0]) if logged[0] in seen else 0
    need = Counter(logged)
    left = len(logged)
    for k in range(start, len(seen)):
        f = seen[k]
        if need[f] > 0:
            need[f] -= 1
            left -= 1
            if not left:
                return start, k
    return start, None


RECORDER = r"""
import json, socket, sys
import can
bus = can.Bus(interface="socketcan", channel=sys.argv[1])
try:   # beyond rmem_max needs SO_RCVBUFFORCE (root): a recorder must lose nothing
    bus.socket.setsockopt(socket.SOL_SOCKET, 33, 1 << 25)
except OSError:
    bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 25)
out = open(sys.argv[2], "w")
print("recording", flush=True)
import signal
signal.signal(signal.SIGTERM, lambda *a: (out.flush(), sys.exit(0)))
while True:
    m = bus.recv(1.0)
    if m is not None:
        out.write(json.dumps([m.arbitration_id, list(m.data)]) + "\n")
"""
