"""A session: the iteration of Algorithm 2 (or one baseline trial) over the wire, logged.

    session = Session(config)             # or Session.resume("logs/RUN.mcap")
    result = session.run()                # trials until the method is done

Per trial: the method gives a policy (HIL-OC runs its offline sweep here, along the trial
just measured, while the drives are disabled: its duration is logged), the wire runs the
trial (plant reset to x0, drives enabled, SYNC-driven loop, drives disabled), the method
accepts or rejects it, and the whole trial goes to the MCAP writer.

Resume: the log holds every completed trial's measured states and applied controls at
full precision (JSON floats round-trip exactly), and the method is deterministic given
them, so `Session.resume` replays them through a fresh method and continues with the next
trial, writing a new file that holds the old trials and the new ones. Interruption (Ctrl-C,
SIGTERM, an exception): the drives are disabled by the controller node, the event is
logged and the file is closed, so it holds every completed trial.
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
import json
import signal
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

from can_bridge.device.bus_fmu import checked as checked_bus_fmu, ensure_bus_fmu
from can_bridge.host import freeze_heap
from can_bridge.rig import open_rig
from can_bridge.wire.settings import PlantDevice
from controller import sweep_kernel
from controller.homing import HomingError
from controller.method import LearningMethod, Method, TimedPolicy
from fmus.build import ensure_fmu
from fmus.fmu_file import checked_fmu
from harness.config import Config, from_dict
from harness.homing import prepare_start, start_check
from harness.log.analyze import open_log
from harness.log.channels import TOPICS, message_trial
from harness.log.viewer import PROTO as VIEWER_PROTO, geometry as viewer_geometry
from harness.log.writer import LogExists, McapLog, discard_writer, exists_message, spawn_writer, stamp
from harness.methods import build_method, needs_alg1
from harness.trial import FrameBuffer, run_trial
from plants.errors import UserError
from plants.params_file import params_file_warning


def too_many_missed(filled: int, N: int, fraction: float) -> bool:
    """Real time: a trial with more than `fraction` of its N steps completed after a missed
    deadline (interpolated state, held setpoint) cannot be used ([wire] max_missed_fraction)."""
    return filled > fraction * N


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as an interrupt (drives safe, log closed)."""


class SessionAborted(RuntimeError):
    """A trial was aborted by the wire (fault, missing readings), or the method failed
    numerically between trials: the session stops."""


# What a method's offline work raises when its model or its data make the numbers fail
# (a Cholesky of a matrix that is not positive definite, eigenvalues that do not converge,
# a non-finite value a check refuses): an abort with the log complete, not a traceback.
NUMERICAL = (ArithmeticError, np.linalg.LinAlgError, ValueError)


def numerical_failure(what: str, exc: BaseException) -> str:
    return (f"the {what} failed numerically ({type(exc).__name__}: {exc}); the model cannot be used "
            "as it is (check [model] params / params_file)")


# ---- reading a session's trials back -----------------------------------------------

def read_session(path: str | Path):
    """(config, log) of a session log."""
    log = open_log(path)
    return from_dict(tomllib.loads(log.config_toml())), log


@dataclass
class SessionResult:
    path: Path
    outcomes: list
    done: bool
    reason: str
    best_cost: float
    interrupted: bool = False
    encode_s: list = field(default_factory=list)   # per trial: the log's encoding and writing [s]
    stop_signal: int = 0          # interrupted: SIGINT or SIGTERM


def say(*args) -> None:
    """The default progress output: one line per trial, flushed (stdout may be a pipe)."""
    print(*args, flush=True)


