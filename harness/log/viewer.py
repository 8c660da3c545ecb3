"""What Foxglove (or Lichtblick) needs to show a session: the arm in its 3D panel, the
desired and the best path, the tracking error, a per-trial verdict, a layout that opens
ready, and a live WebSocket server.

The arm is drawn from standard schemas (foxglove-schemas-protobuf): `/arm/transforms`
(FrameTransforms: world -> link1 -> link2 -> link3 -> tip, the measured joint angles) and,
on the bench, `/arm/true/transforms` (the same tree under `true/`, from the ground truth),
both at VIEW_HZ decimated from the trial's 1 kHz steps; `/arm/scene` (SceneUpdate) holds
the links as boxes in those frames (the true arm ghosted), the desired end-effector path and
the best accepted trial's path. `/arm/ee` (JSON) the end effector, the desired point and the
error at the same rate; `/trial/verdict` (JSON) one message per trial: cost, log10 cost,
accepted. The arm's URDF (from the parameter table's lengths) is an attachment, `arm.urdf`.

Everything here is computed in the log's writer process (harness/log/writer.py) from what
it is given anyway, so neither the session's hot loop nor its offline sweep pays for it;
the live server (`hil run --live`) is another sink of the same messages in that process.
"""
from __future__ import annotations

import json
import math
import queue
import threading
import time

import numpy as np

VIEW_HZ = 50           # a viewer plays 50-100 Hz smoothly (100 Hz cost the writer 35 ms a trial)
LINK_WIDTH = 0.03      # m, the boxes drawn for the links
ARM_COLOR = (0.15, 0.35, 0.85, 1.0)
GHOST_COLOR = (0.6, 0.6, 0.6, 0.35)
DESIRED_COLOR = (0.85, 0.1, 0.1, 1.0)
BEST_COLOR = (0.0, 0.0, 0.0, 1.0)

# the JSON channels of the viewer (the protobuf ones carry foxglove's own schemas)
SCHEMAS = {
    "/arm/ee": {
        "title": "hil_oc.EndEffector",
        "description": "the measured end effector, the desired point and the error, decimated",
        "type": "object",
        "properties": {"trial": {"type": "integer"}, "j": {"type": "integer"},
                       "x_E": {"type": "number"}, "y_E": {"type": "number"},
                       "x_des": {"type": "number"}, "y_des": {"type": "number"},
                       "e_x": {"type": "number"}, "e_y": {"type": "number"},
                       "error": {"type": "number"}},
    },
    "/trial/verdict": {
        "title": "hil_oc.TrialVerdict",
        "description": "one message per trial: its cost and whether the method accepted it",
        "type": "object",
        "properties": {"trial": {"type": "integer"}, "cost": {"type": ["number", "null"]},
                       "log10_cost": {"type": ["number", "null"]}, "accepted": {"type": "integer"},
                       "verdict": {"type": "string"}},
    },
}
PROTO = {"/arm/transforms": "foxglove.FrameTransforms", "/arm/true/transforms": "foxglove.FrameTransforms",
         "/arm/scene": "foxglove.SceneUpdate"}


def geometry(model_lengths, true_lengths, desired: np.ndarray, dt: float) -> dict:
    """What the writer needs to draw a session (plain values: it crosses a pipe)."""
    step = max(int(round(1.0 / (VIEW_HZ * dt))), 1)
    return {"lengths": [float(v) for v in model_lengths],
            "true_lengths": None if true_lengths is None else [float(v) for v in true_lengths],
            "desired": np.asarray(desired, float).tolist(), "every": step}


def urdf(lengths, name: str = "hil_oc_arm") -> str:
    """The arm as URDF: three revolute joints about z, links as boxes along x."""
    w = LINK_WIDTH
    links, joints = [], []
    parent = "world"
    links.append('  <link name="world"/>')
    for i, length in enumerate(lengths, start=1):
        origin = 0.0 if i == 1 else float(lengths[i - 2])
        links.append(f'  <link name="link{i}"><visual><origin xyz="{length / 2:.6g} 0 0"/><geometry>'
                     f'<box size="{length:.6g} {w:g} {w:g}"/></geometry></visual></link>')
        joints.append(f'  <joint name="joint{i}" type="revolute"><parent link="{parent}"/><child link="link{i}"/>'
                      f'<origin xyz="{origin:.6g} 0 0"/><axis xyz="0 0 1"/>'
                      f'<limit lower="-3.1416" upper="3.1416" effort="0.2" velocity="10"/></joint>')
        parent = f"link{i}"
    links.append('  <link name="tip"/>')
    joints.append(f'  <joint name="tip" type="fixed"><parent link="link3"/><child link="tip"/>'
                  f'<origin xyz="{float(lengths[-1]):.6g} 0 0"/></joint>')
    return f'<?xml version="1.0"?>\n<robot name="{name}">\n' + "\n".join(links + joints) + "\n</robot>\n"


