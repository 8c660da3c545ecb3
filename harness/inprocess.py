"""Run any controller on a plant in-process, without the CAN wire.

Plants: the exact LTI system (zero-order hold, exact) or the arm FMU through FMPy.
A method is a `controller.method.Method`; a policy is `u_j = policy(j, x_j)`. The runner clamps every control to the box once more, as the
wire does.
"""
from __future__ import annotations

import numpy as np


class LTIPlant:
    """x_{k+1} = Ad x_k + Bd u_k, exactly (the Section V plant)."""

    def __init__(self, system, dt: float, x0: np.ndarray):
        self.Ad, self.Bd = system.discretize(dt)
        self.x0 = np.asarray(x0, float)
        self.x = self.x0.copy()

    def reset(self) -> np.ndarray:
        self.x = self.x0.copy()
        return self.x.copy()

    def step(self, u: np.ndarray) -> np.ndarray:
        self.x = self.Ad @ self.x + self.Bd @ u
        return self.x.copy()


def simulate_trial(plant, policy, problem) -> tuple[np.ndarray, np.ndarray]:
    """One trial: reset, then N steps of measure -> policy -> clamp -> apply."""
    N = problem.N
    X = np.empty((N + 1, problem.n))
    U = np.empty((N, problem.m))
    x = plant.reset()
    for j in range(N):
        X[j] = x
        u = np.clip(policy(j, x), problem.lo, problem.hi)
        U[j] = u
        x = plant.step(u)
    X[N] = x
    return X, U


def run_method(method, plant, problem, on_trial=None):
    """Trials until the method is done; returns the list of (X, U, outcome)."""
    trials = []
    while not method.done:
        policy = method.next_policy()
        X, U = simulate_trial(plant, policy, problem)
        outcome = method.finish_trial(X, U)
        trials.append((X, U, outcome))
        if on_trial:
            on_trial(outcome)
    return trials
