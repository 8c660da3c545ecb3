"""The plant side of the faults: the fault at run time (Active: window, selector, its own
random stream per trial), the records, and the layer around a PlantNode (wire port,
encoder and drive hooks, FMU parameters at the reset)."""
from __future__ import annotations

import collections
import copy
import json
import math
import os
import random
import signal
import time
from typing import Optional

from can_bridge.faults.port import FaultyPort
from can_bridge.faults.spec import INF, FaultSpec, parse_faults
from plants.errors import UserError
from plants.params import TRUE


class Active:
    """One fault at run time: its window and selector (per-trial counters and random
    stream, so a trial's injections do not depend on the trials before it)."""

    __slots__ = ("spec", "kind", "t_lo", "t_hi", "s_lo", "s_hi", "p", "every", "count", "seed",
                 "n_match", "n_inj", "rng", "what")

    def __init__(self, spec: FaultSpec, period: float) -> None:
        self.spec = spec
        self.kind = spec.kind_object
        self.t_lo, t_hi = spec.trials
        self.t_hi = INF if t_hi is None else t_hi
        self.s_lo, self.s_hi = spec.step_window(period)
        self.p = spec.param("p")
        self.every = spec.param("every")
        self.count = spec.param("count")
        self.seed = spec.param("seed")
        self.what = spec.resolved()
        self.new_trial(-1)

    def new_trial(self, trial: int) -> None:
        self.n_match = self.n_inj = 0
        self.rng = random.Random(f"{self.seed}:{self.spec.index}:{trial}")

    def open(self, trial: int) -> bool:
        return self.t_lo <= trial <= self.t_hi

    def fires(self, trial: int, step: int) -> bool:
        if not (self.t_lo <= trial <= self.t_hi and self.s_lo <= step <= self.s_hi):
            return False
        self.n_match += 1
        if self.every > 1 and self.n_match % self.every:
            return False
        if self.p < 1.0 and self.rng.random() >= self.p:
            return False
        if self.count is not None and self.n_inj >= self.count:
            return False
        self.n_inj += 1
        return True


class Recorder:
    """Where the injection records go: a queue in this process, or a JSON-lines file (a
    plant child process; the parent reads it)."""

    def __init__(self, path: Optional[str] = None) -> None:
        self.queue: collections.deque = collections.deque()
        self._fh = open(path, "a", buffering=1) if path else None   # line-buffered

    def __call__(self, r: dict) -> None:
        if self._fh is not None:
            self._fh.write(json.dumps(r) + "\n")
        else:
            self.queue.append(r)

    def take(self) -> list[dict]:
        q, out = self.queue, []
        while q:
            out.append(q.popleft())
        return out

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


