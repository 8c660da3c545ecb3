"""Physical parameters of the three-link arm: one list, two presets.

`PARAMETERS` is the single source of truth for the FMU's parameters (the FMU build
generates its modelDescription.xml and C parameter table from it, range rules included),
for the `ArmParams` dataclass (generated from it) and for the controller's model
`plants.arm`. `TRUE` holds the FMU defaults ("the hardware");
`NOMINAL` is what the controller believes: uniform rods, point masses, no rotor
inertia, no friction, no cables.

Geometry (link j frame): the x axis runs from joint j to joint j+1 (or the tip for
j = 3); a COM offset (cx, cy) is measured in that frame. Angles are relative
joint angles q; the absolute angle of link j is theta_j = q_1 + ... + q_j.
The motor of joint 1 sits on the base; the motor of joint j+1 (its stator and
rotor mass, a point mass) is carried at the distal end of link j; the rotor of
motor j turns with link j and adds J_rotor_j to it. The end-effector mass sits at
the tip of link 3. Joint torque:
    tau_joint = tau_motor - b q' - tau_c tanh(q' / v_c) - k (q - q_rest) - d q'.
"""
from __future__ import annotations

from dataclasses import dataclass, make_dataclass, replace
import math

import numpy as np

from plants.errors import UserError
from plants.fields import SettingError


BOUNDS = ("any", "positive", "nonneg")  # every value must also be finite


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    description: str
    bound: str  # one of BOUNDS: checked by ArmParams and, via arm_params.h, by the FMU

    def __post_init__(self) -> None:
        if self.bound not in BOUNDS:
            raise ValueError(f"parameter {self.name}: bound {self.bound!r} is not one of {BOUNDS}")


def _p(name: str, unit: str, bound: str, description: str) -> Param:
    return Param(name, unit, description, bound)


# Order matters: it is the FMU's value-reference order for parameters.
PARAMETERS: tuple[Param, ...] = (
    _p("l1", "m", "positive", "length of link 1 (joint 1 to joint 2)"),
    _p("l2", "m", "positive", "length of link 2 (joint 2 to joint 3)"),
    _p("l3", "m", "positive", "length of link 3 (joint 3 to the tip)"),
    _p("m1", "kg", "nonneg", "mass of link 1 (structure only)"),
    _p("m2", "kg", "nonneg", "mass of link 2 (structure only)"),
    _p("m3", "kg", "nonneg", "mass of link 3 (structure only)"),
    _p("c1x", "m", "any", "COM of link 1 along the link, from joint 1"),
    _p("c2x", "m", "any", "COM of link 2 along the link, from joint 2"),
    _p("c3x", "m", "any", "COM of link 3 along the link, from joint 3"),
    _p("c1y", "m", "any", "COM of link 1 across the link"),
    _p("c2y", "m", "any", "COM of link 2 across the link"),
    _p("c3y", "m", "any", "COM of link 3 across the link"),
    _p("I1", "kg.m2", "nonneg", "inertia of link 1 about its COM"),
    _p("I2", "kg.m2", "nonneg", "inertia of link 2 about its COM"),
    _p("I3", "kg.m2", "nonneg", "inertia of link 3 about its COM"),
    _p("m_motor2", "kg", "nonneg", "mass of motor 2, carried at the distal end of link 1"),
    _p("m_motor3", "kg", "nonneg", "mass of motor 3, carried at the distal end of link 2"),
    _p("m_ee", "kg", "nonneg", "end-effector mass at the tip of link 3"),
    _p("J_rotor1", "kg.m2", "nonneg", "rotor inertia of motor 1 (turns with link 1)"),
    _p("J_rotor2", "kg.m2", "nonneg", "rotor inertia of motor 2 (turns with link 2)"),
    _p("J_rotor3", "kg.m2", "nonneg", "rotor inertia of motor 3 (turns with link 3)"),
    _p("b1", "N.m.s/rad", "nonneg", "viscous friction of joint 1"),
    _p("b2", "N.m.s/rad", "nonneg", "viscous friction of joint 2"),
    _p("b3", "N.m.s/rad", "nonneg", "viscous friction of joint 3"),
    _p("tau_c1", "N.m", "nonneg", "Coulomb friction of joint 1"),
    _p("tau_c2", "N.m", "nonneg", "Coulomb friction of joint 2"),
    _p("tau_c3", "N.m", "nonneg", "Coulomb friction of joint 3"),
    _p("v_c", "rad/s", "positive", "velocity scale of the tanh-smoothed Coulomb friction"),
    _p("k1", "N.m/rad", "nonneg", "cable stiffness across joint 1"),
    _p("k2", "N.m/rad", "nonneg", "cable stiffness across joint 2"),
    _p("k3", "N.m/rad", "nonneg", "cable stiffness across joint 3"),
    _p("d1", "N.m.s/rad", "nonneg", "cable damping across joint 1"),
    _p("d2", "N.m.s/rad", "nonneg", "cable damping across joint 2"),
    _p("d3", "N.m.s/rad", "nonneg", "cable damping across joint 3"),
    _p("q_rest1", "rad", "any", "joint 1 angle at which the cable is relaxed"),
    _p("q_rest2", "rad", "any", "joint 2 angle at which the cable is relaxed"),
    _p("q_rest3", "rad", "any", "joint 3 angle at which the cable is relaxed"),
)

