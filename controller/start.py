"""HIL-OC's first trial, chosen to save trials: Algorithm 2 takes any feasible u^0 and
runs its first sweep along the measured response to it, so the first trial may be run
by any policy whose applied controls stay in the box; its measured (X, U) is the
reference (u^0 is the U applied: replayed open loop it gives the same X on a
deterministic plant).

- `Excited`: a policy plus an excitation e_j added to its control, inside the box. With a
  learner, the first trial then holds what identifies the model: on the Section V cLQR one
  trial of N = 50 steps has N rows for the n + m = 40 unknowns of each row of [Ad Bd]
  once the controls are not a function of the states (at u = 0 the controls carry
  nothing and Bd stays the prior).
- `excitation`: a deterministic random sequence (+-amplitude x the box's half-width per
  control and step), and `add_inside_box`: base + e, or base - e where base + e leaves
  the box, so the excitation keeps its size wherever the base is inside the box.
- HILOC's `first` (a factory of trial 0's policy) runs such a policy; its setting `tau0`
  is the trust policy's first cap on the decrease the Riccati pass may expect, as a
  fraction of the reference's cost (0.25 by default). tau0 = 1 caps only a prediction that
  cannot be true: the cost is nonnegative, a step cannot remove more than all of it.

Pure computation: arrays in, arrays out; the harness wires the policies.
"""
from __future__ import annotations

import numpy as np


def excitation(problem, amplitude: float, seed: int = 0) -> np.ndarray:
    """(N, m): +-amplitude x the box's half-width, signs from `seed` (a full-rank, white
    sequence: every control excited at every step)."""
    if not 0.0 <= amplitude <= 1.0:
        raise ValueError(f"excitation amplitude: expected a fraction of the box in [0, 1], got {amplitude}")
    half = 0.5 * (np.asarray(problem.hi, float) - np.asarray(problem.lo, float))
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=(problem.N, problem.m))
    return amplitude * half * signs


def add_inside_box(base: np.ndarray, e: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """base + e where inside [lo, hi], else base - e, then clipped (only a base outside
    the box, or |e| above half the box, reaches the clip)."""
    up = base + e
    out = np.where((up < lo) | (up > hi), base - e, up)
    return np.clip(out, lo, hi)


class Excited:
    """u_j = base(j, x_j) +- e_j inside the box (`add_inside_box`)."""

    updates = None      # not an update around a reference

    def __init__(self, base, problem, E: np.ndarray):
        E = np.asarray(E, float)
        if E.shape != (problem.N, problem.m):
            raise ValueError(f"excitation: expected shape ({problem.N}, {problem.m}), got {E.shape}")
        self.base, self.E = base, E
        self.lo, self.hi = np.asarray(problem.lo, float), np.asarray(problem.hi, float)
        self.N = problem.N

    @property
    def stop(self) -> bool:
        return bool(getattr(self.base, "stop", False))

    def __call__(self, j: int, x: np.ndarray) -> np.ndarray:
        return add_inside_box(np.asarray(self.base(j, x), float), self.E[j], self.lo, self.hi)