class FaultLayer:
    """The plant side's faults (wire, encoder, drive, plant); see the module docstring."""
    def __init__(self, specs, period: float, first_trial: int = 0,
                 record: Optional[Recorder] = None) -> None:
        self.specs = parse_faults(specs)
        self.period = float(period)
        self.trial = first_trial - 1      # the first bench reset starts trial `first_trial`
        self.step = -1                    # the SYNC step being handled
        self._next = 0                    # the step of the next SYNC
        self.recorder = record or Recorder()
        act = [Active(f, self.period) for f in self.specs if f.layer != "host"]
        self.active = act
        # by the hooks their kinds have (faults.kinds)
        self.wire = [a for a in act if a.kind.frame or a.kind.incoming or a.kind.answer]
        self.encoder = [a for a in act if a.kind.encoder]
        self.drive = [a for a in act if a.kind.drive]
        self.params = [a for a in act if a.kind.at_reset]
        self.node = None
        self.port: Optional[FaultyPort] = None
        self._dead = [collections.deque() for _ in range(3)]   # dead_time lines per drive

    @classmethod
    def from_process(cls, spec) -> "FaultLayer":
        """The layer of a PlantProcess (faults as dicts, first_trial, fault_log)."""
        return cls(spec.faults, spec.period, spec.first_trial, Recorder(spec.fault_log))

    # ---- records
    def record(self, a: Active, action: str, fid: int = -1, data=b"", value: float = math.nan,
               detail: str = "", step: Optional[int] = None) -> None:
        f = a.spec
        r = {"t_ns": time.time_ns(), "trial": self.trial, "step": self.step if step is None else step,
             "fault": f.index, "kind": f.kind, "target": f.target, "action": action, "id": fid,
             "data": list(data), "detail": detail, "spec": f.compact()}
        if value == value:
            r["value"] = value
        self.recorder(r)

    def take(self) -> list[dict]:
        return self.recorder.take()

    # ---- installation
    def install(self, node) -> "FaultLayer":
        """Around a PlantNode that has not started yet (its loop binds the port)."""
        if getattr(node, "_thread", None) is not None:
            raise RuntimeError("install the fault layer before the plant node starts")
        self.node = node
        node.faults = self
        if self.params and not isinstance(getattr(node.plant, "params", None), dict):
            raise UserError(f"faults[{self.params[0].spec.index}] (param): this plant has no "
                            "FMU parameters")
        node.plant = _FaultyPlant(node.plant, self)
        # always: the port counts the SYNCs (the step every window refers to)
        self.port = node.port = FaultyPort(node.port, self)
        if self.encoder:
            inner = node.encoders.hook
            hook = self._encoder_hook
            node.encoders.hook = hook if inner is None else (
                lambda k, s: None if (s := inner(k, s)) is None else hook(k, s))
        if self.drive:
            node.drive_hook = self._drive_hook
        return self

    # ---- trial and step bookkeeping
    def new_trial(self, plant, reset: bool = True) -> None:
        """At the bench reset, or a trial mark without one (the service thread; no SYNC
        flows): parameter changes need the reset."""
        self.trial += 1
        self._next = 0
        self.step = -1
        for a in self.active:
            a.new_trial(self.trial)
        for q in self._dead:
            q.clear()
        if self.port is not None:
            self.port.new_trial()
        if self.params and reset:
            self._apply_params(plant)

    def on_sync(self) -> int:
        self.step = self._next
        self._next += 1
        return self.step

    def next_params(self, base: dict) -> dict:
        """The parameters the next bench reset gives (`base` until the first), changing nothing:
        a plant that must know them before it resets (the network FMU) asks first; the reset's
        own new_trial then gives the same values (the kinds' draws are seeded per trial)."""
        trial = self.trial + 1
        shadow = _Shadow(trial)
        params = dict(getattr(self, "_base_params", base))
        for a in self.params:
            b = copy.copy(a)
            b.new_trial(trial)
            a.kind.at_reset(b, shadow, params, TRUE)
        return params

    def _apply_params(self, plant) -> None:
        if not hasattr(self, "_base_params"):
            self._base_params = dict(plant.params)
        params = dict(self._base_params)
        for a in self.params:
            a.kind.at_reset(a, self, params, TRUE)
        plant.params = params

    def dead_line(self, i: int) -> collections.deque:
        """Drive i's delay line (dead_time): cleared at every trial's start."""
        return self._dead[i]

    # ---- encoders: hook(k, sample) -> sample | None
    def _encoder_hook(self, k, s):
        trial, step = self.trial, self.step
        for a in self.encoder:
            if s.joint in a.what and a.fires(trial, step):
                a.kind.encoder(a, s, self)
        return s

    # ---- drives: hook(i, drive io, per mille after the drive's own limits) -> per mille applied
    def _drive_hook(self, i: int, d, cmd: int) -> int:
        for a in self.drive:
            if i in a.what:
                cmd, stop = a.kind.drive(a, self, i, d, cmd)
                if stop:
                    return cmd
        return cmd

    # ---- plant kill (from the port, at a SYNC)
    def kill(self, a: Active) -> None:
        child = self.node.in_foreground   # a `hil plant` child serving in its main thread
        self.record(a, "kill", detail="plant process SIGKILLed" if child else "plant stopped")
        if child:
            self.recorder.close()
            os.kill(os.getpid(), signal.SIGKILL)
        self.node._stop.set()     # in-process: the plant answers nothing more


class _Shadow:
    """What a kind's at_reset reads of the layer, for next_params: the trial; no records."""

    def __init__(self, trial: int) -> None:
        self.trial = trial

    def record(self, *args, **kwargs) -> None:
        pass


class _FaultyPlant:
    """The node's plant, with the bench reset reported to the layer (trial count, parameter
    changes). `step` is the plant's own bound method: nothing added per SYNC."""

    def __init__(self, plant, layer: FaultLayer) -> None:
        self._plant = plant
        self._layer = layer
        self.step = plant.step

    @property
    def time(self):
        return self._plant.time

    @property
    def params(self):
        return self._plant.params

    @params.setter
    def params(self, v):
        self._plant.params = v

    def reset(self, x0=None):
        self._layer.new_trial(self._plant)
        return self._plant.reset(x0)

    def close(self) -> None:
        self._plant.close()

    def __getattr__(self, name):
        return getattr(self._plant, name)
