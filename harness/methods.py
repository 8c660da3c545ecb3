"""The methods a session can run: one registry, one entry per method (its name, its label in
reports, how to build it, whether it needs Algorithm 1 on the model first).

A method from another package registers through the entry-point group `hil_oc.methods`, as
python-can's interfaces do: in that package's pyproject.toml

    [project.entry-points."hil_oc.methods"]
    mine = "my_package.hil:METHOD"      # a MethodEntry, or a callable returning one

and `hil run --method mine` (or `[method] name = "mine"`) runs it; `[method] options = {...}`
reaches its build function untouched. A build function gets (config, problem, model,
cache_dir) and returns a controller.method.Method.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from controller.baselines import FB, FF, RTIMPC, Alg1Result, algorithm1
from controller.hiloc import HILOC
from controller.replan import model_optimum
from controller.sweep import Linearization
from plants.errors import UserError

GROUP = "hil_oc.methods"


@dataclass(frozen=True)
class MethodEntry:
    name: str                      # [method] name, --method
    label: str                     # in tables and plots
    build: Callable                # (config, problem, model, cache_dir) -> Method
    uses_alg1: bool = False        # Algorithm 1 on the model first (cached; a campaign fills it once)
    doc: str = ""
    one_trial: bool = False        # runs one trial whatever the budget (it does not learn)


PROGRESS_S = 5.0


def _every(seconds: float, budget: int):
    """Algorithm 1's per-iteration callback: a line on stderr every `seconds` (it takes
    half a minute at T = 1 s, minutes at 4 s: never silence that long)."""
    t0 = last = time.monotonic()

    def on_iter(it, cost, step):
        nonlocal last
        now = time.monotonic()
        if now - last >= seconds:
            last = now
            print(f"Algorithm 1: iteration {it} of at most {budget}, cost {cost:.6g}, step {step:.3g}, "
                  f"{now - t0:.0f} s", file=sys.stderr, flush=True)
    return on_iter


def alg1_cached(config, problem, model, cache_dir: Path):
    """Algorithm 1 on the model (minutes on the arm): computed once per model and task."""
    key = hashlib.sha256(json.dumps({"task": config.as_dict()["task"], "model": config.as_dict()["model"],
                                     "hessian": config.method.hessian,
                                     "iters": config.method.alg1_max_iter,
                                     "alg1": "exact-1"},   # the solver's version: old caches differ
                         sort_keys=True).encode()).hexdigest()[:16]
    path = cache_dir / f"alg1-{key}.npz"
    if path.is_file():
        z = np.load(path)
        U, X = z["U"], z["X"]
        sweep = Linearization(problem, model, X, U, config.method.hessian).decoupled(np.zeros_like(U))
        return Alg1Result(U, X, float(z["cost"]), int(z["iterations"]), str(z["status"]), sweep)
    sol = algorithm1(problem, model, hessian=config.method.hessian, max_iter=config.method.alg1_max_iter,
                     on_iter=_every(PROGRESS_S, config.method.alg1_max_iter))
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")   # never a half-written cache
    np.savez(tmp, U=sol.U, X=sol.X, cost=sol.cost, iterations=sol.iterations, status=sol.status)
    os.replace(tmp, path)
    return sol


# ---- the built-in methods (the paper's Algorithm 2 and its baselines)

def _hiloc(config, problem, model, cache_dir):
    U0 = alg1_cached(config, problem, model, cache_dir).U if config.method.start == "model" else None
    return HILOC(problem, model, U0, settings=config.hiloc_settings(), planner=model_optimum)


def _ff(config, problem, model, cache_dir):
    return FF(problem, alg1_cached(config, problem, model, cache_dir))


def _fb(config, problem, model, cache_dir):
    return FB(problem, alg1_cached(config, problem, model, cache_dir))


def _rti(config, problem, model, cache_dir):
    sol = alg1_cached(config, problem, model, cache_dir)
    return RTIMPC(problem, model, sol.U, every=config.method.rti_every,
                  horizon=config.method.rti_horizon)


BUILTIN = (
    MethodEntry("hiloc", "HIL-OC", _hiloc, doc="Algorithm 2: sweep between trials, one QP per step"),
    MethodEntry("ff", "FF", _ff, True, "Algorithm 1's inputs, open loop", one_trial=True),
    MethodEntry("fb", "FB", _fb, True, "Algorithm 1's inputs with its locally optimal feedback", one_trial=True),
    MethodEntry("rti", "RTI", _rti, True, "real-time-iteration MPC from Algorithm 1's inputs", one_trial=True),
)

_registry: Optional[dict[str, MethodEntry]] = None


def registry() -> dict[str, MethodEntry]:
    """Every method by name: the built-ins, then those of installed packages."""
    global _registry
    if _registry is None:
        reg = {m.name: m for m in BUILTIN}
        for ep in entry_points(group=GROUP):
            try:
                obj = ep.load()
                entry = obj() if callable(obj) and not isinstance(obj, MethodEntry) else obj
            except Exception as exc:   # noqa: BLE001 - someone else's package: name it, go on
                raise UserError(f"method {ep.name!r} ({ep.value}, entry point {GROUP}): cannot be "
                                f"loaded: {type(exc).__name__}: {exc}") from None
            if not isinstance(entry, MethodEntry) or entry.name != ep.name:
                raise UserError(f"method {ep.name!r} ({ep.value}, entry point {GROUP}): expected a "
                                f"harness.methods.MethodEntry named {ep.name!r}")
            if ep.name in reg:
                raise UserError(f"method {ep.name!r} ({ep.value}): the name is taken")
            reg[ep.name] = entry
        _registry = reg
    return _registry


def names() -> tuple[str, ...]:
    return tuple(registry())


def entry(name: str) -> MethodEntry:
    reg = registry()
    if name not in reg:
        raise UserError(f"method {name!r}: expected one of {', '.join(reg)}")
    return reg[name]


def label(name: str) -> str:
    reg = registry()
    return reg[name].label if name in reg else name


def needs_alg1(config) -> bool:
    """Whether config's method runs Algorithm 1 on the model first (FF, FB, RTI; HIL-OC
    started at the model's optimum)."""
    return entry(config.method.name).uses_alg1 or (config.method.name == "hiloc" and config.method.start == "model")


def build_method(config, problem, model, cache_dir: Path):
    """The Method of config's [method] name."""
    return entry(config.method.name).build(config, problem, model, cache_dir)
