"""The session as Foxglove shows it (harness/log/viewer.py), checked by independent tools:
foxglove-schemas-protobuf decodes the arm's channels (tests/harness/test_log_audit.py),
urdf-parser-py reads the URDF, the kinematics of plants.arm reproduce the transforms' tip,
the layout names only what a real log holds, and a `websockets` client receives the live
stream."""
from __future__ import annotations

import json
import re
import struct
import threading
from pathlib import Path

import numpy as np
import pytest

from harness.config import Config
from harness.log.analyze import open_log
from harness.log.viewer import layout_json
from harness.session import Session
from plants.arm import ArmModel

ROOT = Path(__file__).resolve().parents[2]


def config(tmp_path, name, **method):
    return Config().with_overrides(task={"T": 0.3}, method={"max_trials": 3, **method},
                                   output={"dir": str(tmp_path), "name": name},
                                   wire={"bus": f"virtual:viewer-{name}"})


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("viewer")
    return open_log(Session(config(d, "s"), out=lambda *_: None).run().path)


def test_the_urdf_is_the_parameter_tables_arm(session):
    from urdf_parser_py.urdf import URDF
    robot = URDF.from_xml_string(session.attachments["arm.urdf"].decode())
    cfg = Config()
    p = cfg.model.arm_params()
    offsets = [j.origin.xyz[0] for j in robot.joints]
    assert offsets == pytest.approx([0.0, p.l1, p.l2, p.l3])
    assert [j.type for j in robot.joints] == ["revolute"] * 3 + ["fixed"]
    assert [round(lk.visual.geometry.size[0], 6) for lk in robot.links if lk.visual] == \
        pytest.approx([p.l1, p.l2, p.l3])


def _tip(msg) -> np.ndarray:
    """The tip's position by composing the frame transforms world -> ... -> tip."""
    pos, ang = np.zeros(2), 0.0
    for tf in msg.transforms:
        pos = pos + np.array([np.cos(ang), np.sin(ang)]) * tf.translation.x
        ang += 2 * np.arctan2(tf.rotation.z, tf.rotation.w)
    return pos


def test_the_transforms_put_the_tip_where_the_measured_angles_do(session):
    """Independent truth: plants.arm's forward kinematics of the logged step's state."""
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    arm = ArmModel(Config().model.arm_params())
    steps = {int(t): r for rows in session.steps.values() for t, r in zip(rows["_log_time"], rows)}
    n = 0
    for topic, t, raw in session.raw_records():
        if topic == "/arm/transforms":
            msg = FrameTransforms.FromString(raw)
            assert [tf.child_frame_id for tf in msg.transforms] == ["link1", "link2", "link3", "tip"]
            np.testing.assert_allclose(_tip(msg), arm.ee(np.array(steps[t]["x"][:3])), atol=1e-9)
            n += 1
    assert n == 3 * 16          # 50 Hz of 0.3 s trials, both ends included


def test_the_layout_names_only_what_the_log_holds(session):
    """Every topic and message path the shipped layout refers to is a channel of a real log,
    and the path's fields are in its schema (JSON Schema properties, protobuf fields)."""
    from google.protobuf import descriptor_pb2
    shipped = (ROOT / "docs" / "foxglove" / "hil-oc-layout.json").read_text()
    assert json.loads(shipped) == json.loads(layout_json())      # the shipped one is the generated one
    refs = []

    def walk(node, key=None):
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "topics" and isinstance(v, dict):
                    refs.extend(v)
                walk(v, k)
        elif isinstance(node, list):
            for v in node:
                walk(v, key)
        elif isinstance(node, str) and key in ("value", "topicPath", "followTf") and node.startswith("/"):
            refs.append(node)
    walk(json.loads(shipped))
    assert len(refs) >= 12
    topics = set(session.encodings)
    for ref in refs:
        topic = max((t for t in topics if ref == t or ref.startswith(t + ".")), key=len, default=None)
        assert topic, (ref, sorted(topics))
        path = [p for p in re.split(r"[.\[\]]", ref[len(topic):]) if p and not p.isdigit()]
        schema = session.schemas[topic]
        for name in path:
            if session.encodings[topic] == "json":
                props = json.loads(schema)["properties"]
                assert name in props, (ref, name)
            else:
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema)
                fields = {f.name for fd in fds.file for m in fd.message_type for f in m.field}
                assert name in fields, (ref, name)


def test_analyze_writes_the_layout(session, tmp_path):
    import subprocess
    import sys
    out = tmp_path / "sub" / "layout.json"
    r = subprocess.run([sys.executable, "-m", "harness.cli", "analyze", str(session.path),
                        "--foxglove-layout", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text()) == json.loads(layout_json())


def _listen(port, seen: dict, subscribed: threading.Event, stall: bool = False):
    """A Foxglove WebSocket client of its own (websockets): the subprotocol the server
    offers, subscribe to every advertised channel, count and decode what comes."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
        seen["subprotocol"] = ws.subprotocol
        chans = {}
        try:
            while True:
                m = ws.recv(timeout=60)
                if isinstance(m, str):
                    d = json.loads(m)
                    if d.get("op") == "advertise":
                        chans.update({c["id"]: c for c in d["channels"]})
                        ws.send(json.dumps({"op": "subscribe",
                                            "subscriptions": [{"id": i, "channelId": i} for i in chans]}))
                        subscribed.set()
                        if stall:          # a viewer that never reads again
                            threading.Event().wait(30)
                            return
                elif m[0] == 1:
                    sid, = struct.unpack_from("<I", m, 1)
                    seen.setdefault(chans[sid]["topic"], []).append(m[13:])
        except (ConnectionClosed, TimeoutError):
            return


@pytest.mark.parametrize("stall", [False, True])
def test_live_streams_the_session_and_a_viewer_cannot_hold_it_up(tmp_path, monkeypatch, stall):
    """The session waits (an injected wait, not the clock) before its first trial until the
    client has subscribed; the client then receives the trials' verdicts and the arm's
    transforms, decodable. A client that subscribes and never reads changes nothing: the
    session's costs are those of the same session without --live."""
    import harness.session as session_mod
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    subscribed = threading.Event()
    real = session_mod.build_method

    def waiting(*a, **k):
        m = real(*a, **k)
        policy = m.next_policy

        def next_policy():
            assert subscribed.wait(60), "no client subscribed"
            return policy()
        m.next_policy = next_policy
        return m
    monkeypatch.setattr(session_mod, "build_method", waiting)
    seen, threads = {}, []

    def out(*args):
        text = " ".join(map(str, args))
        if text.startswith("live: ws://127.0.0.1:"):
            port = int(text.split(":")[3].split()[0])
            threads.append(threading.Thread(target=_listen, args=(port, seen, subscribed, stall), daemon=True))
            threads[-1].start()
    res = Session(config(tmp_path, "live"), out=out, live=0).run()
    monkeypatch.setattr(session_mod, "build_method", real)
    plain = Session(config(tmp_path, "plain"), out=lambda *_: None).run()
    assert [o.cost for o in res.outcomes] == [o.cost for o in plain.outcomes]
    if stall:
        return
    threads[0].join(60)
    assert seen["subprotocol"] in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    verdicts = [json.loads(b) for b in seen["/trial/verdict"]]
    assert [v["trial"] for v in verdicts] == [0, 1, 2]
    assert [v["cost"] for v in verdicts] == pytest.approx([o.cost for o in res.outcomes])
    tfs = [FrameTransforms.FromString(b) for b in seen["/arm/transforms"]]
    assert len(tfs) == 3 * 16 and all(len(t.transforms) == 4 for t in tfs)
