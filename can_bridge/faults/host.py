"""The rig's side of the faults: the injection records the session logs (from the
in-process layer, or from a plant child's JSON-lines file) and the host faults around the
policy call (the controller's code is not touched)."""
from __future__ import annotations

import collections
import json
import os
import tempfile
from typing import Optional

from can_bridge.faults.layer import Active
from can_bridge.faults.spec import check_rig, parse_faults


class RigFaults:
    """The controller's view of a rig's faults (see the module docstring)."""

    def __init__(self, specs, period: float, layer=None, log_path: Optional[str] = None,
                 first_trial: int = 0) -> None:
        self.specs = parse_faults(specs)
        self.period = period
        self.layer = layer
        self.log_path = log_path
        self._offset = 0
        self._host = [Active(f, period) for f in self.specs if f.kind_object.policy]
        self._records: collections.deque = collections.deque()

    def take(self) -> list[dict]:
        """Every injection since the last call, in time order."""
        out = []
        if self.layer is not None:
            out += self.layer.take()
        if self.log_path is not None:
            try:
                with open(self.log_path, "rb") as fh:
                    fh.seek(self._offset)
                    chunk = fh.read()
            except OSError:
                chunk = b""
            end = chunk.rfind(b"\n") + 1        # whole lines only: the child may be writing
            self._offset += end
            out += [json.loads(line) for line in chunk[:end].splitlines() if line.strip()]
        q = self._records
        while q:
            out.append(q.popleft())
        out.sort(key=lambda r: r["t_ns"])
        return out

    def wrap_policy(self, policy, trial: int):
        """The policy with this trial's host faults around it (the policy itself if none)."""
        faults = [a for a in self._host if a.open(trial)]
        if not faults:
            return policy
        for a in faults:
            a.new_trial(trial)
        return _FaultyPolicy(policy, faults, trial, self._records)

    def close(self) -> None:
        if self.log_path is not None:
            try:
                os.unlink(self.log_path)
            except OSError:
                pass


def rig_faults(spec, virtual: bool) -> tuple[RigFaults, Optional[str]]:
    """For open_rig: the RigFaults of a RigSpec with faults, and the file a plant child
    writes its records to (None in-process: the layer's queue is read directly)."""
    check_rig(spec.faults, virtual, spec.wire.start_plant)
    path = None
    if not virtual and any(f.layer != "host" for f in spec.faults):
        fd, path = tempfile.mkstemp(prefix="hil-faults-", suffix=".jsonl")
        os.close(fd)
    return RigFaults(spec.faults, spec.period, log_path=path, first_trial=spec.first_trial), path


class _FaultyPolicy:
    """A policy with its kinds' `policy` hooks before each call."""

    def __init__(self, policy, faults, trial, records) -> None:
        self._policy, self._faults, self._trial, self._records = policy, faults, trial, records

    @property
    def updates(self):
        return self._policy.updates

    def __getattr__(self, name):
        return getattr(self._policy, name)

    def __call__(self, j, x):
        for a in self._faults:
            a.kind.policy(a, self._records, self._trial, j)
        return self._policy(j, x)
