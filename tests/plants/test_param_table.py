"""The one parameter table (plants.params.PARAMETERS) against independent truth: its range
rules follow from the physics, and both ArmParams (Python) and the built FMU (C, through
its own fmi3 calls, bypassing ArmFMU's Python check) refuse and accept exactly by them.
"""
from __future__ import annotations

import dataclasses

import pytest
from fmpy.fmi1 import FMICallException

from fmus import build
from fmus.runtime import ArmFMU
from plants.params import PARAMETER_NAMES, PARAMETERS, TRUE, X0, ArmParams, Q0

BY_BOUND = {b: [p.name for p in PARAMETERS if p.bound == b] for b in ("positive", "nonneg", "any")}


def physical_bound(name: str, unit: str) -> str:
    """What the physics says, written out here independently of the table."""
    if name in ("l1", "l2", "l3", "v_c"):  # a link has a length; v_c divides q' in tanh(q' / v_c)
        return "positive"
    if name.startswith(("c1", "c2", "c3", "q_rest")):  # offsets and angles: any sign
        return "any"
    # masses, inertias, friction, cable stiffness and damping
    assert unit in ("kg", "kg.m2", "N.m.s/rad", "N.m", "N.m/rad"), name
    return "nonneg"


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("param_table")
    out = build.build_fmu(force=True, output=tmp / "three_link_arm.fmu", work_dir=tmp / "work")
    with ArmFMU(out) as a:
        yield a


def c_check(arm: ArmFMU, values: dict[str, float]) -> str | None:
    """None if the FMU accepts `values` through initialization, else its error message."""
    s = arm.slave
    s.reset()
    try:
        s.setFloat64([arm._vr[n] for n in values], list(values.values()))
        s.enterInitializationMode()
        s.exitInitializationMode()
    except FMICallException:
        return arm.log[-1][2]
    return None


def py_check(values: dict[str, float]) -> str | None:
    try:
        TRUE.with_values(**values)
    except ValueError as exc:
        return str(exc)
    return None


def test_table_bounds_follow_the_physics():
    assert {p.name: p.bound for p in PARAMETERS} == {p.name: physical_bound(p.name, p.unit) for p in PARAMETERS}
    assert all(BY_BOUND.values())


def test_dataclass_fields_are_the_table_in_order():
    assert tuple(f.name for f in dataclasses.fields(ArmParams)) == PARAMETER_NAMES
    assert PARAMETER_NAMES == tuple(p.name for p in PARAMETERS)
    assert ArmParams(**TRUE.as_dict()) == TRUE
    with pytest.raises(dataclasses.FrozenInstanceError):
        TRUE.l1 = 1.0  # type: ignore[misc]
    assert X0 == (*Q0, 0.0, 0.0, 0.0) and all(isinstance(v, float) for v in X0)


@pytest.mark.parametrize("name", BY_BOUND["positive"])
def test_positive_refuses_zero_and_negative(arm, name):
    for v in (0.0, -0.5):
        assert f"arm parameter {name}: expected > 0, got {v}" == py_check({name: v})
        msg = c_check(arm, {name: v})
        assert msg is not None and f"parameter {name} " in msg and "must be > 0" in msg
    assert py_check({name: 0.3}) is None and c_check(arm, {name: 0.3}) is None


@pytest.mark.parametrize("name", BY_BOUND["nonneg"])
def test_nonneg_refuses_negative_accepts_zero(arm, name):
    assert f"arm parameter {name}: expected >= 0, got -0.001" == py_check({name: -1e-3})
    msg = c_check(arm, {name: -1e-3})
    assert msg is not None and f"parameter {name} " in msg and "must be >= 0" in msg
    assert py_check({name: 0.0}) is None and c_check(arm, {name: 0.0}) is None


@pytest.mark.parametrize("name", BY_BOUND["any"])
def test_any_accepts_negative(arm, name):
    assert py_check({name: -0.01}) is None and c_check(arm, {name: -0.01}) is None


@pytest.mark.parametrize("name", PARAMETER_NAMES)
def test_every_parameter_must_be_finite(arm, name):
    assert "expected a finite number" in py_check({name: float("inf")})
    msg = c_check(arm, {name: float("inf")})  # refused already by fmi3SetFloat64
    assert msg is not None and name in msg and "not a finite number" in msg


def test_python_and_c_name_the_same_first_bad_parameter(arm):
    # positive before non-negative, then table order
    for values, first in (({"m1": -1.0, "v_c": 0.0}, "v_c"), ({"d3": -1.0, "l2": 0.0}, "l2"),
                          ({"d3": -1.0, "k1": -1.0}, "k1")):
        assert py_check(values).startswith(f"arm parameter {first}:")
        assert f"parameter {first} " in c_check(arm, values)
