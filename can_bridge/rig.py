"""One rig: the stand-in plant (or the real arm), the controller's node and ground truth.

    with open_rig(RigSpec(wire, plant, period=1e-3, x0=X0, truth=True), on_frame=tap) as rig:
        rig.ctl.reset_plant(x0); rec = rig.ctl.run(policy, n)
        rig.truth.take()            # ground truth of that run (None without a bench)

What `open_rig` brings up, from the spec alone:
- `virtual` bus: the stand-in plant as a thread of this process (its step callback is
  the ground truth);
- another bus with `wire.start_plant`: `hil plant` as a child process, handed the whole
  `PlantProcess` as one JSON blob; it dies with its parent (PR_SET_PDEATHSIG); ground truth
  from its bench truth frames;
- `start_plant = false`: whatever answers on the bus (the real robot), no ground truth.
Then the controller connects (NMT, SDO mode 10, max torque) and the bench is configured.
`hil run`, `hil loop` and the benches all use this one routine.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
import json
import os
import signal
import subprocess
import sys
from typing import Optional

import numpy as np

from can_bridge.device.plant_node import PlantNode
from can_bridge.device.truth import TruthRecorder, TruthTap
from can_bridge.faults import FaultLayer, RigFaults, rig_faults
from can_bridge.master.controller_node import ControllerNode
from can_bridge.wire.bus import FrameHook, parse_spec
from can_bridge.wire.settings import PlantDevice, PlantSettings, Scheduling, SetpointTiming, WireSettings
from plants.errors import UserError
from plants.params import X0


class NullPlant:
    """A plant without physics (x stays where it is): isolates the wire's cost."""
    def __init__(self, step: float = 1e-3) -> None:
        self.step_size = step
        self.time = 0.0
        self.x = np.zeros(6)

    def reset(self, x0=None):
        self.x = np.zeros(6) if x0 is None else np.asarray(x0, dtype=float).copy()
        self.time = 0.0
        return self.x.copy()

    def step(self, tau):
        self.time += self.step_size
        return self.x.copy()

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class PlantProcess:
    """Everything a stand-in plant node is made from (what a `hil plant` child receives)."""
    bus: str
    period: float = 1e-3
    plant: PlantSettings = field(default_factory=PlantSettings)
    setpoint_timing: SetpointTiming = SetpointTiming.IDEAL
    x0: Optional[tuple] = None
    truth_stream: bool = False
    sync_timeout: float = 1.0      # SYNC loss when the master configures no cycle (lockstep)
    sync_loss_cycles: int = 8      # SYNC loss after this many communication cycles (0x1006)
    rpdo_timeout: int = 10
    null_plant: bool = False
    sched: Scheduling = Scheduling.DEFAULT
    encoder_fault_at: Optional[int] = None   # benches: encoder 1 invalid (OCF = 0) from step k on
    faults: tuple = ()             # can_bridge.faults specs as dicts (all of them: indices count)
    first_trial: int = 0           # the trial the next bench reset starts (resume)
    fault_log: Optional[str] = None   # where a child appends its injection records (JSON lines)

    def to_json(self) -> str:
        d = asdict(self)
        d["plant"] = self.plant.as_dict()
        return json.dumps(d)   # floats as shortest round-trip text: the period arrives exact

    @classmethod
    def from_json(cls, text: str) -> "PlantProcess":
        try:
            d = json.loads(text)
            d["plant"] = PlantSettings(**d["plant"])
            d["setpoint_timing"] = SetpointTiming(d["setpoint_timing"])
            d["sched"] = Scheduling(d["sched"])
            d["x0"] = None if d["x0"] is None else tuple(d["x0"])
            d["faults"] = tuple(d.get("faults", ()))
            return cls(**d)
        except (ValueError, KeyError, TypeError) as exc:
            raise UserError(f"plant specification: not a valid blob ({exc})") from None

    def node(self, on_step=None, on_frame: Optional[FrameHook] = None):
        """The PlantNode of this specification (not started)."""

        p = self.plant
        if p.device == PlantDevice.FMU:
            return self._fmu_node(on_step, on_frame)
        node = PlantNode(self.bus, NullPlant(self.period) if self.null_plant else None,
                         fmu=p.fmu or None, params=p.params, x0=self.x0, period=self.period,
                         setpoint_timing=self.setpoint_timing, sync_timeout=self.sync_timeout,
                         sync_loss_cycles=self.sync_loss_cycles, rpdo_timeout=self.rpdo_timeout,
                         truth_stream=self.truth_stream,
                         encoder_noise=p.encoder_noise, seed=p.seed, reset=p.reset,
                         start_error=p.start_error, start_velocity=p.start_velocity,
                         answer_order=p.answer_order, on_step=on_step, on_frame=on_frame)
        if self.encoder_fault_at is not None:
            k0 = self.encoder_fault_at

            def invalid(k, sample):
                if sample.joint == 0 and k >= k0:
                    sample.ocf = False
                return sample

            node.encoders.hook = invalid
        if self.faults:
            FaultLayer.from_process(self).install(node)
        return node

    def _fmu_node(self, on_step=None, on_frame: Optional[FrameHook] = None):
        """The network FMU's node; what it cannot honour is refused, naming the setting."""
        from can_bridge.device.fmu_node import FmuNode, refuse

        if self.null_plant:
            refuse("null_plant", True, "the FMU always has its physics")
        if self.encoder_fault_at is not None:
            refuse("encoder_fault_at", self.encoder_fault_at, "no Python encoder hook in the FMU")
        p = self.plant
        node = FmuNode(self.bus, fmu=p.bus_fmu or None, params=p.params, x0=self.x0, period=self.period,
                       setpoint_timing=self.setpoint_timing, sync_timeout=self.sync_timeout,
                       sync_loss_cycles=self.sync_loss_cycles, rpdo_timeout=self.rpdo_timeout,
                       truth_stream=self.truth_stream, encoder_noise=p.encoder_noise, seed=p.seed,
                       reset=p.reset, start_error=p.start_error, start_velocity=p.start_velocity,
                       answer_order=p.answer_order, on_step=on_step, on_frame=on_frame)
        if self.faults:
            try:
                node.install_faults(FaultLayer.from_process(self))
            except BaseException:
                node.close()
                raise
        return node


