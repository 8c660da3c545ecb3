"""The run configuration: one TOML file, every field validated; defaults = the paper's
Section VI task on the embedded default (virtual bus, bundled FMU, lockstep).

    [task]     T, dt, Q, R, u_max, lift, gauss_newton
    [model]    preset (NOMINAL | TRUE), params (overrides), substeps
    [plant]    fmu (path; "" = bundled), params (overrides of the FMU's defaults),
               encoder_noise (rad, std, added before quantisation), seed
    [wire]     bus, timing (lockstep | realtime), setpoint_timing (ideal: applied right
               after the SYNC they answer | delayed: one cycle later, as CST drives),
               sensing (encoders | ideal), estimator (alpha-beta | lowpass | diff),
               bandwidth (Hz), start_plant, measure_timeout
    [method]   name (hiloc | ff | fb | rti), hessian, h_floor, coupling, alpha0,
               alpha_next, alpha_max, alpha_grow, alpha_patience, alpha_min, eps_I, eps_u,
               max_trials, reset_coupling, rti_every, alg1_max_iter
    [output]   dir, name

Every error names the field and what was expected, in one line (plants.errors.UserError).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, asdict, replace
import math
from pathlib import Path
import tomllib
from typing import Any

from plants.errors import UserError
from plants.params import PARAMETER_NAMES, PRESETS, TORQUE_LIMIT

METHODS = ("hiloc", "ff", "fb", "rti")


class ConfigError(UserError):
    pass


def _num(section: str, key: str, v: Any, *, positive=False, nonneg=False, lo=None, hi=None,
         integer=False) -> float:
    name = f"{section}.{key}"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"config {name}: expected a number, got {v!r}")
    if not math.isfinite(v):
        raise ConfigError(f"config {name}: expected a finite number, got {v!r}")
    if integer and int(v) != v:
        raise ConfigError(f"config {name}: expected an integer, got {v!r}")
    if positive and not v > 0:
        raise ConfigError(f"config {name}: expected a positive number, got {v!r}")
    if nonneg and v < 0:
        raise ConfigError(f"config {name}: expected a number >= 0, got {v!r}")
    if lo is not None and v < lo or hi is not None and v > hi:
        raise ConfigError(f"config {name}: expected a number in [{lo}, {hi}], got {v!r}")
    return int(v) if integer else float(v)


def _vec(section: str, key: str, v: Any, n: int, positive=False) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ConfigError(f"config {section}.{key}: expected a list of {n} numbers, got {v!r}")
    return tuple(_num(section, f"{key}[{i}]", x, positive=positive) for i, x in enumerate(v))


def _choice(section: str, key: str, v: Any, choices) -> str:
    if v not in choices:
        raise ConfigError(f"config {section}.{key}: expected one of {', '.join(choices)}, got {v!r}")
    return v


def _bool(section: str, key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"config {section}.{key}: expected true or false, got {v!r}")
    return v


def _str(section: str, key: str, v: Any) -> str:
    if not isinstance(v, str):
        raise ConfigError(f"config {section}.{key}: expected a string, got {v!r}")
    return v


def _params(section: str, v: Any) -> dict[str, float]:
    if not isinstance(v, dict):
        raise ConfigError(f"config {section}.params: expected a table of NAME = number, got {v!r}")
    out = {}
    for k, x in v.items():
        if k not in PARAMETER_NAMES:
            raise ConfigError(f"config {section}.params: unknown arm parameter {k!r}; expected one of "
                              + ", ".join(PARAMETER_NAMES))
        out[k] = _num(f"{section}.params", k, x)
    return out


@dataclass(frozen=True)
class Task:
    T: float = 4.0
    dt: float = 1e-3
    Q: tuple[float, float] = (500.0, 100.0)
    R: tuple[float, float, float] = (1.0, 1.0, 50.0)
    u_max: float = TORQUE_LIMIT
    lift: float = 0.2
    gauss_newton: bool = True


@dataclass(frozen=True)
class Model:
    preset: str = "NOMINAL"
    params: dict = field(default_factory=dict)
    substeps: int = 1


@dataclass(frozen=True)
class Plant:
    fmu: str = ""
    params: dict = field(default_factory=dict)
    encoder_noise: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class Wire:
    bus: str = "virtual"
    timing: str = "lockstep"
    setpoint_timing: str = "ideal"
    sensing: str = "encoders"
    estimator: str = "alpha-beta"
    bandwidth: float = 40.0
    start_plant: bool = True
    measure_timeout: float = 1.0


@dataclass(frozen=True)
class Method:
    """Defaults for the arm (measured, see README "Reproducing the paper"): the paper's
    Algorithm 2 with the QP Hessian's eigenvalues floored at 0.1 of the largest and the
    du^{i-1} coupling of (20) off; both leave the fixed point unchanged."""

    name: str = "hiloc"
    hessian: str = "ddp"
    h_floor: float = 0.1
    coupling: float = 0.0
    alpha0: float = 1.0 / 32
    alpha_next: float = 0.0
    alpha_max: float = 1.0
    alpha_grow: float = 1.0
    alpha_patience: int = 1
    alpha_min: float = 1.0 / 1024
    eps_I: float = 1e-9
    eps_u: float = 1e-6
    max_trials: int = 30
    reset_coupling: bool = True
    rti_every: int = 20
    alg1_max_iter: int = 300


@dataclass(frozen=True)
class Output:
    dir: str = "logs"
    name: str = ""


@dataclass(frozen=True)
class Config:
    task: Task = field(default_factory=Task)
    model: Model = field(default_factory=Model)
    plant: Plant = field(default_factory=Plant)
    wire: Wire = field(default_factory=Wire)
    method: Method = field(default_factory=Method)
    output: Output = field(default_factory=Output)

    def as_dict(self) -> dict:
        return asdict(self)

    def to_toml(self) -> str:
        lines = []
        for sec in fields(self):
            lines.append(f"[{sec.name}]")
            for k, v in asdict(getattr(self, sec.name)).items():
                lines.append(f"{k} = {_toml_value(v)}")
            lines.append("")
        return "\n".join(lines)

    def with_overrides(self, **sections) -> "Config":
        """A copy with some fields changed (validated): with_overrides(wire={"bus": "..."})."""
        d = self.as_dict()
        return from_dict({**d, **{k: {**d[k], **v} for k, v in sections.items()}})

    def hiloc_settings(self):
        """The HIL-OC settings of [method]."""
        from controller.hiloc import HILOCSettings
        m = self.method
        return HILOCSettings(hessian=m.hessian, h_floor=m.h_floor, coupling=m.coupling,
                             alpha0=m.alpha0, alpha_next=m.alpha_next, alpha_max=m.alpha_max,
                             alpha_grow=m.alpha_grow, alpha_patience=m.alpha_patience,
                             alpha_min=m.alpha_min, eps_I=m.eps_I, eps_u=m.eps_u,
                             max_trials=m.max_trials, reset_coupling=m.reset_coupling)

    def make_problem(self):
        """The arm reaching task of [task]."""
        import numpy as np
        from controller.problem import ArmReachProblem
        from plants.params import Q0
        t = self.task
        return ArmReachProblem(N=round(t.T / t.dt), dt=t.dt, x0=np.array([*Q0, 0.0, 0.0, 0.0]),
                               lo=np.full(3, -t.u_max), hi=np.full(3, t.u_max), Q=np.diag(t.Q),
                               R=np.diag(t.R), lift=t.lift, gauss_newton=t.gauss_newton)

    def make_model(self):
        """The controller's discrete model of [model]."""
        from controller.problem import ArmDiscreteModel
        from plants.arm import ArmModel
        params = PRESETS[self.model.preset].with_values(**self.model.params)
        return ArmDiscreteModel(ArmModel(params), self.task.dt, self.model.substeps)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return repr(v)