PARAMETER_NAMES: tuple[str, ...] = tuple(p.name for p in PARAMETERS)

Q0 = (-math.pi / 4, 0.0, 0.0)
X0 = (*Q0, 0.0, 0.0, 0.0)  # the start state: at Q0, at rest
TORQUE_LIMIT = 0.2  # N m, per joint (Maxon EC 45 flat on the arm)


class _ArmParamsBase:
    """Methods of ArmParams; its fields are generated from PARAMETERS below."""

    def __post_init__(self) -> None:
        # Finite first, then each bound in turn: the same order as arm_check_params in model.c.
        for name in PARAMETER_NAMES:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"arm parameter {name}: expected a finite number, got {v!r}")
        for name in _POSITIVE:
            if getattr(self, name) <= 0:
                raise ValueError(f"arm parameter {name}: expected > 0, got {getattr(self, name)}")
        for name in _NONNEG:
            if getattr(self, name) < 0:
                raise ValueError(f"arm parameter {name}: expected >= 0, got {getattr(self, name)}")

    def as_dict(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in PARAMETER_NAMES}

    def with_values(self, **values: float) -> "ArmParams":
        """A copy with some values changed; unknown names are an error."""
        unknown = sorted(set(values) - set(PARAMETER_NAMES))
        if unknown:
            raise ValueError(f"unknown arm parameter {unknown[0]!r}; expected one of: "
                             + ", ".join(PARAMETER_NAMES))
        return replace(self, **{k: float(v) for k, v in values.items()})

    def without_friction_and_cables(self) -> "ArmParams":
        return self.with_values(b1=0, b2=0, b3=0, tau_c1=0, tau_c2=0, tau_c3=0,
                                k1=0, k2=0, k3=0, d1=0, d2=0, d3=0)

    # Lumped constants of the equations of motion (see plants.arm and model.c).
    def lumped(self) -> dict[str, np.ndarray]:
        """Per-body constants of the kinetic energy in absolute angles.

        For body j (link j with everything rigidly attached and turning with it):
          mu[j]   total translating mass of body j,
          s[j]    first moment of mass of body j about joint j, in its frame (2-vector),
          Ij[j]   inertia of body j about joint j, rotor inertia included.
        """
        L = np.array([self.l1, self.l2, self.l3])
        m = np.array([self.m1, self.m2, self.m3])
        cx = np.array([self.c1x, self.c2x, self.c3x])
        cy = np.array([self.c1y, self.c2y, self.c3y])
        Ic = np.array([self.I1, self.I2, self.I3])
        tip = np.array([self.m_motor2, self.m_motor3, self.m_ee])  # point mass at each link's tip
        rotor = np.array([self.J_rotor1, self.J_rotor2, self.J_rotor3])
        mu = m + tip
        s = np.stack([m * cx + tip * L, m * cy], axis=1)
        Ij = Ic + m * (cx**2 + cy**2) + tip * L**2 + rotor
        return {"L": L, "mu": mu, "s": s, "Ij": Ij}


_POSITIVE = tuple(p.name for p in PARAMETERS if p.bound == "positive")
_NONNEG = tuple(p.name for p in PARAMETERS if p.bound == "nonneg")

# One float field per entry of PARAMETERS, keyword-only, frozen. Generated, so static type
# checkers and IDEs do not see the field names (they treat attribute access as dynamic).
ArmParams = make_dataclass(
    "ArmParams", [(p.name, float) for p in PARAMETERS], bases=(_ArmParamsBase,),
    namespace={"__doc__": "Values for every entry of PARAMETERS (SI units).", "__module__": __name__},
    frozen=True, kw_only=True)