@dataclass
class Session:
    config: Config
    path: Path | None = None
    out: object = say
    replay: list = field(default_factory=list)   # completed trials to replay (resume)
    resumed_from: Path | None = None
    old_log: object = None
    overwrite: bool = False                      # replace an existing log of the same name
    live: int | None = None                      # a Foxglove WebSocket server on this port (0: any)

    @classmethod
    def resume(cls, log_path: str | Path, out=say, max_trials: int | None = None) -> "Session":
        """Continue the session of `log_path` (with a larger trial budget if given)."""
        log_path = Path(log_path)
        config, log = read_session(log_path)
        if max_trials is not None:
            config = config.with_overrides(method={"max_trials": max_trials})
        complete = []
        trials = log.trials()
        for t in trials:   # the completed prefix; anything after a cut is redone
            if not t["complete"]:
                break
            complete.append(t)
        bad = [t["trial"] for t in trials if t["damaged"]]
        if bad:   # each trial's policy comes from the ones before it: no replay past a hole
            later = sum(t["complete"] for t in trials[len(complete):])
            out(f"{log_path}: trial {bad[0]} is damaged: resuming after "
                + (f"trial {complete[-1]['trial']}" if complete else "no trial")
                + (f"; the {later} intact trial(s) after it are not replayed" if later else ""))
        stem = log_path.stem.split(".r")[0]
        k = 1
        while (log_path.with_name(f"{stem}.r{k}.mcap")).exists():
            k += 1
        return cls(config, log_path.with_name(f"{stem}.r{k}.mcap"), out, complete, log_path, log)

    def _default_path(self) -> Path:
        o = self.config.output
        if o.name:
            return Path(o.dir) / f"{o.name}.mcap"
        name = time.strftime(f"%Y%m%d-%H%M%S-{self.config.method.name}")
        path, k = Path(o.dir) / f"{name}.mcap", 1
        while path.exists():   # two sessions within a second: a new name, not a refusal
            path, k = Path(o.dir) / f"{name}-{k}.mcap", k + 1
        return path

    def run(self) -> SessionResult:
        self._inputs = {}
        self._warnings: list[str] = []
        if self.config.model.params_file:   # the log holds its values, and where they came from
            f = Path(self.config.model.params_file)
            try:
                digest = hashlib.sha256(f.read_bytes()).hexdigest()
            except OSError as exc:
                raise UserError(f"config model.params_file {f}: {exc.strerror or exc}") from None
            self._inputs = {"model.params_file": str(f), "model.params_file.sha256": digest}
            self._warnings.append(params_file_warning(f))
        cfg = self.config = self.config.self_contained()
        problem = cfg.make_problem()
        model = self._model = cfg.make_model()
        path = self.path or self._default_path()
        if path.exists() and not self.overwrite:
            raise LogExists(exists_message(path))
        cache = Path(cfg.output.dir) / ".cache"
        if needs_alg1(cfg):
            self.out(f"{cfg.method.name.upper()}: Algorithm 1 on the model (cached in {cache}) ...")
        writer = spawn_writer()   # imports on the other core while this one sets up
        try:
            if sweep_kernel.needs_compile():      # once per install: numba compiles the sweep
                self.out("compiling HIL-OC's sweep kernel with numba (once, about 20 s) ...")
            sweep_kernel.warm()
            t = time.perf_counter()
            method = build_method(cfg, problem, model, cache)
            offline_s = time.perf_counter() - t
            for tr in self.replay:   # resume: the same decisions from the same measurements
                method.finish_trial(tr["X"], tr["U"])
            md = _model_description(cfg)
        except BaseException:
            discard_writer(writer)
            raise
        interrupted = False
        stop_signal = 0
        old_term = signal.getsignal(signal.SIGTERM)

        def on_term(signum, frame):
            raise Terminated

        if threading_main():
            signal.signal(signal.SIGTERM, on_term)
        self._warnings = [w for w in (*self._warnings, cfg.wire.warning()) if w]
        for w in self._warnings:
            print(f"hil: warning: {w}", file=sys.stderr, flush=True)
        rig = log = None
        discard = False
        self._started = False
        self._injected: list = []     # this trial's fault injections (can_bridge.faults)
        self._report: str | None = None   # the last trial's line, printed once it is on disk
        frames = FrameBuffer()
        try:
            # the rig before the log: a refused bus or plant leaves no file behind
            spec = cfg.rig_spec()
            if self.replay:   # resume: fault windows count trials from the log's first
                spec = dataclasses.replace(spec, first_trial=len(self.replay))
            rig = open_rig(spec, on_frame=frames)
            freeze_heap()     # the set-up's objects: never scanned again (see can_bridge.host)
            meta = {"method": cfg.method.name, "bus": cfg.wire.bus, "resumed_from": self.resumed_from or "",
                    "started": time.strftime("%Y-%m-%dT%H:%M:%S"), **self._inputs}
            while True:
                try:
                    log = McapLog(path, cfg.to_toml(), meta, md, replace=self.overwrite,
                                  viewer=_viewer_geometry(cfg, problem), live=self.live,
                                  proc=writer)
                    break
                except LogExists:
                    if self.path or cfg.output.name:
                        raise
                    path = self._default_path()   # a session that took the name just now
            now = time.time_ns()
            log.put("/session/event", now, {"timestamp": stamp(now), "kind": "start",
                                            "text": f"{cfg.method.name} on {cfg.wire.bus}, offline {offline_s:.1f} s"})
            for w in self._warnings:
                log.put("/session/event", now, {"timestamp": stamp(now), "kind": "warning", "text": w})
            if self.old_log is not None:
                keep = {t["trial"] for t in self.replay}
                for topic, t_ns, raw in self.old_log.raw_records():
                    if topic == "/session/event" or _trial_of(topic, raw) in keep:
                        log.put_raw(topic, t_ns, raw)
            if self.replay:
                now = time.time_ns()
                log.put("/session/event", now, {"timestamp": stamp(now), "kind": "resume",
                                                "text": f"replayed {len(self.replay)} trials from {self.resumed_from}"})
                log.flush()
            if log.live_port is not None:
                self.out(f"live: ws://127.0.0.1:{log.live_port} (Foxglove: Open connection, Foxglove WebSocket)")
            self.out(f"session {path} ({cfg.method.name}, {cfg.wire.bus}, {cfg.wire.effective_timing}, "
                     f"{problem.N} steps of {problem.dt * 1e3:g} ms)")
            while not method.done:
                self._one_trial(method, rig, frames, problem, log)
            self._settle(log)
            if isinstance(method, LearningMethod) and method.model_reports:
                # the learned model, for a later session's [model] params_file
                method.learner.save(path.with_suffix(".params.json"))
                trust = getattr(method.learner, "trust", lambda: {"identified": True})()
                self.out(f"learned model: {path.with_suffix('.params.json')}"
                         + ("" if trust["identified"] else f" (not identified: {trust['why']}; "
                            "a session that loads it is warned)"))
        except KeyboardInterrupt as exc:
            if log is None:
                raise
            interrupted = True
            stop_signal = signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT
            self._settle_quietly(log)
            now = time.time_ns()
            log.put("/session/event", now, {"timestamp": stamp(now), "kind": "interrupted",
                                            "text": f"interrupted during trial {len(method.outcomes)}; "
                                                    "drives disabled"})
            self.out("interrupted: drives disabled, log closed")
        except SessionAborted as exc:
            self._settle_quietly(log)
            now = time.time_ns()
            log.put("/session/event", now, {"timestamp": stamp(now), "kind": "aborted", "text": str(exc)})
            self.out(f"aborted: {exc}")
            raise UserError(f"session aborted: {exc} (log: {path})") from None
        except BaseException:
            discard = not self._started   # failed before its first trial: no log to keep
            raise
        finally:
            if log is None:
                discard_writer(writer)    # never started: no file
            try:
                if rig is not None:
                    rig.close()
                # frames after the last trial: an interrupted trial's safe-state commands,
                # the rig's own shutdown
                if log is not None:
                    log.put_frames(len(method.outcomes), frames.take())
            finally:
                try:
                    if log is not None:
                        now = time.time_ns()
                        log.put("/session/event", now, {"timestamp": stamp(now), "kind": "finish",
                                                        "text": method.reason})
                        log.close()
                        if discard:
                            path.unlink(missing_ok=True)
                finally:
                    if threading_main():
                        signal.signal(signal.SIGTERM, old_term)
        best = min((o.cost for o in method.outcomes if o.accepted), default=float("nan"))
        return SessionResult(path, method.outcomes, method.done, method.reason, best, interrupted,
                             list(log.encode_s) if log is not None else [],
                             int(stop_signal))

    def _one_trial(self, method: Method, rig, frames, problem, log) -> None:
        t = time.perf_counter()
        trial_index = len(method.outcomes)
        try:
            policy = method.next_policy()
        except NUMERICAL as exc:   # between trials: the drives are disabled already
            raise SessionAborted(f"before trial {trial_index}: {numerical_failure('sweep', exc)}") from None
        sweep_ms = (time.perf_counter() - t) * 1e3
        self._settle(log)            # the last trial on disk and reported before this one runs
        x_ref = method.reference if policy.updates is not None else None
        self._started = True
        if rig.faults is not None:   # host faults (policy overruns) wrap the policy, not the controller
            policy = rig.faults.wrap_policy(policy, trial_index)
        try:   # the arm at x0: a bench reset, or homing over the wire (harness.homing)
            start = prepare_start(rig, problem.x0, getattr(method, "model", None) or self._model,
                                  self.config.homing, problem.dt)
        except HomingError as exc:
            now = time.time_ns()
            log.put("/session/event", now, {"timestamp": stamp(now), "kind": "homing",
                                            "text": f"trial {trial_index}: {exc}"})
            log.put_frames(trial_index, frames.take())
            raise SessionAborted(f"trial {trial_index}: {exc}") from None
        self._start = start
        if start.how == "home":
            now = time.time_ns()
            log.put("/session/event", now, {"timestamp": stamp(now), "kind": "homing",
                                            "text": f"trial {trial_index}: {start.text()}"})
        data = run_trial(rig, frames, policy, problem,
                         start_check=start_check(problem.x0, self.config.homing))
        self._injected = rig.faults.take() if rig.faults is not None else []
        rec = data.record
        if rec.aborted:
            self._log_trial(log, trial_index, data, policy, x_ref, None, sweep_ms, method, problem)
            raise SessionAborted(f"trial {trial_index}: {rec.abort_reason}")
        X, U, filled = data.completed()
        limit = self.config.wire.max_missed_fraction
        if too_many_missed(filled, problem.N, limit):
            self._log_trial(log, trial_index, data, policy, x_ref, None, sweep_ms, method, problem)
            raise SessionAborted(f"trial {trial_index}: {filled} of {problem.N} steps missed their "
                                 f"deadline (more than {limit:.2%}, [wire] max_missed_fraction); "
                                 "the trial cannot be used")
        data.X, data.U, data.filled = X, U, filled
        try:
            outcome = method.finish_trial(X, U)
        except NUMERICAL as exc:   # the trial's data is kept; no decision was made on it
            self._log_trial(log, trial_index, data, policy, x_ref, None, sweep_ms, method, problem)
            raise SessionAborted(f"trial {trial_index}: {numerical_failure('update after it', exc)}") from None
        self._log_trial(log, trial_index, data, policy, x_ref, outcome, sweep_ms, method, problem)
        if isinstance(method, LearningMethod) and len(method.model_reports) > trial_index:
            now = time.time_ns()
            report = {k: v for k, v in method.model_reports[trial_index].items()
                      if isinstance(v, (int, float, bool, str, list, dict))}
            log.put("/model/params", now, {**report, "timestamp": stamp(now), "trial": trial_index})
            log.flush_begin()

    def _log_trial(self, log, trial, data, policy, x_ref, outcome, sweep_ms, method, problem):
        rec = data.record
        X = rec.x if data.X is None else data.X
        U = rec.u if data.U is None else data.U
        truth = _truth(data.truth, problem)
        n = rec.steps_done
        comp = rec.compute[:n][np.isfinite(rec.compute[:n])] * 1e6
        comp = comp if len(comp) else np.zeros(1)
        pol = rec.policy[:n][np.isfinite(rec.policy[:n])] * 1e6
        pol = pol if len(pol) else np.zeros(1)
        cost_true = float(problem.cost(truth["x"], U)) if truth is not None and outcome else float("nan")
        summary = {"trial": trial, "method": method.name,
                   "cost": outcome.cost if outcome else float("nan"), "cost_true": cost_true,
                   "alpha": outcome.alpha if outcome else float("nan"),
                   "accepted": bool(outcome.accepted) if outcome else False,
                   "du_sum": outcome.du_sum if outcome else float("nan"),
                   "cost_change": outcome.cost_change if outcome else float("nan"),
                   "sweep_ms": sweep_ms, "steps": int(n), "wall_s": data.wall_s,
                   "aborted": bool(rec.aborted), "abort_reason": rec.abort_reason or "",
                   "misses": int(np.count_nonzero(rec.miss)),   # missed steps have no policy call
                   "filled_steps": data.filled,
                   "compute_p50_us": float(np.median(comp)), "compute_p99_us": float(np.percentile(comp, 99)),
                   "compute_max_us": float(comp.max()),
                   "policy_p50_us": float(np.median(pol)), "policy_p99_us": float(np.percentile(pol, 99)),
                   **_phase_stats(policy),
                   "frames_tx": dict(rec.frames_tx), "frames_rx": dict(rec.frames_rx),
                   "done": bool(method.done), "reason": method.reason,
                   **(self._start.summary() if getattr(self, "_start", None) else {})}
        bundle = {"trial": trial, "t0_ns": data.t0_ns, "t0_perf": data.t0_perf, "frames": data.frames,
                  "x": X, "x_ref": x_ref, "u": rec.u_policy, "u_sent": U,
                  "du": policy.updates, "compute": rec.compute, "slack": rec.slack, "policy": rec.policy,
                  "miss": rec.miss, "t_meas": rec.t_meas, "t_sync": rec.t_sync, "enc_raw": rec.enc_raw,
                  "enc_valid": rec.enc_valid, "truth": truth}
        log.put_trial(bundle)
        for r in self._injected:     # before the summary: a cut file never has one without them
            log.put("/fault/injected", r["t_ns"], {"timestamp": stamp(r["t_ns"]), **r})
        self._injected = []
        t_end = data.t0_ns + int(data.wall_s * 1e9)
        summary["timestamp"] = stamp(t_end)
        log.put("/trial/summary", t_end, summary)
        # on disk (chunk closed, fsync) before the trial is reported or the next one starts
        # (see _settle): the writer process encodes it while the next sweep runs
        log.flush_begin()
        if outcome is not None:
            flag = "accepted" if outcome.accepted else "REJECTED"
            true_txt = f" (true {cost_true:.5g})" if cost_true == cost_true else ""
            self._report = (f"trial {trial:3d}  cost {outcome.cost:10.5g}{true_txt}  alpha {outcome.alpha:7.4g}  "
                            f"{flag:8s}  sweep {sweep_ms:6.1f} ms  step p50 {summary['compute_p50_us']:5.1f} us "
                            f"p99 {summary['compute_p99_us']:6.1f} us (policy {summary['policy_p50_us']:4.1f}) "
                            f" misses {summary['misses']}  {data.wall_s:5.2f} s")

    def _settle_quietly(self, log) -> None:
        try:
            self._settle(log)
        except UserError:
            pass      # a write error: close() raises it

    def _settle(self, log) -> None:
        """Wait until the last trial is on disk, then report it."""
        if log is None:
            return
        log.flush_wait()
        if self._report:
            self.out(self._report)
            self._report = None