SECTIONS = {"task": Task, "model": Model, "plant": Plant, "wire": Wire, "method": Method, "output": Output}
_KNOWN = {name: {f.name for f in fields(cls)} for name, cls in SECTIONS.items()}


def from_dict(d: dict) -> Config:
    if not isinstance(d, dict):
        raise ConfigError("config: expected a table at the top level")
    for sec, body in d.items():
        if sec not in _KNOWN:
            raise ConfigError(f"config: unknown section [{sec}]; expected one of " + ", ".join(_KNOWN))
        if not isinstance(body, dict):
            raise ConfigError(f"config [{sec}]: expected a table, got {body!r}")
        for key in body:
            if key not in _KNOWN[sec]:
                raise ConfigError(f"config {sec}.{key}: unknown field; expected one of "
                                  + ", ".join(sorted(_KNOWN[sec])))
    t = {**asdict(Task()), **d.get("task", {})}
    task = Task(
        T=_num("task", "T", t["T"], positive=True),
        dt=_num("task", "dt", t["dt"], positive=True),
        Q=_vec("task", "Q", t["Q"], 2, positive=True),
        R=_vec("task", "R", t["R"], 3, positive=True),
        u_max=_num("task", "u_max", t["u_max"], positive=True),
        lift=_num("task", "lift", t["lift"]),
        gauss_newton=_bool("task", "gauss_newton", t["gauss_newton"]),
    )
    steps = task.T / task.dt
    if abs(steps - round(steps)) > 1e-9 * steps:
        raise ConfigError(f"config task.T: expected a multiple of task.dt = {task.dt} s, got {task.T} s")
    if task.u_max > TORQUE_LIMIT:
        raise ConfigError(f"config task.u_max: expected at most the drives' limit {TORQUE_LIMIT} N m, "
                          f"got {task.u_max}")
    mo = {**asdict(Model()), **d.get("model", {})}
    model = Model(preset=_choice("model", "preset", mo["preset"], tuple(PRESETS)),
                  params=_params("model", mo["params"]),
                  substeps=_num("model", "substeps", mo["substeps"], positive=True, integer=True))
    pl = {**asdict(Plant()), **d.get("plant", {})}
    fmu = _str("plant", "fmu", pl["fmu"])
    if fmu and not Path(fmu).is_file():
        raise ConfigError(f"config plant.fmu: expected the path of an .fmu file, {fmu!r} does not exist")
    plant = Plant(fmu=fmu, params=_params("plant", pl["params"]),
                  encoder_noise=_num("plant", "encoder_noise", pl["encoder_noise"], nonneg=True),
                  seed=_num("plant", "seed", pl["seed"], nonneg=True, integer=True))
    w = {**asdict(Wire()), **d.get("wire", {})}
    wire = Wire(bus=_str("wire", "bus", w["bus"]),
                timing=_choice("wire", "timing", w["timing"], ("lockstep", "realtime")),
                setpoint_timing=_choice("wire", "setpoint_timing", w["setpoint_timing"], ("ideal", "delayed")),
                sensing=_choice("wire", "sensing", w["sensing"], ("encoders", "ideal")),
                estimator=_choice("wire", "estimator", w["estimator"], ("alpha-beta", "lowpass", "diff")),
                bandwidth=_num("wire", "bandwidth", w["bandwidth"], positive=True),
                start_plant=_bool("wire", "start_plant", w["start_plant"]),
                measure_timeout=_num("wire", "measure_timeout", w["measure_timeout"], positive=True))
    if not wire.bus.strip():
        raise ConfigError("config wire.bus: expected a bus spec such as virtual or socketcan:vcan0, got ''")
    me = {**asdict(Method()), **d.get("method", {})}
    method = Method(
        name=_choice("method", "name", me["name"], METHODS),
        hessian=_choice("method", "hessian", me["hessian"], ("ddp", "literal")),
        h_floor=_num("method", "h_floor", me["h_floor"], lo=0.0, hi=1.0),
        coupling=_num("method", "coupling", me["coupling"], lo=0.0, hi=1.0),
        alpha0=_num("method", "alpha0", me["alpha0"], lo=1e-9, hi=1.0),
        alpha_next=_num("method", "alpha_next", me["alpha_next"], lo=0.0, hi=1.0),
        alpha_max=_num("method", "alpha_max", me["alpha_max"], lo=1e-9, hi=1.0),
        alpha_grow=_num("method", "alpha_grow", me["alpha_grow"], lo=1.0, hi=16.0),
        alpha_patience=_num("method", "alpha_patience", me["alpha_patience"], positive=True, integer=True),
        alpha_min=_num("method", "alpha_min", me["alpha_min"], positive=True),
        eps_I=_num("method", "eps_I", me["eps_I"], nonneg=True),
        eps_u=_num("method", "eps_u", me["eps_u"], nonneg=True),
        max_trials=_num("method", "max_trials", me["max_trials"], positive=True, integer=True),
        reset_coupling=_bool("method", "reset_coupling", me["reset_coupling"]),
        rti_every=_num("method", "rti_every", me["rti_every"], positive=True, integer=True),
        alg1_max_iter=_num("method", "alg1_max_iter", me["alg1_max_iter"], positive=True, integer=True),
    )
    if method.alpha0 > method.alpha_max:
        raise ConfigError(f"config method.alpha0: expected at most method.alpha_max = {method.alpha_max}, "
                          f"got {method.alpha0}")
    if method.alpha_min > method.alpha0:
        raise ConfigError(f"config method.alpha_min: expected at most method.alpha0 = {method.alpha0}, "
                          f"got {method.alpha_min}")
    o = {**asdict(Output()), **d.get("output", {})}
    output = Output(dir=_str("output", "dir", o["dir"]), name=_str("output", "name", o["name"]))
    return Config(task, model, plant, wire, method, output)


def load(path: str | Path | None) -> Config:
    """The configuration in `path` (None: the defaults)."""
    if path is None:
        return Config()
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {p}: not a text file") from None
    return from_dict(data)
