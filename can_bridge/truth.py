"""Ground truth beside a run: never part of what the controller decodes.

`TruthRecorder` takes the FMU's exact state from an in-process PlantNode's step callback;
`TruthListener` takes it from the bench truth frames (float32) of a plant in another
process, on its own bus endpoint.
"""
from __future__ import annotations

import math
from typing import Optional
import threading
import time

import numpy as np

from can_bridge import bus as canbus
from can_bridge import codec
from can_bridge.ports import make_port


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


class TruthListener:
    """Ground truth of a plant in another process: listens to SYNC and the bench truth
    frames (float32) on its own bus endpoint, in a thread that drains promptly. Turn the
    stream on with `ControllerNode.configure_bench(truth_stream=True)`."""

    def __init__(self, bus: str) -> None:
        self._bus = canbus.open_bus(bus, (codec.SYNC_ID,) + codec.TRUTH_IDS, rcvbuf=1 << 22)
        self.port = make_port(self._bus)
        self._counters: list[int] = []
        self._x: list[list[float]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="truth-listener", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        cur: Optional[list[float]] = None
        counter = 0
        got = 0
        while not self._stop.is_set():
            r = self.port.recv(0.05)
            if r is None:
                continue
            fid, data = r
            if fid == codec.SYNC_ID and len(data) == 1:
                counter, cur, got = data[0], [math.nan] * 6, 0
            elif fid in codec.TRUTH_IDS and len(data) == 8 and cur is not None:
                i = codec.TRUTH_IDS.index(fid)
                cur[i], cur[3 + i] = codec.decode_truth(data)
                got |= 1 << i
                if got == 7:
                    with self._lock:
                        self._counters.append(counter)
                        self._x.append(cur)
                    cur = None

    def take(self, settle: float = 0.05) -> dict[str, np.ndarray]:
        time.sleep(settle)   # the last frames may still be in flight
        with self._lock:
            c, x = self._counters, self._x
            self._counters, self._x = [], []
        return _truth_arrays(c, x, None, None)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._bus.shutdown()


def _truth_arrays(counters, xs, ks, taus) -> dict[str, np.ndarray]:
    out = {"counter": np.asarray(counters, dtype=np.int64),
           "x": np.asarray(xs, dtype=float).reshape(-1, 6)}
    if ks is not None:
        out["k"] = np.asarray(ks, dtype=np.int64)
        out["tau"] = np.asarray(taus, dtype=float).reshape(-1, 3)
    return out