def check_arm_overrides(name: str, values: dict) -> dict[str, float]:
    """A table of NAME = number overrides as floats; `SettingError` naming `name` otherwise."""

    out = {}
    for k, v in values.items():
        if k not in PARAMETER_NAMES:
            raise SettingError(name, f"unknown arm parameter {k!r}; expected one of "
                               + ", ".join(PARAMETER_NAMES))
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SettingError(f"{name}.{k}", f"expected a number, got {v!r}")
        try:
            finite = math.isfinite(v)
        except OverflowError:       # an integer beyond any float (TOML has no size limit)
            finite = False
        if not finite:
            shown = repr(v) if len(repr(v)) <= 40 else repr(v)[:37] + "..."
            raise SettingError(f"{name}.{k}", f"expected a finite number, got {shown}")
        out[k] = float(v)
    return out


def parse_overrides(items: list[str] | None) -> dict[str, float]:
    """`--param NAME=VALUE` options as {name: value}; a clear one-line error otherwise."""

    out: dict[str, float] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise UserError(f"--param {item!r}: expected NAME=VALUE")
        if name not in PARAMETER_NAMES:
            raise UserError(f"--param {name}: unknown arm parameter; expected one of " + ", ".join(PARAMETER_NAMES))
        try:
            out[name] = float(value)
        except ValueError:
            raise UserError(f"--param {name}: expected a number, got {value!r}") from None
        if not math.isfinite(out[name]):
            raise UserError(f"--param {name}: expected a finite number, got {value!r}")
    return out


def _rod(m: float, length: float) -> float:
    return m * length**2 / 12.0


# What the controller believes (Fig. 2 of the paper, idealised).
NOMINAL = ArmParams(
    l1=0.2, l2=0.2, l3=0.15,
    m1=0.21, m2=0.21, m3=0.21,
    c1x=0.1, c2x=0.1, c3x=0.075,
    c1y=0.0, c2y=0.0, c3y=0.0,
    I1=_rod(0.21, 0.2), I2=_rod(0.21, 0.2), I3=_rod(0.21, 0.15),
    m_motor2=0.14, m_motor3=0.14, m_ee=0.1,
    J_rotor1=0.0, J_rotor2=0.0, J_rotor3=0.0,
    b1=0.0, b2=0.0, b3=0.0,
    tau_c1=0.0, tau_c2=0.0, tau_c3=0.0, v_c=0.01,
    k1=0.0, k2=0.0, k3=0.0,
    d1=0.0, d2=0.0, d3=0.0,
    q_rest1=Q0[0], q_rest2=Q0[1], q_rest3=Q0[2],
)

# "The hardware": the FMU's defaults. Why each differs from NOMINAL:
# - links are aluminium tubes with a steel clamp at the proximal end: COM moved
#   towards the joint and slightly off the axis, inertia above a uniform rod's;
# - motor housings are heavier than the datasheet figure once cables and connectors
#   are counted; the end effector carries a marker;
# - Maxon EC 45 flat rotors: about 1.8e-5 kg m^2 each (181 g cm^2);
# - bearing and brush-free motor friction: viscous plus Coulomb, a few per cent of
#   the 0.2 N m torque limit;
# - motor cables bridge each joint: a weak spring-damper relaxed at the home pose.
TRUE = ArmParams(
    l1=0.2, l2=0.2, l3=0.15,
    m1=0.23, m2=0.22, m3=0.19,
    c1x=0.085, c2x=0.088, c3x=0.085,
    c1y=0.004, c2y=-0.003, c3y=0.006,
    I1=1.35 * _rod(0.23, 0.2), I2=1.3 * _rod(0.22, 0.2), I3=1.4 * _rod(0.19, 0.15),
    m_motor2=0.155, m_motor3=0.15, m_ee=0.115,
    J_rotor1=1.81e-5, J_rotor2=1.81e-5, J_rotor3=1.81e-5,
    b1=4e-3, b2=3e-3, b3=2e-3,
    tau_c1=8e-3, tau_c2=6e-3, tau_c3=4e-3, v_c=0.02,
    k1=6e-3, k2=4e-3, k3=3e-3,
    d1=1.5e-3, d2=1e-3, d3=1e-3,
    q_rest1=Q0[0], q_rest2=Q0[1], q_rest3=Q0[2],
)

PRESETS = {"NOMINAL": NOMINAL, "TRUE": TRUE}
