"""Time per doStep of the arm FMU: FMPy's convenience wrappers vs. preallocated ctypes.

    .venv/bin/python -m fmus.bench_fmu [--steps 4000] [--build]     (or: hil fmu bench)

Each variant runs `steps` communication steps of 1 ms (10 internal RK4 steps each) under a
smooth torque, after a reset and 200 warm-up steps; every step is timed on its own
(perf_counter_ns) and the median and 99th percentile are printed. One step is
set tau (3) + doStep + get x (6):
  fmpy-wrappers   FMU3Slave.setFloat64 / doStep / getFloat64 (new ctypes arrays per call)
  ctypes-direct   ArmFMU.step: the C functions with preallocated arrays (input checks included)
  doStep-only     the bare fmi3DoStep C call: the physics cost without any set/get
--build also times a clean build (generate, CMake configure and compile, zip, validate)
into a temporary folder.
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from fmus.build import build_fmu_report
from fmus.runtime import INPUTS, STATE, ArmFMU


def _torque(k: int) -> tuple[float, float, float]:
    t = k * 1e-3
    return (0.05 * math.sin(2.0 * t), 0.04 * math.sin(3.1 * t + 1.0), 0.03 * math.sin(4.3 * t + 2.0))


def _summary(ns: list[int]) -> tuple[float, float]:
    a = np.asarray(ns, dtype=float) / 1e3  # microseconds
    return float(np.median(a)), float(np.percentile(a, 99))


def bench_steps(steps: int = 4000, warmup: int = 200) -> dict[str, tuple[float, float]]:

    clock = time.perf_counter_ns
    torques = [_torque(k) for k in range(steps + warmup)]
    out: dict[str, tuple[float, float]] = {}
    with ArmFMU(step=1e-3) as arm:
        s = arm.slave
        vr_tau = [arm._vr[n] for n in INPUTS]
        vr_x = [arm._vr[n] for n in STATE]

        arm.reset()
        t, dt, ns = 0.0, 1e-3, []
        for k, tau in enumerate(torques):
            t0 = clock()
            s.setFloat64(vr_tau, list(tau))
            s.doStep(t, dt)
            np.array(s.getFloat64(vr_x))
            t1 = clock()
            t = (k + 1) * dt
            if k >= warmup:
                ns.append(t1 - t0)
        out["fmpy-wrappers"] = _summary(ns)
        x_wrappers = np.array(s.getFloat64(vr_x))

        arm.reset()
        ns = []
        for k, tau in enumerate(torques):
            t0 = clock()
            x = arm.step(tau)
            t1 = clock()
            if k >= warmup:
                ns.append(t1 - t0)
        out["ctypes-direct"] = _summary(ns)
        if not np.array_equal(x, x_wrappers):  # both paths must drive the same FMU identically
            raise RuntimeError("the two call paths gave different trajectories")

        arm.reset()
        do, inst, refs, ns = arm._c_do, arm._inst, arm._do_refs, []
        ct, cdt, ctrue = arm._c_t, arm._c_dt, arm._c_true
        for k in range(steps + warmup):
            ct.value = k * dt
            t0 = clock()
            do(inst, ct, cdt, ctrue, *refs)
            t1 = clock()
            if k >= warmup:
                ns.append(t1 - t0)
        out["doStep-only"] = _summary(ns)
    return out


def bench_build() -> float:

    with tempfile.TemporaryDirectory(prefix="hil-fmu-bench-") as tmp:
        _, seconds = build_fmu_report(force=True, output=Path(tmp) / "three_link_arm.fmu")
    return float(seconds)


def main(steps: int = 4000, build: bool = False) -> int:
    results = bench_steps(steps)
    print(f"per step (1 ms communication step = 10 RK4 steps of 0.1 ms), {steps} steps:")
    print(f"  {'variant':<15} {'median us':>10} {'p99 us':>10}")
    for name, (med, p99) in results.items():
        print(f"  {name:<15} {med:10.2f} {p99:10.2f}")
    if build:
        print(f"clean build (generate, cmake configure + compile, zip, validate): {bench_build():.2f} s")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--build", action="store_true")
    a = ap.parse_args()
    raise SystemExit(main(a.steps, a.build))