def _die_with_parent() -> None:   # runs in the child between fork and exec
    try:
        import ctypes
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except Exception:
        pass


def start_plant_process(spec: PlantProcess, quiet: bool = True) -> subprocess.Popen:
    """`hil plant` as a child process (python -m can_bridge.cli plant --spec-json ...)."""
    cmd = [sys.executable, "-m", "can_bridge.cli", "plant", "--spec-json", spec.to_json()]
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["HIL_PARENT_PID"] = str(os.getpid())   # the parent may die before PDEATHSIG is set
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL if quiet else None,
                            stderr=None, preexec_fn=_die_with_parent)


def stop_plant_process(proc: subprocess.Popen, timeout: float = 5.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


@dataclass(frozen=True)
class RigSpec:
    """A rig: how to talk to the arm, the stand-in hardware, the control period and x0."""
    wire: WireSettings = field(default_factory=WireSettings)
    plant: PlantSettings = field(default_factory=PlantSettings)
    period: float = 1e-3
    x0: tuple = X0
    truth: bool = False            # collect ground truth beside every run
    rpdo_timeout: Optional[int] = None   # of the stand-in drives; None: [wire] rpdo_timeout
                                         # (benchmarks raise it)
    null_plant: bool = False       # stand-in without physics (benchmarks of the wire)
    sched: Optional[Scheduling] = None   # None: [wire] sched
    controller: dict = field(default_factory=dict)   # extra ControllerNode options
    plant_options: dict = field(default_factory=dict)   # extra PlantProcess fields (benches)
    bench: Optional[bool] = None   # use the bench node: None = if it answers and we started
                                   # the plant, True = require it, False = never (the robot)
    connect_timeout: Optional[float] = None   # s; None: [wire] connect_timeout
    faults: tuple = ()             # can_bridge.faults.FaultSpec; none: no fault layer at all
    first_trial: int = 0           # index of the first trial run on this rig (resume)

    def plant_process(self, bus: str, truth_stream: bool,
                      fault_log: Optional[str] = None) -> PlantProcess:
        plant_side = any(f.layer != "host" for f in self.faults)
        w = self.wire
        watchdogs = {"rpdo_timeout": w.rpdo_timeout if self.rpdo_timeout is None else self.rpdo_timeout,
                     "sync_loss_cycles": w.sync_loss_cycles, "sync_timeout": w.sync_timeout}
        return PlantProcess(bus=bus, period=self.period, plant=self.plant,
                            setpoint_timing=w.setpoint_timing,
                            x0=tuple(self.x0), truth_stream=truth_stream,
                            null_plant=self.null_plant,
                            sched=self.plant.sched if self.sched is None else self.sched,
                            faults=tuple(f.as_dict() for f in self.faults) if plant_side else (),
                            first_trial=self.first_trial, fault_log=fault_log,
                            **{**watchdogs, **self.plant_options})


@dataclass
class Rig:
    spec: RigSpec
    ctl: Optional[ControllerNode]
    plant: Optional[PlantNode] = None           # the stand-in, in this process (or an FmuNode)
    proc: Optional[subprocess.Popen] = None     # the stand-in, in a child process
    truth: Optional[TruthRecorder | TruthTap] = None   # None: no ground truth
    faults: Optional[RigFaults] = None          # injection records, host faults; None: no faults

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
                stop_plant_process(self.proc)
            if self.faults is not None:
                self.faults.close()

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_rig(spec: RigSpec, on_frame: Optional[FrameHook] = None) -> Rig:
    """Bring the rig up (see the module docstring); a clear UserError if it cannot be."""
    w = spec.wire
    bus = parse_spec(w.bus)
    if bus.is_virtual and not w.start_plant:
        raise UserError("--no-plant: the virtual bus lives in this process, so its plant must too")
    rig = Rig(spec, None)
    try:
        fault_log = None
        if spec.faults:
            rig.faults, fault_log = rig_faults(spec, bus.is_virtual)
        if bus.is_virtual:
            # lockstep: the stand-in answers in the controller's thread (no hand-over per step)
            # the stand-in answers in the controller's thread: no hand-over per step (lockstep),
            # no thread that must wake in time (real time; an idle CPU wakes late)
            rig.plant = spec.plant_process(bus.text, truth_stream=False).node().start(in_sender=True)
            if rig.faults is not None:
                rig.faults.layer = rig.plant.faults
            if spec.truth:
                rig.truth = TruthRecorder(rig.plant)
        elif w.start_plant:
            rig.proc = start_plant_process(spec.plant_process(bus.text, truth_stream=spec.truth,
                                                              fault_log=fault_log))
        options = dict(period=spec.period, timing=w.effective_timing, sensing=w.sensing,
                       estimator=w.estimator, bandwidth=w.bandwidth,
                       measure_timeout=w.measure_timeout, heartbeat_ms=w.heartbeat_ms,
                       heartbeat_timeout_ms=w.heartbeat_timeout_ms,
                       torque_tolerance=w.torque_tolerance, sdo_timeout=w.sdo_timeout,
                       enable_timeout=w.enable_timeout, max_missed=w.max_missed, spin=w.spin,
                       rpdo_timeout=w.rpdo_timeout, sync=w.sync, sync_trim=w.sync_trim,
                       rx=w.rx, rcvbuf=w.rcvbuf, sched=w.sched if spec.sched is None else spec.sched,
                       busy_wait=w.busy_wait, answer_reserve=w.answer_reserve,
                       on_frame=on_frame)
        if rig.proc is not None and spec.truth:   # truth from the plant's frames, as tapped
            rig.truth = options["on_frame"] = TruthTap(on_frame)
        rig.ctl = ControllerNode(bus, **{**options, **spec.controller})
        try:
            bench = spec.bench if spec.bench is not None else (None if w.start_plant else False)
            timeout = spec.connect_timeout or w.connect_timeout or (30.0 if rig.proc else 5.0)
            rig.ctl.connect(timeout=timeout, bench=bench)
        except UserError:
            if rig.proc is not None and rig.proc.poll() is not None:
                raise UserError(f"the plant process exited with status {rig.proc.returncode} "
                                "before it answered") from None
            raise
        if rig.ctl.has_bench:
            rig.ctl.configure_bench(setpoint_timing=w.setpoint_timing,
                                    truth_stream=True if (rig.proc and spec.truth) else None)
        elif rig.proc is not None:
            rig.truth = None      # no bench, no truth frames
    except BaseException:
        rig.close()
        raise
    return rig


def rig_for(bus: str, **changes) -> RigSpec:
    """A RigSpec with the default wire on `bus`, other fields as given (tests, benches)."""
    wire = changes.pop("wire", {})
    return replace(RigSpec(), wire=WireSettings(**{**WireSettings().as_dict(), "bus": bus, **wire}),
                   **changes)