def _model_description(cfg) -> bytes:
    """The modelDescription.xml of the FMU the session will run, for the log; the file
    checked first (fmus.fmu_file), so that a broken one is a one-line error before the rig."""
    if cfg.plant.device == PlantDevice.FMU:
        return checked_bus_fmu(Path(cfg.plant.bus_fmu) if cfg.plant.bus_fmu else ensure_bus_fmu()).xml
    return checked_fmu(Path(cfg.plant.fmu) if cfg.plant.fmu else ensure_fmu()).xml


def _viewer_geometry(cfg, problem) -> dict:
    """The arm as a 3D viewer draws it: the model's link lengths (what the controller
    measures with), the true arm's on the bench (ground truth is logged), the desired path."""
    from plants.params import TRUE
    m = cfg.model.arm_params()
    t = TRUE.with_values(**cfg.plant.params) if cfg.wire.start_plant else None
    return viewer_geometry((m.l1, m.l2, m.l3), None if t is None else (t.l1, t.l2, t.l3),
                           problem.r_des, problem.dt)


def _trial_of(topic: str, raw: bytes):
    if topic in TOPICS:
        return message_trial(TOPICS[topic], raw)
    if topic in VIEWER_PROTO:     # foxglove's messages carry no trial: the viewer's, not copied
        return None
    return json.loads(raw).get("trial")


def _truth(truth: dict | None, problem) -> dict | None:
    if truth is None or len(truth.get("x", ())) == 0:
        return None
    x = np.asarray(truth["x"], float)[: problem.N + 1]
    if len(x) < problem.N + 1:
        return None
    ee = problem.kinematics.ee(x[:, :3])
    return {"x": x, "q": x[:, :3], "qd": x[:, 3:], "x_E": ee[:, 0], "y_E": ee[:, 1]}


def threading_main() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


def _phase_stats(policy) -> dict:
    """p50/p99/max of a timed policy's phases, in us (RTI), for the trial summary."""
    if not isinstance(policy, TimedPolicy):
        return {}
    out = {}
    for name, t in policy.phase_times.items():
        t = np.asarray(t, float) * 1e6
        if len(t):
            out[name] = {"p50": float(np.median(t)), "p99": float(np.percentile(t, 99)),
                         "max": float(t.max())}
    return {"phases_us": out} if out else {}
