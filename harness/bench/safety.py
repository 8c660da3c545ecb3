"""`hil bench safety`: time to the safe state for the fault matrix of docs/safety.md.

    ../shared/uml-vcan/run-in-uml-vcan.sh .venv/bin/hil bench safety --bus socketcan:vcan0

Each scenario starts the stand-in plant as its own process (and, where the fault is the
controller's, the controller too), injects the fault and measures on an independent
observer (python-can on the same bus, kernel receive times) the time from the fault to the
first frame that shows the safe state: the controller's disable RPDO (controlword 0x0000)
or a drive's EMCY. p50 and max over --tries. No assertion: this is a measurement.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from can_bridge.rig import PlantProcess, RigSpec, open_rig, start_plant_process
from can_bridge.wire import codec
from can_bridge.wire.bus import open_bus, parse_spec
from can_bridge.wire.settings import WireSettings
from plants.params import X0

SCENARIOS = ("plant-killed", "controller-killed", "controller-stopped", "rogue-torque",
             "encoder-invalid", "sync-lost")


class Observer:
    """Every frame on the bus with its kernel receive time (CLOCK_REALTIME)."""

    def __init__(self, bus: str):
        self.bus = open_bus(bus, rcvbuf=1 << 24)   # a slow reader must lose nothing
        self.frames: list[tuple[float, int, bytes]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                self.frames.append((m.timestamp, m.arbitration_id, bytes(m.data)))

    def settle(self, limit: float = 3.0) -> None:
        """Wait until the reader has caught up with now (heartbeats keep the bus busy)."""
        now, end = time.time(), time.monotonic() + limit
        while time.monotonic() < end and not (self.frames and self.frames[-1][0] >= now):
            time.sleep(0.01)

    def first(self, after: float, pred) -> float | None:
        self.settle()
        for ts, fid, data in list(self.frames):
            if ts >= after and pred(fid, data):
                return ts
        return None

    def wait_count(self, fid: int, n: int, timeout: float = 30.0) -> float:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if sum(1 for _, f, _ in list(self.frames) if f == fid) >= n:
                return time.time()
            time.sleep(0.005)
        raise RuntimeError(f"fewer than {n} frames 0x{fid:03X} in {timeout} s")

    def close(self):
        self._stop.set()
        self._t.join()
        self.bus.shutdown()


def _disable(fid: int, data: bytes) -> bool:
    return fid in codec.DRIVE_RPDO_IDS and len(data) == 4 and data[0] == 0 and data[1] == 0


def _emcy(fid: int, data: bytes) -> bool:
    return fid in tuple(codec.EMCY_BASE + n for n in codec.DRIVE_NODES) and len(data) == 8 \
        and (data[0] | data[1] << 8) != 0


def _plant(bus: str, **kw):
    return start_plant_process(PlantProcess(bus=bus, **kw))


def _controller_child(bus: str, timing: str, stall_at: int | None = None,
                      sync: str = "auto") -> subprocess.Popen:
    cmd = [sys.executable, "-m", "harness.bench.safety", "child", "--bus", bus, "--timing", timing,
           "--sync", sync]
    if stall_at is not None:
        cmd += ["--stall-at", str(stall_at)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL)


def _rig(bus: str, timing: str, **plant_options):
    """A controller in this process against a plant process it starts (rig.proc)."""
    rpdo = plant_options.pop("rpdo_timeout", 10)
    return open_rig(RigSpec(wire=WireSettings(bus=bus, timing=timing), period=1e-3, x0=X0,
                            controller={"max_missed": 20}, rpdo_timeout=rpdo,
                            plant_options=plant_options))


def one_try(scenario: str, bus: str, timing: str) -> float | None:
    """Seconds from the fault to the first frame of the safe state (None: not seen)."""
    obs = Observer(bus)
    procs = []
    try:
        if scenario in ("controller-killed", "controller-stopped", "sync-lost"):
            # the drives tolerate the guest's own hiccups of setpoints (the watchdog measured
            # here is the SYNC / heartbeat one), except for a stopped controller: the kernel's
            # SYNC (real time on SocketCAN) goes on without it, so the RPDO watchdog (10
            # cycles) is the one that faults the drives
            stopped = scenario == "controller-stopped"
            procs.append(_plant(bus, sync_timeout=1.0, rpdo_timeout=10 if stopped else 1000))
            # SYNC lost while the controller lives: its own loop stops sending it
            ctl = _controller_child(bus, timing, stall_at=300 if scenario == "sync-lost" else None,
                                    sync="loop" if scenario == "sync-lost" else "auto")
            procs.append(ctl)
            try:
                obs.wait_count(codec.SYNC_ID, 300)
            except RuntimeError:
                return None     # the controller did not get going (a spontaneous fault)
            if scenario == "sync-lost":        # the child stops sending SYNC at step 300
                time.sleep(1.5)
                t_fault = max(ts for ts, f, _ in list(obs.frames) if f == codec.SYNC_ID)
            else:
                t_fault = time.time()
                ctl.send_signal(signal.SIGKILL if scenario == "controller-killed" else signal.SIGSTOP)
            time.sleep(1.5)
            t = obs.first(0.0, _emcy)
            if t is not None and t < t_fault:
                return None     # a drive faulted on its own before the fault: not a try
            return _delay(t, t_fault)
        rig = _rig(bus, timing, rpdo_timeout=1000,
                   **({"encoder_fault_at": 300} if scenario == "encoder-invalid" else {}))
        procs.append(rig.proc)
        try:
            rig.ctl.reset_plant(X0)
            box = {}

            def policy(j, x):
                if j == 300 and scenario == "plant-killed":
                    box["t"] = time.time()
                    os.kill(rig.proc.pid, signal.SIGKILL)
                if j == 300 and scenario == "rogue-torque":
                    box["t"] = _rogue(bus)
                return np.zeros(3)

            rec = rig.ctl.run(policy, 3000, x0_hint=X0)
            if scenario == "encoder-invalid":   # the first invalid reading on the bus
                box["t"] = obs.first(0.0, lambda f, d: f == codec.ENCODER_IDS[0]
                                     and not codec.decode_encoder(d).valid)
            time.sleep(0.2)
            if not rec.aborted or "t" not in box or box["t"] is None:
                return None
            return _delay(obs.first(box["t"], _disable), box["t"])
        finally:
            rig.close()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        obs.close()


def _delay(t: float | None, t0: float) -> float | None:
    return None if t is None else t - t0


def _rogue(bus: str) -> float:
    """A third node: max torque 0x6072 up over SDO, then its own setpoints, in a thread."""
    import can
    import struct
    spec = parse_spec(bus)
    rogue = can.Bus(interface=spec.interface, channel=spec.channel, **spec.kwargs)
    sdo = bytes([0x2B, 0x72, 0x60, 0]) + struct.pack("<H", 30000) + b"\0\0"
    rogue.send(can.Message(arbitration_id=codec.SDO_RX_BASE + 1, data=sdo, is_extended_id=False))
    t0 = time.time()

    def spam():
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            rogue.send(can.Message(arbitration_id=codec.DRIVE_RPDO_IDS[0],
                                   data=struct.pack("<Hh", 0x0F, 30000), is_extended_id=False))
            time.sleep(0.0002)
        rogue.shutdown()

    threading.Thread(target=spam, daemon=True).start()
    return t0


def child(args) -> int:
    """The controller as its own process, for the faults that hit it."""
    rig = open_rig(RigSpec(wire=WireSettings(bus=args.bus, timing=args.timing, start_plant=False,
                                             sync=args.sync),
                           x0=X0, controller={"max_missed": 1000}, bench=True,
                           connect_timeout=60.0))
    rig.ctl.reset_plant(X0)

    def policy(j, x):
        if j == args.stall_at:
            time.sleep(5.0)     # alive (heartbeat on) but no SYNC
        return np.zeros(3)

    rec = rig.ctl.run(policy, 100000, x0_hint=X0)
    rig.close()
    print(f"child: {rec.steps_done} steps, {rec.abort_reason or 'done'}", file=sys.stderr, flush=True)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hil bench safety", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd")
    c = sub.add_parser("child")
    c.add_argument("--bus", required=True)
    c.add_argument("--timing", default="realtime")
    c.add_argument("--stall-at", type=int, default=None)
    c.add_argument("--sync", default="auto")
    p.add_argument("--bus", default="socketcan:vcan0")
    p.add_argument("--tries", type=int, default=10)
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--timings", default="realtime,lockstep")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.cmd == "child":
        return child(args)
    out = {}
    for scenario in args.scenarios.split(","):
        for timing in args.timings.split(","):
            delays = [one_try(scenario, args.bus, timing) for _ in range(args.tries)]
            seen = [d for d in delays if d is not None]
            row = {"tries": args.tries, "seen": len(seen),
                   "p50_ms": float(np.median(seen) * 1e3) if seen else None,
                   "max_ms": float(max(seen) * 1e3) if seen else None}
            out[f"{scenario} ({timing})"] = row
            print(f"{scenario:20s} {timing:9s} seen {row['seen']:2d}/{args.tries}  "
                  f"p50 {row['p50_ms'] if row['p50_ms'] is None else round(row['p50_ms'], 2)} ms  "
                  f"max {row['max_ms'] if row['max_ms'] is None else round(row['max_ms'], 2)} ms",
                  flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