def descriptor_set(full_name: str) -> bytes:
    """The FileDescriptorSet of a foxglove message (its MCAP schema), dependencies first."""
    from google.protobuf import descriptor_pb2
    cls = _message(full_name)
    files, seen = [], set()

    def add(fd):
        if fd.name in seen:
            return
        for dep in fd.dependencies:
            add(dep)
        seen.add(fd.name)
        p = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(p)
        files.append(p)
    add(cls.DESCRIPTOR.file)
    return descriptor_pb2.FileDescriptorSet(file=files).SerializeToString()


def _message(full_name: str):
    import importlib
    name = full_name.split(".")[-1]
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)


def _stamp(msg, t_ns: int) -> None:
    msg.seconds, msg.nanos = divmod(int(t_ns), 1_000_000_000)


def _transforms(q: np.ndarray, lengths, t_ns: int, prefix: str) -> bytes:
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    msg = FrameTransforms()
    parent, offset = "world", 0.0
    for i in range(3):
        tf = msg.transforms.add()
        _stamp(tf.timestamp, t_ns)
        tf.parent_frame_id, tf.child_frame_id = parent, f"{prefix}link{i + 1}"
        tf.translation.x = offset
        tf.rotation.z, tf.rotation.w = math.sin(q[i] / 2), math.cos(q[i] / 2)
        parent, offset = tf.child_frame_id, float(lengths[i])
    tf = msg.transforms.add()
    _stamp(tf.timestamp, t_ns)
    tf.parent_frame_id, tf.child_frame_id = parent, f"{prefix}tip"
    tf.translation.x = offset
    tf.rotation.w = 1.0
    return msg.SerializeToString()


def _ee(q: np.ndarray, lengths) -> np.ndarray:
    th = np.cumsum(q, axis=-1)
    L = np.asarray(lengths, float)
    return np.stack([(L * np.cos(th)).sum(-1), (L * np.sin(th)).sum(-1)], axis=-1)


def _color(c, rgba) -> None:
    c.r, c.g, c.b, c.a = rgba


def _line(entity, points, rgba, thickness=0.004) -> None:
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    line = entity.lines.add()
    line.type = LinePrimitive.LINE_STRIP
    line.thickness = thickness
    line.pose.orientation.w = 1.0
    _color(line.color, rgba)
    for x, y in points:
        p = line.points.add()
        p.x, p.y = float(x), float(y)


