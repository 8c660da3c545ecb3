"""`hil replay`: a logged trial fed back into the controller, its torque frames compared bit
for bit; and a log's controller frames played onto a bus.

    hil replay logs/RUN.mcap [--trial K]        # the same setpoints from the same answers?
    hil replay logs/RUN.mcap --onto socketcan:vcan0 [--trial K] [--period 1e-3] [--hot]

Replay (`replay`): the method is rebuilt as `Session.resume` does (a fresh method, the
earlier trials' logged X and U through `finish_trial`), its policy for trial K is checked
against the logged reference (x - dx of /controller/step), then the real controller
(ControllerNode, sync_loop, the policy) runs on a private virtual bus against a stand-in
whose hot path is replaced by the log: on SYNC j it sends exactly the frames the controller
received between SYNC j and SYNC j+1 in the log (encoders, bench truth, TPDO1, error
frames), in that order; the service path (SDO, NMT, heartbeats) is a real stand-in node. The
controller's RPDO1 frames are compared with the logged ones, in order; the first difference
is reported (step, frame, logged and replayed bytes and values). A lockstep trial replays
exactly; a real-time one depends on its timing (missed deadlines), which is not replayed.

Onto a bus (`play_onto`): every frame the controller sent (or only SYNC and RPDO1 with
`hot`), at the logged times (or SYNC j at j x `period`, the frames after it right behind).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import os
from pathlib import Path
import time
from typing import Callable, Optional

import numpy as np

from can_bridge.rig import RigSpec, open_rig
from can_bridge.wire import codec
from can_bridge.wire.bus import open_bus
from can_bridge.wire.settings import WireSettings
from harness.log.analyze import open_log
from harness.log.channels import frame_dicts
from harness.methods import build_method
from harness.session import read_session
from plants.errors import UserError

HOT_RX = frozenset(codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS + codec.TRUTH_IDS)


@dataclass
class Divergence:
    index: int                  # the RPDO1 frame's place in the trial's sequence
    step: int                   # the step whose setpoint it is (SYNCs before it - 1)
    logged: Optional[tuple]     # (id, bytes) or None (the log has fewer frames)
    replayed: Optional[tuple]

    def describe(self) -> str:
        def f(fr):
            if fr is None:
                return "none"
            fid, d = fr
            cw, t = codec.decode_rpdo(bytes(d)) if len(d) == 4 else (None, None)
            vals = f" (controlword 0x{cw:04X}, torque {t} per mille)" if cw is not None else ""
            return f"0x{fid:03X} [{bytes(d).hex(' ')}]{vals}"
        return (f"first divergence at step {self.step} (setpoint frame {self.index}): logged "
                f"{f(self.logged)}, replayed {f(self.replayed)}")


@dataclass
class ReplayResult:
    log: Path
    trial: int
    frames: int                  # RPDO1 frames compared
    identical: bool
    divergence: Optional[Divergence] = None
    reference_error: float = 0.0     # max |x_ref rebuilt - x_ref logged|
    abort: str = ""                  # the replayed run's abort reason, if any
    logged_abort: str = ""
    notes: list = field(default_factory=list)

    def report(self) -> str:
        head = (f"{self.log}: trial {self.trial}: {self.frames} setpoint frames compared: "
                + ("identical, bit for bit" if self.identical else self.divergence.describe()))
        lines = [head]
        if self.reference_error:
            lines.append(f"the rebuilt method's reference differs from the logged one by up to "
                         f"{self.reference_error:.3g}")
        if self.abort or self.logged_abort:
            lines.append(f"abort: logged {self.logged_abort or 'none'}; replayed {self.abort or 'none'}")
        lines += self.notes
        return "\n".join(lines)


class _LogPort:
    """A stand-in's hot-path port whose answers come from the log: the n-th SYNC since `arm`
    is answered with segment n (whatever the plant computed)."""

    def __init__(self, inner, segments: list) -> None:
        self.inner = inner
        self.bus = inner.bus
        self.segments = segments
        self.n = None

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def arm(self) -> None:
        self.n = 0

    def send_many(self, frames) -> None:
        if self.n is None:
            return
        n, self.n = self.n, self.n + 1
        if n >= len(self.segments):
            return
        import can
        for fid, data, err in self.segments[n]:
            if err:
                self.bus.send(can.Message(arbitration_id=fid, is_error_frame=True, is_extended_id=False,
                                          dlc=len(data), data=data))
            else:
                self.inner.send(fid, data)

    def send(self, arb_id, data) -> None:
        self.send_many([(arb_id, data)])


def _trial_frames(log, k: int):
    """(segments, logged RPDO1 frames with their steps) of trial k."""
    frames = [m for _, m in frame_dicts(log.frames(trial=k))]
    segments: list[list] = []
    rpdo: list[tuple] = []
    n_sync = 0
    for m in frames:
        fid = m["id"]
        if m["dir"] == "tx":
            if fid == codec.SYNC_ID:
                n_sync += 1
                segments.append([])
            elif fid in codec.DRIVE_RPDO_IDS and n_sync:
                rpdo.append((fid, bytes(m["data"]), n_sync - 1))
        elif fid in HOT_RX and segments:
            segments[-1].append((fid, bytes(m["data"]), bool(m["error"])))
    return segments, rpdo


def rebuild(config, log, k: int):
    """The method as it was when trial k started (earlier trials' X, U through a fresh one)."""
    problem = config.make_problem()
    model = config.make_model()
    method = build_method(config, problem, model, Path(config.output.dir) / ".cache")
    for t in log.trials():
        if t["trial"] >= k:
            break
        if not t["complete"]:
            raise UserError(f"{log.path}: trial {t['trial']} is incomplete: the method cannot be "
                            f"rebuilt up to trial {k}")
        method.finish_trial(t["X"], t["U"])
    if len(method.outcomes) != k:
        raise UserError(f"{log.path}: trials 0..{k - 1} are not all in the log")
    return method, problem


def replay(log_path: str | Path, trial: Optional[int] = None,
           wrap: Optional[Callable] = None) -> ReplayResult:
    """Replay trial `trial` (default: the last one with frames); `wrap(policy)` may change the
    policy (a deliberately altered controller, to check that the replay tells)."""

    config, log = read_session(log_path)
    trials = {t["trial"]: t for t in log.trials()}
    if not trials:
        raise UserError(f"{log_path}: no trial in the log")
    k = max(trials) if trial is None else trial
    if k not in trials:
        raise UserError(f"--trial {k}: not in {log_path} (trials {min(trials)}..{max(trials)})")
    segments, logged = _trial_frames(log, k)
    if not segments:
        raise UserError(f"{log_path}: trial {k} has no SYNC in the log: nothing to replay")
    method, problem = rebuild(config, log, k)
    policy = method.next_policy()
    result = ReplayResult(Path(log_path), k, 0, False)
    if config.wire.effective_timing != "lockstep":
        result.notes.append("a real-time trial: its deadline misses depend on timing and are not "
                            "replayed; setpoints after a miss may differ")
    # the sweep's inputs: the reference the policy's updates are measured against
    steps = trials[k]["steps"]
    if policy.updates is not None and method.reference is not None and len(steps):
        ref = np.asarray(method.reference, float)
        steps = steps[steps["j"] < len(ref)]
        x_ref = steps["x"] - steps["dx"]
        ok = np.all(np.isfinite(x_ref), axis=1)
        err = float(np.max(np.abs(x_ref[ok] - ref[steps["j"][ok]]), initial=0.0))
        result.reference_error = err if err > 1e-9 else 0.0
    if wrap is not None:
        policy = wrap(policy)
    s = trials[k]["summary"] or {}
    result.logged_abort = s.get("abort_reason", "") if s.get("aborted") else ""
    wire = config.wire.as_dict()
    wire.update(bus=f"virtual:hil-replay-{os.getpid()}-{time.monotonic_ns()}", start_plant=True)
    spec = RigSpec(wire=WireSettings(**wire), plant=config.plant, period=config.task.dt,
                   x0=tuple(problem.x0), null_plant=True)
    sent: list[tuple] = []
    syncs = [0]

    def tap(msg, direction):   # setpoints after the first SYNC, as in the log (_trial_frames)
        if direction != "tx":
            return
        if msg.arbitration_id == codec.SYNC_ID:
            syncs[0] += 1
        elif msg.arbitration_id in codec.DRIVE_RPDO_IDS and syncs[0]:
            sent.append((msg.arbitration_id, bytes(msg.data)))

    with open_rig(spec) as rig:
        port = _LogPort(rig.plant.port, segments)
        rig.plant.port = port          # the plant's answers: the log's (its loop keeps receiving)
        if rig.ctl.has_bench:
            rig.ctl.reset_plant(problem.x0)
        port.arm()
        rig.ctl.on_frame = tap
        rec = rig.ctl.run(policy, problem.N, x0_hint=problem.x0)
        rig.ctl.on_frame = None
    result.abort = rec.abort_reason or ""
    n = max(len(sent), len(logged))
    result.frames = min(len(sent), len(logged))
    for i in range(n):
        a = logged[i][:2] if i < len(logged) else None
        b = sent[i] if i < len(sent) else None
        if a != b:
            step = logged[i][2] if i < len(logged) else (logged[-1][2] if logged else 0)
            result.divergence = Divergence(i, step, a, b)
            return result
    result.identical = True
    return result


def play_onto(log_path: str | Path, bus: str, trial: Optional[int] = None, period: Optional[float] = None,
              hot: bool = False, speed: float = 1.0) -> dict:
    """Send the log's controller frames onto `bus`, paced by their logged times (or SYNC j
    at j x period); returns counts and the SYNC spacing achieved."""
    import can

    log = open_log(log_path)
    frames = [(t, m) for t, m in frame_dicts(log.frames(trial=trial))
              if m["dir"] == "tx"
              and (not hot or m["id"] == codec.SYNC_ID or m["id"] in codec.DRIVE_RPDO_IDS)]
    if not frames:
        raise UserError(f"{log_path}: no controller frames" + (f" in trial {trial}" if trial is not None else ""))
    if not (speed > 0):
        raise UserError(f"--speed {speed!r}: expected a positive factor")
    b = open_bus(bus)
    t_sent: list[float] = []
    try:
        t0_log = frames[0][0]
        start = time.perf_counter() + 0.01
        j = -1
        for t, m in frames:
            if period is not None:
                if m["id"] == codec.SYNC_ID:
                    j += 1
                    target = start + max(j, 0) * period / speed
                else:
                    target = None     # right behind the frame before it
            else:
                target = start + (t - t0_log) * 1e-9 / speed
            if target is not None:
                wait = target - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            b.send(can.Message(arbitration_id=m["id"], is_extended_id=m["extended"],
                               is_remote_frame=m.get("remote", False), dlc=m["dlc"],
                               data=bytes(m["data"])))
            if m["id"] == codec.SYNC_ID:
                t_sent.append(time.perf_counter())
    finally:
        b.shutdown()
    gaps = np.diff(t_sent) * 1e6 if len(t_sent) > 1 else np.zeros(0)
    return {"frames": len(frames), "syncs": len(t_sent),
            "duration_s": (t_sent[-1] - start) if t_sent else 0.0,    # from the schedule's origin
            "sync_gap_us": {"p50": float(np.median(gaps)) if len(gaps) else float("nan"),
                            "max": float(gaps.max()) if len(gaps) else float("nan")}}


class ScaledPolicy:
    """u = gain x policy(j, x): a deliberately changed controller (hil replay --perturb)."""

    def __init__(self, policy, gain: float) -> None:
        self._policy, self.gain = policy, gain

    @property
    def updates(self):
        return self._policy.updates

    def __call__(self, j, x):
        return np.asarray(self._policy(j, x), float) * self.gain


# ---------------------------------------------------------------------------- the command

def register(sub) -> None:
    p = sub.add_parser("replay", help="replay a logged trial through the controller (bit for bit), "
                                      "or play a log's controller frames onto a bus",
                       description="Without --onto: rebuild the method from the earlier trials, feed the "
                                   "trial's received frames back to the controller and compare its "
                                   "setpoint frames with the logged ones (exit 1 at a divergence). "
                                   "With --onto BUS: send the log's controller frames onto BUS at their "
                                   "logged pace.")
    p.add_argument("log", help="session .mcap file")
    p.add_argument("--trial", type=int, help="trial to replay (default: the last one; --onto: all)")
    p.add_argument("--onto", metavar="BUS", help="play the controller's frames onto this bus instead")
    p.add_argument("--period", type=float, metavar="S", help="--onto: SYNC every S seconds instead of the logged times")
    p.add_argument("--speed", type=float, default=1.0, help="--onto: time scale (2 = twice as fast)")
    p.add_argument("--hot", action="store_true", help="--onto: only SYNC and RPDO1 (no SDO, NMT, heartbeat)")
    p.add_argument("--perturb", type=float, metavar="GAIN",
                   help="scale the policy's output by GAIN (a changed controller: the replay must diverge)")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args) -> int:
    if args.onto:
        if args.perturb is not None:
            raise UserError("--perturb: only without --onto (it changes the controller, --onto has none)")
        r = play_onto(args.log, args.onto, args.trial, args.period, args.hot, args.speed)
        print(f"sent {r['frames']} frames ({r['syncs']} SYNCs) onto {args.onto} in {r['duration_s']:.3f} s; "
              f"SYNC spacing p50 {r['sync_gap_us']['p50']:.1f} us, max {r['sync_gap_us']['max']:.1f} us")
        return 0
    if args.period is not None or args.hot or args.speed != 1.0:
        raise UserError("--period, --speed and --hot go with --onto")
    wrap = None if args.perturb is None else (lambda pol: ScaledPolicy(pol, args.perturb))
    res = replay(args.log, args.trial, wrap)
    print(res.report())
    return 0 if res.identical and not res.reference_error else 1
