"""The run configuration: one TOML file, every field validated; defaults = the paper's
Section VI task on the embedded default (virtual bus, bundled FMU, lockstep).

Each section is the settings dataclass of the thing it configures, so its fields, defaults
and checks live there, once:

    [task]     controller.problem.ArmTask         the reaching task (T, dt, Q, R, u_max, ...)
    [model]    controller.problem.ModelSettings   the controller's model (preset, overrides)
    [plant]    can_bridge.wire.settings.PlantSettings  the stand-in hardware (FMU, overrides, noise)
    [wire]     can_bridge.wire.settings.WireSettings   bus, timing, sensing, estimator, ...
    [method]   MethodSettings (below)             which method; HIL-OC's settings with the
                                                  arm's tuned defaults; RTI and Algorithm 1
    [homing]   controller.homing.HomingSettings   how a trial's start at x0 is reached
    [output]   OutputSettings (below)             where the log goes

Every error names the field and what was expected, in one line (plants.errors.UserError).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from pathlib import Path
import tomllib

from can_bridge.faults import parse_fault, parse_faults
from can_bridge.rig import RigSpec
from can_bridge.wire.settings import PlantSettings, WireSettings
from controller.hiloc import AlphaPolicy, HILOCSettings
from controller.homing import HomingSettings
from controller.problem import ArmTask, ModelSettings, model_problem
from harness import methods
from harness.outputs import name_problem
from plants.errors import UserError
from plants.fields import Settings, SettingError, choice, explain as explain_fields, number, redefault, table, text
from plants.params import parse_overrides
from plants.params_file import load_params_file


class ConfigError(UserError):
    pass


class Start(StrEnum):
    ZERO = "zero"      # HIL-OC's first trial at u = 0 (Algorithm 2)
    MODEL = "model"    # at the model's own optimum (Algorithm 1 on the model, FF's inputs)


@dataclass(frozen=True)
class MethodSettings(HILOCSettings):
    """[method]: the paper's Algorithm 2 with, for the arm (measured, see README
    "Reproducing the paper"), the QP Hessian's eigenvalues floored at 0.1 of the largest,
    the du^{i-1} coupling of (20) off, alpha held at 1/32 and a budget of 30 trials; the
    first two leave the fixed point unchanged."""

    name: str = text("hiloc")     # a name in harness.methods (built-in or an installed package's)
    options: dict = table()         # for a method from another package: reaches its build untouched
    # measured best on both benches (README "Reproducing the paper"): the trust-region step
    # with the Riccati sweep and model learning; `--set method.alpha_policy=paper` is the paper
    alpha_policy: AlphaPolicy = redefault(HILOCSettings, "alpha_policy", AlphaPolicy.TRUST)
    mu0: float = redefault(HILOCSettings, "mu0", 0.3)
    h_floor: float = redefault(HILOCSettings, "h_floor", 0.1)
    coupling: float = redefault(HILOCSettings, "coupling", 0.0)
    alpha0: float = redefault(HILOCSettings, "alpha0", 1.0 / 32)
    max_trials: int = redefault(HILOCSettings, "max_trials", 30)
    rti_every: int = number(20, positive=True, integer=True)   # steps between RTI-MPC's QP solves
    rti_horizon: int = number(0, nonneg=True, integer=True)   # steps; 0 = the rest of the task
    alg1_max_iter: int = number(300, positive=True, integer=True)   # Algorithm 1's iteration budget (FF, FB, RTI)
    start: Start = choice(Start.ZERO)   # HIL-OC's first trial: u = 0, or the model's optimum (Algorithm 1)

    def check(self) -> None:
        super().check()
        if self.name not in methods.names():
            raise SettingError("name", f"expected one of {', '.join(methods.names())}, got {self.name!r}")


@dataclass(frozen=True)
class OutputSettings(Settings):
    dir: str = text("logs")   # the folder of the logs (and of the Algorithm 1 cache, .cache)
    name: str = text("")      # the log's file stem ("": date-time-method)

    def check(self) -> None:
        if self.name and (why := name_problem(self.name)):
            raise SettingError("name", why)
        if "\0" in self.dir:
            raise SettingError("dir", f"expected a folder, got {self.dir!r}")


SECTIONS: dict[str, type[Settings]] = {"task": ArmTask, "model": ModelSettings, "plant": PlantSettings,
                                       "wire": WireSettings, "method": MethodSettings,
                                       "homing": HomingSettings, "output": OutputSettings}


@dataclass(frozen=True)
class Config:
    task: ArmTask = field(default_factory=ArmTask)
    model: ModelSettings = field(default_factory=ModelSettings)
    plant: PlantSettings = field(default_factory=PlantSettings)
    wire: WireSettings = field(default_factory=WireSettings)
    method: MethodSettings = field(default_factory=MethodSettings)
    homing: HomingSettings = field(default_factory=HomingSettings)
    output: OutputSettings = field(default_factory=OutputSettings)
    faults: tuple = ()     # [[faults]]: can_bridge.faults.FaultSpec, injected by the rig

    def as_dict(self) -> dict:
        """The sections (the faults are `faults`, a list: see to_toml)."""
        return {f.name: getattr(self, f.name).as_dict() for f in fields(self) if f.name in SECTIONS}

    def to_toml(self, explain: bool = False) -> str:
        """The configuration as TOML; `explain`: each field with a comment saying its rule,
        its default and what it means (from the settings' own declarations: plants.fields)."""
        lines = []
        for sec, body in self.as_dict().items():
            lines.append(f"[{sec}]")
            if not explain:
                lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
            else:
                defaults = Config().as_dict()[sec]
                for (k, rule, note) in explain_fields(SECTIONS[sec]):
                    line = f"{k} = {_toml_value(body[k])}"
                    d = "" if defaults[k] == body[k] else f", default {_toml_value(defaults[k])}"
                    lines.append(f"{line:<34} # {rule}{d}" + (f": {note}" if note else ""))
            lines.append("")
        for f in self.faults:
            lines.append("[[faults]]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in f.as_dict().items()]
            lines.append("")
        return "\n".join(lines)

    def self_contained(self) -> "Config":
        """This configuration with what it reads from other files inside it: a learned model's
        file ([model] params_file) as [model] params (its values, then the explicit ones: the
        same model). What a log stores, so resume and replay never re-read a file that may have
        changed since."""
        m = self.model
        if not m.params_file:
            return self
        learned = load_params_file(m.params_file)      # checked when m was built
        return replace(self, model=replace(m, params={**learned, **m.params}, params_file=""))

    def with_overrides(self, **sections) -> "Config":
        """A copy with some fields changed (validated): with_overrides(wire={"bus": "..."})."""
        for k, v in sections.items():
            if k not in SECTIONS:
                raise ConfigError(f"config: unknown section [{k}]; expected one of " + ", ".join(SECTIONS))
            if not isinstance(v, dict):
                raise ConfigError(f"config [{k}]: expected a table, got {v!r}")
        # only the changed sections are built again (a campaign makes 10^4 of these), then
        # the rules across sections; the faults were parsed once and stay FaultSpecs
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name in SECTIONS}
        for sec, v in sections.items():
            known = SECTIONS[sec].field_names()
            for key in v:
                if key not in known:
                    raise ConfigError(f"config {sec}.{key}: unknown field; expected one of "
                                      + ", ".join(sorted(known)))
            out[sec] = _section(sec, {**out[sec].as_dict(), **v})
        _check_across(out)
        return Config(**out, faults=self.faults)

    def with_faults(self, *specs) -> "Config":
        """A copy with more faults (tables or compact --fault texts), checked."""
        extra = [parse_fault(s, len(self.faults) + i) for i, s in enumerate(specs)]
        return replace(self, faults=self.faults + tuple(extra))

    def hiloc_settings(self) -> HILOCSettings:
        return HILOCSettings.of(self.method)

    def make_problem(self):
        return self.task.problem()

    def make_model(self):
        return self.model.model(self.task.dt)

    def rig_spec(self, truth: bool = True, first_trial: int = 0):
        """The rig of this configuration (can_bridge.rig), ground truth collected by default."""
        return RigSpec(wire=self.wire, plant=self.plant, period=self.task.dt,
                       x0=tuple(self.make_problem().x0), truth=truth, faults=self.faults,
                       first_trial=first_trial)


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


def _section(sec: str, body: dict):
    try:
        return SECTIONS[sec](**body)
    except SettingError as exc:
        raise ConfigError(f"config {sec}.{exc.name}: {exc.detail}") from None


def _check_across(out: dict) -> None:
    """The rules that need more than one section: a model the sweep can use at task.dt, and
    a start error every trial's start check can accept."""
    why = model_problem(out["model"].arm_params(), out["task"].dt, out["model"].substeps)
    if why:
        src = out["model"].params_file or "model.params"
        raise ConfigError(f"config model ({src}): the model cannot be used: {why}")
    plant, homing = out["plant"], out["homing"]
    # a true angle e counts off reads up to e + 1/2 counts off (the encoder rounds)
    if plant.start_error + 0.5 > homing.tolerance_counts:
        raise ConfigError(f"config plant.start_error: expected at most homing.tolerance_counts - 0.5 = "
                          f"{homing.tolerance_counts - 0.5:g} counts (every start would be refused), "
                          f"got {plant.start_error:g}")
    if plant.start_velocity > homing.velocity_tolerance:
        raise ConfigError(f"config plant.start_velocity: expected at most homing.velocity_tolerance = "
                          f"{homing.velocity_tolerance:g} rad/s, got {plant.start_velocity:g}")


def from_dict(d: dict) -> Config:
    if not isinstance(d, dict):
        raise ConfigError("config: expected a table at the top level")
    out = {}
    for sec, body in d.items():
        if sec == "faults":      # [[faults]]: an array of tables, checked by can_bridge.faults
            continue
        if sec not in SECTIONS:
            raise ConfigError(f"config: unknown section [{sec}]; expected one of " + ", ".join(SECTIONS))
        if not isinstance(body, dict):
            raise ConfigError(f"config [{sec}]: expected a table, got {body!r}")
        known = SECTIONS[sec].field_names()
        for key in body:
            if key not in known:
                raise ConfigError(f"config {sec}.{key}: unknown field; expected one of "
                                  + ", ".join(sorted(known)))
    for sec in SECTIONS:
        out[sec] = _section(sec, d.get(sec, {}))
    _check_across(out)
    try:
        faults = parse_faults(d.get("faults"), "config faults")
    except UserError as exc:
        raise ConfigError(str(exc)) from None
    return Config(**out, faults=faults)


def read_toml(path: str | Path, what: str, where: str, error: type = UserError) -> dict:
    """A TOML file's tables; a one-line `error` if it is missing, not text or not TOML
    ("{what} not found: PATH", "{where} PATH: not valid TOML (...)")."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{what} not found: {p}")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where} {p}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise error(f"{where} {p}: not a text file") from None
    except RecursionError:
        raise error(f"{where} {p}: not valid TOML (nested too deep)") from None


def load(path: str | Path | None) -> Config:
    """The configuration in `path` (None: the defaults)."""
    if path is None:
        return Config()
    data = read_toml(path, "config file", "config file", ConfigError)
    return from_dict(data)


# ---- the command line's view of the configuration -------------------------------------------

def parse_sets(items: list[str] | None) -> dict:
    """--set SECTION.KEY=VALUE (VALUE in TOML syntax; bare words are strings)."""
    out: dict = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name:
            raise UserError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. task.T=1.0")
        try:
            parsed = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value
        out.setdefault(section, {})[name] = parsed
    return out


# flag -> (section, field) of the shortcuts `hil run` offers beside --set
QUICK_FLAGS = {"method": ("method", "name"), "bus": ("wire", "bus"), "timing": ("wire", "timing"),
               "sensing": ("wire", "sensing"), "trials": ("method", "max_trials"),
               "out": ("output", "dir"), "name": ("output", "name")}


def load_config(args) -> Config:
    """The configuration of a command: --config FILE, then --set, then the shortcut flags."""
    cfg = load(getattr(args, "config", None))
    sets = parse_sets(getattr(args, "set", None))
    quick: dict = {}
    for flag, (sec, key) in QUICK_FLAGS.items():
        v = getattr(args, flag, None)
        if v is not None:
            quick.setdefault(sec, {})[key] = v
    if getattr(args, "no_plant", False):
        quick.setdefault("wire", {})["start_plant"] = False
    params = parse_overrides(getattr(args, "param", None))
    if params:
        quick.setdefault("plant", {})["params"] = {**cfg.plant.params, **params}
    for sec, body in quick.items():
        sets.setdefault(sec, {}).update(body)
    cfg = cfg.with_overrides(**sets) if sets else cfg
    return cfg.with_faults(*getattr(args, "fault", None) or ())


__all__ = ["Config", "ConfigError", "MethodSettings", "OutputSettings", "SECTIONS", "from_dict",
           "load", "load_config", "parse_sets"]
