"""The wire of a session, and one trial over it.

`Wire.open(config)` brings up what the configuration asks for:
- `virtual`: the stand-in plant (drives, encoders, FMU) as a thread of this process and
  the ground truth from its step callback;
- another bus (`socketcan:vcan0`, ...) with `start_plant`: `hil plant` as a child process,
  and the ground truth from its bench truth frames (a bench-only stream);
- `start_plant = false`: whatever answers on the bus (the real robot); no ground truth.
Then the controller's end connects (NMT, SDO mode 10, max torque) and every frame in both
directions goes to an in-memory buffer that the session hands to the log after the trial.

`run_trial` resets the plant to x0 (bench only; on the robot a homing move), runs the
SYNC-driven loop with the policy and returns the record, the frames and the truth.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import time
from typing import Any

import numpy as np

from plants.errors import UserError


class FrameBuffer:
    """on_frame hook: one tuple per frame, appended in the receiving thread (cheap)."""

    def __init__(self):
        self.frames: list[tuple] = []

    def __call__(self, msg, direction: str) -> None:
        ts = msg.timestamp if msg.timestamp else time.time()
        self.frames.append((ts, direction, msg.arbitration_id, bool(msg.is_extended_id), msg.dlc,
                            bytes(msg.data), bool(msg.is_error_frame)))

    def take(self) -> list[tuple]:
        out, self.frames = self.frames, []
        return out


@dataclass
class TrialData:
    record: Any              # can_bridge.controller_node.RunRecord
    frames: list             # (wall time s, dir, id, extended, dlc, data, error)
    truth: dict | None       # ground truth arrays (x (M, 6), counter) or None
    t0_ns: int
    t0_perf: float
    wall_s: float
    X: np.ndarray | None = None   # what the controller used (see completed)
    U: np.ndarray | None = None
    filled: int = 0

    def completed(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(X, U, filled) for the controller. Real time only: a step whose measurement
        missed its deadline has no estimate (NaN) and no setpoint of its own; the drive held
        its previous one. X is interpolated between the neighbouring measurements and U
        carries the held setpoint forward; `filled` counts the steps so completed."""
        X = np.array(self.record.x, float)
        U = np.array(self.record.u, float)
        bad_x = ~np.all(np.isfinite(X), axis=1)
        bad_u = ~np.all(np.isfinite(U), axis=1)
        filled = int(max(bad_x.sum(), bad_u.sum()))
        if bad_x.any() and (~bad_x).sum() >= 2:
            k = np.arange(len(X))
            for i in range(X.shape[1]):
                X[bad_x, i] = np.interp(k[bad_x], k[~bad_x], X[~bad_x, i])
        last = np.zeros(U.shape[1])
        for j in np.flatnonzero(bad_u) if bad_u.any() else ():
            U[j] = U[j - 1] if j > 0 else last
        return X, U, filled


@dataclass
class Wire:
    config: Any
    ctl: Any
    plant: Any = None          # in-process PlantNode
    proc: Any = None           # plant child process
    truth: Any = None          # TruthRecorder / TruthListener
    frames: FrameBuffer = field(default_factory=FrameBuffer)

    @classmethod
    def open(cls, config) -> "Wire":
        from can_bridge.bus import parse_spec
        from can_bridge.controller_node import ControllerNode

        w = config.wire
        dt = config.task.dt
        spec = parse_spec(w.bus)
        plant = proc = truth = None
        buf = FrameBuffer()
        x0 = config.make_problem().x0
        try:
            if spec.is_virtual:
                from can_bridge.plant_node import PlantNode, TruthRecorder
                plant = PlantNode(spec.text, fmu=config.plant.fmu or None, params=config.plant.params,
                                  x0=x0, period=dt, setpoint_timing=w.setpoint_timing,
                                  encoder_noise=config.plant.encoder_noise, seed=config.plant.seed).start()
                truth = TruthRecorder(plant)
            elif w.start_plant:
                from can_bridge.cli import start_plant_process
                extra = ["--setpoint-timing", w.setpoint_timing,
                         "--encoder-noise", repr(config.plant.encoder_noise),
                         "--seed", str(config.plant.seed), "--truth"]
                if config.plant.fmu:
                    extra += ["--fmu", config.plant.fmu]
                for k, v in config.plant.params.items():
                    extra += ["--param", f"{k}={v!r}"]
                proc = start_plant_process(spec.text, dt, extra)
            ctl = ControllerNode(spec.text, period=dt, timing=w.timing, sensing=w.sensing,
                                 estimator=w.estimator, bandwidth=w.bandwidth,
                                 measure_timeout=w.measure_timeout, on_frame=buf)
        except BaseException:
            if plant is not None:
                plant.close()
            if proc is not None:
                from can_bridge.cli import stop_plant_process
                stop_plant_process(proc)
            raise
        wire = cls(config, ctl, plant, proc, truth, buf)
        try:
            try:
                ctl.connect(timeout=30.0 if proc else 5.0, bench=None if w.start_plant else False)
            except UserError:
                if proc is not None and proc.poll() is not None:
                    raise UserError(f"the plant process exited with status {proc.returncode} "
                                    "before it answered") from None
                raise
            if ctl.has_bench:
                ctl.configure_bench(setpoint_timing=w.setpoint_timing,
                                    truth_stream=True if proc is not None else None)
                if proc is not None:
                    from can_bridge.plant_node import TruthListener
                    wire.truth = TruthListener(spec.text)
        except BaseException:
            wire.close()
            raise
        return wire

    def close(self) -> None:
        try:
            if self.ctl is not None:
                self.ctl.close()
        finally:
            if self.truth is not None:
                self.truth.close()
            if self.plant is not None:
                self.plant.close()
            if self.proc is not None:
                from can_bridge.cli import stop_plant_process
                stop_plant_process(self.proc)

    def torques_applied(self) -> np.ndarray | None:
        """Bench: the torques the in-process plant applies right now (None if unknown)."""
        if self.plant is None:
            return None
        return np.asarray(self.plant._tau, float)


def run_trial(wire: Wire, policy, problem) -> TrialData:
    ctl = wire.ctl
    if ctl.has_bench:
        ctl.reset_plant(problem.x0)
    if wire.truth is not None:
        wire.truth.take()      # drop what came before this trial
    wire.frames.take()
    t0_ns, t0p = time.time_ns(), time.perf_counter()
    rec = ctl.run(policy, problem.N, x0_hint=problem.x0)
    wall = time.perf_counter() - t0p
    truth = wire.truth.take() if wire.truth is not None else None
    return TrialData(rec, wire.frames.take(), truth, t0_ns, t0p, wall)
