"""Wire benchmarks: `python -m harness.bench.wire [codec|wire|realtime|estimator|all] [--bus SPEC]`.

    codec      encode + decode of every hot-path frame: struct codec vs cantools (per frame)
    wire       lockstep closed loop, per step: with a null plant (no FMU; the per-step wire
               overhead = decode + encode + send + receive at both ends, context switches
               included) and with the FMU (closed-loop steps per second); a trivial policy
    realtime   SYNC at 1 kHz for --seconds (default 10) with the PD demo: deadline misses,
               SYNC period error p50/p99/max (on SocketCAN from the kernel timestamps of an
               independent socket), slack, plant answer latency, and beside the run a
               probe process (can_bridge.rt_probe) that measures the host's own pauses;
               --sync kernel|loop, --rx inline|thread, --trim S: the [wire] fields;
               --strict: the default watchdogs (an abort is what a session would see)
    faults     per-step wall time p50 of lockstep runs without the fault layer and with it
               installed (one fault of each plant-side layer, windows that never open)
    estimator  velocity-estimate error against the FMU's true qd (in-process ground truth)
               during the PD demo, for several estimators and bandwidths

For a bus other than virtual the plant runs as a separate process (`hil plant`), as it
would in a HIL set-up; on vcan0 inside the UML guest:

    ../shared/uml-vcan/run-in-uml-vcan.sh .venv/bin/python -m harness.bench.wire all --bus socketcan:vcan0

Results print as a table and, with --json, as JSON. No assertions: this machine is
shared and noisy; compare ratios and orders of magnitude.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Optional

import numpy as np

from can_bridge.device.plant_node import PlantNode
from can_bridge.device.truth import TruthRecorder
from can_bridge.faults import parse_faults
from can_bridge.host import set_scheduling
from can_bridge.master.controller_node import ControllerNode
from can_bridge.master.kernel_sync import epoch_offset
from can_bridge.rig import open_rig, rig_for
from can_bridge.rt_probe import Witness, sync_times
from can_bridge.wire import codec
from can_bridge.wire.bus import parse_spec
from can_bridge.wire.settings import EstimatorName, RxPath, Scheduling, Sensing, SyncSource, Timing
from controller.pd import PDStep
from plants.fields import choices
from plants.params import X0


def bench_codec(n: int = 20000) -> dict:
    import cantools
    from importlib import resources

    db = cantools.database.load_file(str(resources.files("can_bridge") / "arm.dbc"))
    rp = db.get_message_by_frame_id(codec.DRIVE_RPDO_IDS[0])
    en = db.get_message_by_frame_id(codec.ENCODER_IDS[0])
    tp = db.get_message_by_frame_id(codec.DRIVE_TPDO_IDS[0])
    word = codec.ssi_word(1234)
    enc = codec.encode_encoder(word, 7)
    rpdo = codec.encode_rpdo(0x0F, 1234)
    tpdo = codec.encode_tpdo(0x1237, -50)
    sig_enc = en.decode(enc)

    def per(fn) -> float:
        t = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t) / n * 1e6

    out = {
        "struct_encode_rpdo_us": per(lambda: codec.encode_rpdo(0x0F, 1234)),
        "cantools_encode_rpdo_us": per(lambda: rp.encode({"Controlword": 0x0F,
                                                          "TargetTorque": 1234})),
        "struct_decode_encoder_us": per(lambda: codec.decode_encoder(enc)),
        "cantools_decode_encoder_us": per(lambda: en.decode(enc)),
        "struct_decode_tpdo_us": per(lambda: codec.decode_tpdo(tpdo)),
        "cantools_decode_tpdo_us": per(lambda: tp.decode(tpdo)),
        "struct_encode_encoder_us": per(lambda: codec.encode_encoder(codec.ssi_word(1234), 7)),
        "cantools_encode_encoder_us": per(lambda: en.encode(sig_enc)),
    }
    _ = rpdo
    for truth in (False, True):
        key = "bus_bits_per_step" + ("_with_truth" if truth else "")
        out[key] = {"nominal": codec.step_bits(truth), "worst_stuffing": codec.step_bits(truth, True)}
    out["bus_load_at_1kHz_1Mbit"] = {k: v / 1000 for k, v in out["bus_bits_per_step"].items()}
    return out


def _rig(bus: str, period: float = 1e-3, null: bool = False, wire: Optional[dict] = None,
         strict: bool = False, **controller):
    """A plant (thread on virtual, process otherwise) and a connected controller. Timing is
    measured here, not the watchdogs: a host hiccup of > 10 periods would otherwise fault
    the drives (RPDO timeout, SYNC loss) and end the measurement, hence the huge watchdog
    times (unless `strict`: the [wire] defaults)."""

    relax = {} if strict else {"rpdo_timeout": 100000}
    patient = {} if strict else {"sync_loss_cycles": 100000}
    rig = open_rig(rig_for(bus, wire={"bandwidth": 50.0, **patient, **(wire or {})}, period=period,
                           x0=X0, null_plant=null, controller=controller, **relax))
    try:
        rig.ctl.reset_plant(X0)
    except BaseException:
        rig.close()
        raise
    return rig


def _pcts(a: np.ndarray, scale: float = 1e6) -> dict:
    a = a[np.isfinite(a)]
    if not len(a):
        return {}
    return {"p50": float(np.percentile(a, 50) * scale), "p99": float(np.percentile(a, 99) * scale),
            "max": float(a.max() * scale)}


def bench_wire(bus: str, n: int = 3000) -> dict:

    zero = np.zeros(3)

    def policy(j, x):
        return zero

    out = {"bus": bus}
    for label, null in (("null_plant", True), ("fmu", False)):
        s = _rig(bus, null=null)
        try:
            s.ctl.run(policy, 200, x0_hint=X0)      # warm-up
            s.ctl.reset_plant(X0)
            t = time.perf_counter()
            rec = s.ctl.run(policy, n, x0_hint=X0, enable=True)
            wall = time.perf_counter() - t
        finally:
            s.close()
        dt = np.diff(rec.t_sync)
        out[label] = {"steps": n, "aborted": rec.aborted, "wall_s": wall,
                      "steps_per_s": float(1.0 / np.median(dt)),
                      "mean_steps_per_s": float(n / (rec.t_sync[-1] - rec.t_sync[0])),
                      "step_us": _pcts(dt),
                      "answer_latency_us": _pcts(rec.t_meas - rec.t_sync)}
    out["wire_overhead_per_step_us"] = out["null_plant"]["step_us"]["p50"]
    return out


def bench_realtime(bus: str, seconds: float = 10.0, period: float = 1e-3, *, sync: str = "auto",
                   rx: str = "inline", trim: float = 0.0, spin: float = 2e-4,
                   strict: bool = False, probe: bool = True) -> dict:

    spec = parse_spec(bus)
    wire = {"sync": sync, "rx": rx, "sync_trim": trim, "spin": spin}
    s = _rig(bus, period=period, wire=wire, strict=strict, timing=Timing.REALTIME,
             **({} if strict else {"max_missed": 100000}))
    witness = probe_proc = None
    n = int(round(seconds / period))
    try:
        if spec.is_socketcan:
            witness = Witness(spec.channel)
        if probe:
            probe_proc = _start_probe(seconds + 0.5)
        rec = s.ctl.run(PDStep(period), n, x0_hint=X0)
    finally:
        s.close()
    kernel = rec.sync == "kernel"
    out = {"bus": bus, "period_s": period, "steps": n, "sync": rec.sync,
           "rx": rx, "trim_us": trim * 1e6, "spin_us": spin * 1e6, "strict": strict,
           "aborted": rec.aborted,
           "abort_reason": rec.abort_reason, "deadline_misses": int(rec.miss.sum()),
           "miss_pct": round(float(rec.miss.mean()) * 100, 3),
           "miss_reasons": rec.summary()["miss_reasons"],
           "miss_steps_first_20": np.nonzero(rec.miss)[0][:20].tolist(),
           "sync_period_error_us_controller": _pcts(np.abs(rec.period_error)),
           "slack_us": _pcts(rec.slack),
           "answer_latency_us": _pcts(rec.t_meas - rec.t_sync),
           "frames_rx": rec.frames_rx, "frames_tx": rec.frames_tx}
    if not kernel:
        out["sync_lateness_us"] = _pcts(rec.sync_lateness)
    wit_t = None
    if witness is not None:
        ts, counters = sync_times(witness.take())
        witness.close()
        wit_t = ts - epoch_offset()      # on the loop's (and the probe's) clock
        pe = np.diff(ts) - period
        out["sync_witness"] = {"syncs": int(len(ts)), "counters_ok": bool(np.array_equal(
            counters, [j % 240 + 1 for j in range(len(counters))])),
            "period_error_us": _pcts(np.abs(pe)), "mean_period_error_us": float(pe.mean() * 1e6)
            if len(pe) else None, "over_50us_pct": float(np.mean(np.abs(pe) > 50e-6) * 100)
            if len(pe) else None}
    if probe_proc is not None:
        out["probe"] = _probe_result(probe_proc, rec, wit_t, period)
    return out


def _start_probe(seconds: float):
    import subprocess
    import tempfile

    raw = tempfile.NamedTemporaryFile(suffix=".npz", delete=False).name
    proc = subprocess.Popen([sys.executable, "-m", "can_bridge.rt_probe", "--seconds", str(seconds),
                             "--json", "--raw", raw], stdout=subprocess.PIPE, text=True)
    proc.raw = raw
    time.sleep(0.05)   # its start-up (imports) before the run's
    return proc


def _probe_result(proc, rec, wit_t, period: float) -> dict:
    """The probe's lateness, and how much of what the run missed falls on the probe's pauses:
    a step (or SYNC interval) is `paused` if the probe woke >= 100 us late inside it."""
    import os

    res = json.loads(proc.communicate(timeout=60)[0])
    d = np.load(proc.raw)
    os.unlink(proc.raw)
    late, t0 = d["late"], float(d["t0"])
    pause_at = t0 + np.arange(len(late)) * 1e-3
    big = pause_at[late >= 100e-6]

    def paused(starts):
        starts = starts[np.isfinite(starts)]
        if not len(starts) or not len(big):
            return 0.0, 0
        i = np.searchsorted(big, starts)
        hit = (i < len(big)) & (big[np.minimum(i, len(big) - 1)] < starts + period)
        return float(hit.mean() * 100), int(len(starts))

    n = rec.n_steps
    steps = rec.t_sync[:n]
    res["steps_paused_pct"] = paused(steps)[0]
    res["missed_steps_paused_pct"] = paused(steps[rec.miss])[0]
    if wit_t is not None and len(wit_t) > 1:
        bad = np.abs(np.diff(wit_t) - period) > 50e-6
        res["sync_intervals_paused_pct"] = paused(wit_t[:-1])[0]
        res["sync_intervals_over_50us_paused_pct"] = paused(wit_t[:-1][bad])[0]
    return res


def bench_estimator(seconds: float = 4.0, period: float = 1e-3) -> dict:
    """Velocity error vs the FMU's true qd (in-process ground truth, virtual bus).

    The torque sequence is fixed first (the PD demo closed around ideal sensing), then
    replayed open loop for every estimator, so each sees the same true trajectory and
    the error is the estimator's alone (in closed loop a laggy estimate also changes the
    trajectory). Reported: RMS and max |qd_est - qd_true| over the run, during the step
    response (0.5-1.5 s, lag dominates) and while settling (2-4 s, quantisation noise
    dominates); holding x0 at rest the counts are constant and the error is 0."""

    n = int(round(seconds / period))
    E = EstimatorName
    configs = [(E.ALPHA_BETA, 20.0), (E.ALPHA_BETA, 50.0), (E.ALPHA_BETA, 80.0),
               (E.LOWPASS, 20.0), (E.LOWPASS, 40.0), (E.DIFF, 0.0)]
    channel = f"virtual:bench-est-{time.monotonic_ns()}"
    plant = PlantNode(channel, x0=X0, period=period).start()
    truth = TruthRecorder(plant)
    rows = []
    try:
        with ControllerNode(channel, period=period, sensing=Sensing.IDEAL) as ctl:
            ctl.connect()
            ctl.reset_plant(X0)
            ref = ctl.run(PDStep(period), n, x0_hint=X0)
            ctl.configure_bench(truth_stream=False)
        u = ref.u.copy()
        truth.take()
        for name, bw in configs:
            with ControllerNode(channel, period=period, estimator=name,
                                bandwidth=bw or 40.0) as ctl:
                ctl.connect()
                ctl.reset_plant(X0)
                truth.take()
                rec = ctl.run(lambda j, x: u[j], n, x0_hint=X0)
            gt = truth.take()["x"]
            e_qd = rec.x[:, 3:] - gt[:, 3:]
            e_q = rec.x[:, :3] - gt[:, :3]
            slow = slice(int(2.0 / period), n + 1)               # settling, slow motion
            move = slice(int(0.5 / period), int(1.5 / period))    # the step response
            rows.append({
                "estimator": name, "bandwidth_hz": bw, "aborted": rec.aborted,
                "qd_rms_rad_s": np.sqrt(np.mean(e_qd ** 2, axis=0)).round(4).tolist(),
                "qd_rms_moving_rad_s": np.sqrt(np.mean(e_qd[move] ** 2, axis=0)).round(4).tolist(),
                "qd_rms_slow_rad_s": np.sqrt(np.mean(e_qd[slow] ** 2, axis=0)).round(4).tolist(),
                "qd_max_rad_s": np.abs(e_qd).max(axis=0).round(4).tolist(),
                "q_rms_rad": np.sqrt(np.mean(e_q ** 2, axis=0)).round(6).tolist()})
        peak = np.abs(gt[:, 3:]).max(axis=0).round(3).tolist()
    finally:
        truth.close()
        plant.close()
    return {"seconds": seconds, "true_qd_peak_rad_s": peak, "rows": rows}


def bench_faults(steps: int = 2000, rounds: int = 5, bus: str = "virtual:fault-bench") -> dict:
    """Per-step wall time p50 (us) of lockstep runs with no fault layer and with the layer
    installed (one fault of each plant-side layer, windows that never open), alternated in
    one process."""

    never = ({"kind": "drop", "target": "all", "trials": 10 ** 9},
             {"kind": "bias", "target": "encoder", "counts": 1, "trials": 10 ** 9},
             {"kind": "gain", "target": "drive", "gain": 1.1, "trials": 10 ** 9})
    out: dict = {"none": [], "layer": []}
    zero = np.zeros(3)
    for r in range(rounds):
        for name, faults in (("none", ()), ("layer", never)):
            spec = rig_for(f"{bus}-{r}-{name}", faults=parse_faults(faults))
            with open_rig(spec) as rig:
                rig.ctl.reset_plant(spec.x0)
                rec = rig.ctl.run(lambda j, x: zero, steps)
                out[name].append(np.diff(rec.t_sync) * 1e6)
    return {f"{k}_step_p50_us": float(np.median(np.concatenate(v))) for k, v in out.items()}


def _print(title: str, d: dict) -> None:
    print(f"== {title}")
    print(json.dumps(d, indent=1, default=str))


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m harness.bench.wire", description=__doc__.split("\n")[0])
    p.add_argument("what", nargs="?", default="all",
                   choices=("codec", "wire", "realtime", "faults", "estimator", "all"))
    p.add_argument("--bus", default="virtual")
    p.add_argument("--steps", type=int, default=3000, help="steps of the lockstep benchmark")
    p.add_argument("--seconds", type=float, default=10.0, help="length of the real-time run")
    p.add_argument("--sync", choices=choices(SyncSource), default=SyncSource.AUTO.value,
                   help="real time: SYNC from the kernel (SocketCAN) or the loop")
    p.add_argument("--rx", choices=choices(RxPath), default=RxPath.INLINE.value,
                   help="real time, kernel SYNC: the controller's receive inline or on a thread")
    p.add_argument("--trim", type=float, default=0.0, metavar="S", help="[wire] sync_trim")
    p.add_argument("--spin", type=float, default=2e-4, metavar="S", help="[wire] spin")
    p.add_argument("--strict", action="store_true", help="real time: the default watchdogs")
    p.add_argument("--no-probe", action="store_true", help="real time: no pause probe beside it")
    p.add_argument("--sched", choices=choices(Scheduling), default=Scheduling.DEFAULT.value,
                   help="scheduling policy of both processes (see can_bridge.host.set_scheduling)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    set_scheduling(args.sched)
    results = {}
    if args.what in ("codec", "all"):
        results["codec"] = bench_codec()
    if args.what in ("wire", "all"):
        results["wire"] = bench_wire(args.bus, args.steps)
    if args.what in ("realtime", "all"):
        results["realtime"] = bench_realtime(args.bus, args.seconds, sync=args.sync, rx=args.rx,
                                             trim=args.trim, spin=args.spin, strict=args.strict,
                                             probe=not args.no_probe)
    if args.what in ("faults", "all") and args.bus == "virtual":
        results["faults"] = bench_faults()
    if args.what in ("estimator", "all") and args.bus == "virtual":
        results["estimator"] = bench_estimator()
    if args.json:
        print(json.dumps(results, indent=1, default=str))
    else:
        for k, v in results.items():
            _print(k, v)
    return 0


if __name__ == "__main__":
    sys.exit(main())