def scene_start(geom: dict, t_ns: int) -> bytes:
    """The links as boxes in their frames (the true arm ghosted under true/), and the
    desired path in the world frame."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    msg = SceneUpdate()
    arms = [("", geom["lengths"], ARM_COLOR)]
    if geom["true_lengths"] is not None:
        arms.append(("true/", geom["true_lengths"], GHOST_COLOR))
    for prefix, lengths, rgba in arms:
        for i, length in enumerate(lengths, start=1):
            e = msg.entities.add()
            _stamp(e.timestamp, t_ns)
            e.frame_id, e.id, e.frame_locked = f"{prefix}link{i}", f"{prefix}link{i}", True
            cube = e.cubes.add()
            cube.pose.position.x = length / 2
            cube.pose.orientation.w = 1.0
            cube.size.x, cube.size.y, cube.size.z = length, LINK_WIDTH, LINK_WIDTH
            _color(cube.color, rgba)
    e = msg.entities.add()
    _stamp(e.timestamp, t_ns)
    e.frame_id, e.id = "world", "desired path"
    _line(e, geom["desired"][:: geom["every"]], DESIRED_COLOR)
    return msg.SerializeToString()


def scene_best(points, trial: int, t_ns: int) -> bytes:
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    msg = SceneUpdate()
    e = msg.entities.add()
    _stamp(e.timestamp, t_ns)
    e.frame_id, e.id = "world", "best trial path"
    e.metadata.add(key="trial", value=str(trial))
    _line(e, points, BEST_COLOR, 0.003)
    return msg.SerializeToString()


class Viewer:
    """The viewer's messages of a session, in the writer process: `start()` once, `trial()`
    per trial bundle, `summary()` per trial summary; each returns (topic, t_ns, bytes)."""

    def __init__(self, geom: dict):
        self.geom = geom
        self.paths: dict[int, list] = {}      # trial -> its end-effector path, decimated
        self.best = math.inf
        self.best_scene = b""

    def start(self, t_ns: int) -> list:
        return [("/arm/scene", t_ns, scene_start(self.geom, t_ns))]

    def scene_now(self, t_ns: int) -> list:
        """The scene as it stands (a viewer that connected late has not seen it)."""
        return self.start(t_ns) + ([("/arm/scene", t_ns, self.best_scene)] if self.best_scene else [])

    def trial(self, b: dict, t_step: np.ndarray) -> list:
        g, out = self.geom, []
        k = np.arange(0, len(t_step), g["every"])
        x = np.asarray(b["x"], float)
        q = x[k, :3]
        ok = np.all(np.isfinite(q), axis=1)
        ee = _ee(q, g["lengths"])
        des = np.asarray(g["desired"], float)
        dk = des[np.minimum(k, len(des) - 1)]
        for i in np.flatnonzero(ok).tolist():
            t = int(t_step[k[i]])
            out.append(("/arm/transforms", t, _transforms(q[i], g["lengths"], t, "")))
            e = ee[i] - dk[i]
            out.append(("/arm/ee", t, json.dumps({
                "trial": int(b["trial"]), "j": int(k[i]), "x_E": float(ee[i, 0]), "y_E": float(ee[i, 1]),
                "x_des": float(dk[i, 0]), "y_des": float(dk[i, 1]), "e_x": float(e[0]), "e_y": float(e[1]),
                "error": float(math.hypot(*e))}).encode()))
        truth = b.get("truth")
        if truth is not None and g["true_lengths"] is not None:
            qt = np.asarray(truth["q"], float)
            for kk in k[k < len(qt)].tolist():
                t = int(t_step[min(kk, len(t_step) - 1)])
                out.append(("/arm/true/transforms", t, _transforms(qt[kk], g["true_lengths"], t, "true/")))
        self.paths = {int(b["trial"]): ee[ok].tolist()}   # the newest only: a summary follows it
        return out

    def summary(self, t_ns: int, m: dict) -> list:
        cost = m.get("cost")
        finite = isinstance(cost, (int, float)) and math.isfinite(cost) and cost > 0
        accepted = bool(m.get("accepted")) and not m.get("aborted")
        verdict = "aborted" if m.get("aborted") else "accepted" if accepted else "rejected"
        out = [("/trial/verdict", t_ns, json.dumps({
            "trial": m.get("trial"), "cost": cost if finite else None,
            "log10_cost": math.log10(cost) if finite else None, "accepted": int(accepted),
            "verdict": verdict}).encode())]
        trial = m.get("trial")
        if accepted and finite and cost < self.best and trial in self.paths:
            self.best, self.best_scene = cost, scene_best(self.paths[trial], trial, t_ns)
            out.append(("/arm/scene", t_ns, self.best_scene))
        return out


# ---- live: the same messages over the Foxglove SDK's WebSocket server ----------------------

class Live:
    """A Foxglove WebSocket server on 127.0.0.1 fed by the writer process. `send` never
    blocks: a trial's messages go to a queue that a thread of its own plays out at their
    own pace (the times they were logged at), so a viewer that connects, stalls or leaves
    changes nothing upstream; when the queue is full the oldest trial is dropped. The SDK
    buffers per client and drops what a slow client cannot take."""

    def __init__(self, port: int, schemas: dict, host: str = "127.0.0.1"):
        import foxglove
        self.server = foxglove.start_server(name="hil-oc", host=host, port=port, message_backlog_size=4096,
                                            capabilities=[foxglove.Capability.Time])
        self.port = self.server.port
        self.channels = {}
        for topic, (encoding, name, data) in schemas.items():
            schema = foxglove.Schema(name=name, encoding=encoding, data=data)
            self.channels[topic] = foxglove.Channel(topic, schema=schema,
                                                    message_encoding="protobuf" if encoding == "protobuf" else "json")
        self.queue: queue.Queue = queue.Queue(maxsize=8)
        self.sent = 0
        self._thread = threading.Thread(target=self._play, name="live", daemon=True)
        self._thread.start()

    def send(self, batch: list) -> None:
        while True:
            try:
                self.queue.put_nowait(batch)
                return
            except queue.Full:
                try:
                    self.queue.get_nowait()      # the oldest goes: a viewer needs the newest
                except queue.Empty:
                    pass

    def _play(self) -> None:
        while True:
            batch = self.queue.get()
            if batch is None:
                return
            t_first, w_first = None, time.monotonic()
            for topic, t_ns, data in batch:
                ch = self.channels.get(topic)
                if ch is None:
                    continue
                if t_first is None:
                    t_first = t_ns
                wait = (t_ns - t_first) / 1e9 - (time.monotonic() - w_first)
                if wait > 0 and self.queue.empty():   # behind: the next trial waits, catch up
                    time.sleep(min(wait, 0.5))
                ch.log(data, log_time=t_ns)
                self.server.broadcast_time(t_ns)
                self.sent += 1

    def stop(self, drain_s: float = 0.0) -> None:
        """Stop after what is queued has played (at most `drain_s`)."""
        self.send(None)
        self._thread.join(drain_s)
        self.server.stop()


# ---- the layout: Foxglove's JSON, built with the SDK's layout classes ----------------------

def layout_json() -> str:
    """The layout that opens a session log ready (docs/foxglove/hil-oc-layout.json): the arm
    in 3D (measured, the true one ghosted, the desired and best paths), the cost per trial
    (log10) with accepted/rejected, the torques against their box, the end effector's
    tracking error, the deadline slack, the faults injected."""
    import foxglove.layouts as L

    def plot(title, series, lo=None, hi=None, y_label=None):
        return L.PlotPanel(title=title, config=L.PlotConfig(
            paths=[L.PlotSeries(value=v, label=lab, enabled=True) for v, lab in series],
            min_y_value=lo, max_y_value=hi, y_axis_label=y_label, show_legend=True))

    three = L.ThreeDeePanel(title="the arm (blue: measured, grey: true; red: desired, black: best)",
                            config=L.ThreeDeeConfig(
        follow_tf="world", fixed_frame="world",
        camera_state=L.ThreeDeeCameraState(distance=1.4, perspective=False, phi=0.0,
                                           target=[0.2, 0.0, 0.0], theta_offset=0.0),
        topics={"/arm/scene": L.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    u = [(f"/controller/step.u_sent[{i}]", f"u{i + 1} [N m]") for i in range(3)]
    right = L.SplitContainer(direction="column", items=[
        L.SplitItem(proportion=1, content=plot("cost per trial (log10; measured)", [
            ("/trial/verdict.log10_cost", "log10 cost"), ("/trial/verdict.accepted", "accepted (1) / rejected (0)")])),
        L.SplitItem(proportion=1, content=plot("torques against the box +-0.2 N m", u, -0.2, 0.2, "N m")),
        L.SplitItem(proportion=1, content=plot("end-effector tracking error [m]", [
            ("/arm/ee.e_x", "x_E - x_des"), ("/arm/ee.e_y", "y_E - y_des"), ("/arm/ee.error", "|error|")])),
        L.SplitItem(proportion=1, content=plot("deadline slack [us] (real time)", [
            ("/controller/step.slack_us", "slack"), ("/controller/step.compute_us", "step compute")])),
        L.SplitItem(proportion=1, content=L.TablePanel(title="faults injected",
                                                       config=L.TableConfig(topic_path="/fault/injected"))),
    ])
    layout = L.Layout(content=L.SplitContainer(direction="row", items=[
        L.SplitItem(proportion=1.2, content=three), L.SplitItem(proportion=1, content=right)]))
    return json.dumps(json.loads(layout.to_json()), indent=1)
