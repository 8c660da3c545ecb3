"""Ground truth beside a run: never part of what the controller decodes.

`TruthRecorder` takes the FMU's exact state from an in-process PlantNode's step callback;
`TruthTap` takes it from the bench truth frames (float32) of a plant in another process, as
the controller's frame tap sees them.
"""
from __future__ import annotations

import math
from array import array
from typing import Optional
import threading
import time

import numpy as np

from can_bridge.wire import codec


class TruthRecorder:
    """In-process ground truth: collects PlantStep records from a PlantNode."""

    def __init__(self, plant) -> None:
        self.plant = plant
        self.steps: list = []   # plant_node.PlantStep records
        plant.add_step_callback(self.steps.append)

    def take(self) -> dict[str, np.ndarray]:
        steps, self.steps[:] = list(self.steps), []
        return _truth_arrays([s.counter for s in steps], [s.x for s in steps],
                             [s.k for s in steps], [s.tau for s in steps])

    def close(self) -> None:
        try:
            self.plant.remove_step_callback(self.steps.append)
        except ValueError:
            pass


class TruthTap:
    """Ground truth of a plant in another process, from the bench truth frames (float32) as
    the controller's frame tap sees them: no socket or thread of its own (a thread that
    wakes for every SYNC and truth frame costs the loop its timing). It wraps the tap
    (`inner`, or none) and passes every frame on; turn the stream on with
    `ControllerNode.configure_bench(truth_stream=True)`."""

    def __init__(self, inner=None) -> None:
        self.inner = inner
        self._raw = getattr(inner, "raw", None)
        # arrays of machine numbers: a trial's truth grows a few hundred kB, not a list of
        # lists (allocation and page faults on the hot path)
        self._counters = array("q")
        self._x = array("d")
        self._cur: Optional[list[float]] = None
        self._got = 0
        self._counter = 0
        self._lock = threading.Lock()
        self._index = {fid: i for i, fid in enumerate(codec.TRUTH_IDS)}
        self._encoders = frozenset(codec.ENCODER_IDS)

    def _see(self, direction: str, fid: int, data: bytes) -> None:
        # a sample belongs to the SYNC its answer's encoder frames name (a late answer comes
        # after the next SYNC on the wire): the truth frames follow them in the answer
        if fid in self._encoders:
            if len(data) == 4 and (self._cur is None or data[3] != self._counter):
                self._counter, self._cur, self._got = data[3], [math.nan] * 6, 0
            return
        i = self._index.get(fid)
        if i is None or self._cur is None or len(data) != 8:
            return
        cur = self._cur
        cur[i], cur[3 + i] = codec.decode_truth(data)
        self._got |= 1 << i
        if self._got == 7:
            with self._lock:
                self._counters.append(self._counter)
                self._x.extend(cur)
            self._cur = None

    def raw(self, direction: str, arb_id: int, data: bytes, t: Optional[float] = None) -> None:
        self._see(direction, arb_id, data)
        if self._raw is not None:
            self._raw(direction, arb_id, data, t)
        elif self.inner is not None:
            self.inner(_message(direction, arb_id, data, t), direction)

    def __call__(self, msg, direction: str) -> None:
        if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
            self._see(direction, msg.arbitration_id, bytes(msg.data))
        if self.inner is not None:
            self.inner(msg, direction)

    def take(self) -> dict[str, np.ndarray]:
        with self._lock:
            c, x = np.frombuffer(self._counters, np.int64).copy(), np.frombuffer(self._x).copy()
            del self._counters[:], self._x[:]
        return _truth_arrays(c, x, None, None)

    def close(self) -> None:
        pass


def _message(direction: str, arb_id: int, data: bytes, t: Optional[float]):
    import can
    return can.Message(timestamp=t or time.time(), arbitration_id=arb_id, data=data,
                       is_extended_id=False, is_rx=direction == "rx")


def _truth_arrays(counters, xs, ks, taus) -> dict[str, np.ndarray]:
    out = {"counter": np.asarray(counters, dtype=np.int64),
           "x": np.asarray(xs, dtype=float).reshape(-1, 6)}
    if ks is not None:
        out["k"] = np.asarray(ks, dtype=np.int64)
        out["tau"] = np.asarray(taus, dtype=float).reshape(-1, 3)
    return out
