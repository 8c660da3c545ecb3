"""The plant FMU against independent truths: docs/physics.md integrated by SciPy, kinetic
energy and end-effector position from first principles, energy conservation and
dissipation; plus reset, snapshots, the model description against plants/params.py, and
bad input. Build mechanics are in test_fmu_build.py.
"""
from __future__ import annotations

import math
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fmus.build import ensure_fmu
from fmus.runtime import INPUTS, OUTPUTS, START, ArmFMU
from plants.errors import UserError
from plants.params import NOMINAL, PARAMETERS, Q0, TRUE

DT = 1e-3
X_HOME = np.array([*Q0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="session")
def fmu_path():
    return ensure_fmu()


@pytest.fixture
def arm(fmu_path):
    with ArmFMU(fmu_path, step=DT) as a:
        yield a


def smooth_torque(n: int, seed: int, amp: float = 0.19) -> np.ndarray:
    """n x 3 zero-order-hold samples of a sum of sines with random phases, |tau| < amp."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    freqs = np.array([0.7, 1.9, 3.3, 5.1])
    out = np.zeros((n, 3))
    for j in range(3):
        phases = rng.uniform(0, 2 * np.pi, freqs.size)
        weights = rng.uniform(0.3, 1.0, freqs.size)
        out[:, j] = (weights[None, :] * np.sin(2 * np.pi * freqs * t[:, None] + phases)).sum(1)
        out[:, j] *= amp / weights.sum()
    assert np.abs(out).max() < 0.2
    return out


def run(arm: ArmFMU, torques: np.ndarray) -> np.ndarray:
    return np.array([arm.step(u) for u in torques])


# ---- independent truth ------------------------------------------------------------------

def reference_rhs(p: dict):
    """docs/physics.md written out with matrices (S, D, dD), separately from model.c and plants.arm."""
    L = np.array([p["l1"], p["l2"], p["l3"]])
    m = np.array([p["m1"], p["m2"], p["m3"]])
    cx = np.array([p["c1x"], p["c2x"], p["c3x"]])
    cy = np.array([p["c1y"], p["c2y"], p["c3y"]])
    Ic = np.array([p["I1"], p["I2"], p["I3"]])
    tip = np.array([p["m_motor2"], p["m_motor3"], p["m_ee"]])
    rot = np.array([p["J_rotor1"], p["J_rotor2"], p["J_rotor3"]])
    b = np.array([p["b1"], p["b2"], p["b3"]])
    tc = np.array([p["tau_c1"], p["tau_c2"], p["tau_c3"]])
    k = np.array([p["k1"], p["k2"], p["k3"]])
    d = np.array([p["d1"], p["d2"], p["d3"]])
    qr = np.array([p["q_rest1"], p["q_rest2"], p["q_rest3"]])
    vc = p["v_c"]
    mu = m + tip
    sx, sy = m * cx + tip * L, m * cy
    Ij = Ic + m * (cx**2 + cy**2) + tip * L**2 + rot
    Mgt = np.array([mu[1] + mu[2], mu[2], 0.0])
    S = np.tril(np.ones((3, 3)))

    def f(t, x, u):
        q, qd = x[:3], x[3:]
        th, thd = S @ q, S @ qd
        D = np.diag(Ij + L**2 * Mgt)
        dD = np.zeros((3, 3))  # dD[a, b] = d D_ab / d theta_b
        for a in range(3):
            for bb in range(a + 1, 3):
                phi = th[bb] - th[a]
                g, h = L[a] * (sx[bb] + L[bb] * Mgt[bb]), L[a] * sy[bb]
                D[a, bb] = D[bb, a] = g * math.cos(phi) - h * math.sin(phi)
                dD[a, bb] = -g * math.sin(phi) - h * math.cos(phi)
                dD[bb, a] = g * math.sin(phi) + h * math.cos(phi)
        tau = u - b * qd - tc * np.tanh(qd / vc) - k * (q - qr) - d * qd
        thdd = np.linalg.solve(D, np.linalg.solve(S.T, tau) - dD @ thd**2)
        return np.concatenate([qd, np.linalg.solve(S, thdd)])

    return f


def reference_trajectory(p: dict, x0: np.ndarray, torques: np.ndarray) -> np.ndarray:
    f = reference_rhs(p)
    x, out = np.array(x0, float), []
    for u in torques:  # one solve per zero-order-hold interval: the torque is constant inside
        sol = solve_ivp(f, (0.0, DT), x, method="DOP853", rtol=1e-11, atol=1e-13, args=(u,))
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


def first_principles(p: dict, x: np.ndarray) -> tuple[float, float, float]:
    """Kinetic energy and end-effector position from each body's velocity (no D matrix)."""
    th, thd = np.cumsum(x[:3]), np.cumsum(x[3:])
    tip = (p["m_motor2"], p["m_motor3"], p["m_ee"])
    P, V, T = np.zeros(2), np.zeros(2), 0.0
    for j in range(3):
        e = np.array([math.cos(th[j]), math.sin(th[j])])
        n = np.array([-math.sin(th[j]), math.cos(th[j])])
        cx, cy = p[f"c{j + 1}x"], p[f"c{j + 1}y"]
        v_com = V + thd[j] * (cx * n - cy * e)
        T += 0.5 * p[f"m{j + 1}"] * v_com @ v_com
        T += 0.5 * (p[f"I{j + 1}"] + p[f"J_rotor{j + 1}"]) * thd[j] ** 2
        P = P + p[f"l{j + 1}"] * e
        V = V + p[f"l{j + 1}"] * thd[j] * n
        T += 0.5 * tip[j] * V @ V
    return T, P[0], P[1]


def assert_one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert msg and "\n" not in msg, msg
    return msg


# ---- model description against plants/params.py --------------------------------------------

def test_model_description_is_params_py(fmu_path):
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    by_name = {v.name: v for v in md.modelVariables}
    units = {u.name for u in md.unitDefinitions}
    defaults = TRUE.as_dict()
    assert float(md.coSimulation.fixedInternalStepSize) == 1e-4
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate  # FMPy spelling
    for i, p in enumerate(PARAMETERS):
        v = by_name[p.name]
        assert (v.valueReference, v.causality, v.unit) == (100 + i, "parameter", p.unit)
        assert float(v.start) == defaults[p.name]  # exact: the FMU's default is TRUE
        assert v.unit in units
    for j, name in enumerate(INPUTS):
        assert (by_name[name].valueReference, by_name[name].causality, by_name[name].unit) == (1 + j, "input", "N.m")
    for j, name in enumerate(OUTPUTS):
        assert (by_name[name].valueReference, by_name[name].causality) == (10 + j, "output")
    for j, name in enumerate(START):
        assert by_name[name].valueReference == 200 + j
        assert float(by_name[name].start) == X_HOME[j]
    assert by_name["time"].valueReference == 0
    assert len(md.modelVariables) == 1 + 3 + 9 + len(PARAMETERS) + 6


def test_binary_defaults_are_params_py(arm):
    arm.slave.reset()  # raw FMI reset: no overrides re-applied
    got = arm.slave.getFloat64([100 + i for i in range(len(PARAMETERS))])
    assert got == [TRUE.as_dict()[p.name] for p in PARAMETERS]
    assert arm.slave.getFloat64([200 + j for j in range(6)]) == list(X_HOME)


def test_fmpy_simulate_runs_it_as_it_is(fmu_path):
    from fmpy import simulate_fmu

    res = simulate_fmu(str(fmu_path), stop_time=0.5, start_values={"tau1": 0.05})
    assert res["time"][-1] == pytest.approx(0.5)
    assert np.all(np.isfinite(res["q1"])) and res["q1"][-1] > Q0[0] + 0.05


# ---- physics ------------------------------------------------------------------------------

def test_matches_scipy_reference_without_friction_and_cables(fmu_path):
    p = TRUE.without_friction_and_cables()
    torques = smooth_torque(4000, seed=1)
    with ArmFMU(fmu_path, params=p, step=DT) as arm:
        x0 = arm.reset()
        fmu = run(arm, torques)
    ref = reference_trajectory(p.as_dict(), x0, torques)
    assert np.abs(fmu[:, 3:]).max() > 1.0  # the arm really moves
    assert np.abs(fmu[:, :3] - ref[:, :3]).max() < 1e-6


def test_matches_scipy_reference_with_friction_and_cables(fmu_path):
    torques = smooth_torque(1000, seed=2)
    with ArmFMU(fmu_path, step=DT) as arm:  # the defaults: TRUE, friction and cables on
        x0 = arm.reset(X_HOME + [0.1, -0.2, 0.3, 0.0, 0.5, -0.5])
        fmu = run(arm, torques)
    ref = reference_trajectory(TRUE.as_dict(), x0, torques)
    assert np.abs(fmu[:, :3] - ref[:, :3]).max() < 1e-6
    assert np.abs(fmu[:, 3:] - ref[:, 3:]).max() < 1e-5


def test_matches_controller_model_with_identical_parameters(fmu_path):
    from plants.arm import ArmModel

    # 4 s as the issue asks on the plant's own masses; NOMINAL for 1 s (plants.arm costs ~1 ms a step)
    for preset, seed, n in ((TRUE.without_friction_and_cables(), 3, 4000), (NOMINAL, 4, 1000)):
        torques = smooth_torque(n, seed=seed)
        with ArmFMU(fmu_path, params=preset, step=DT) as arm:
            x = arm.reset()
            fmu = run(arm, torques)
        model, ref = ArmModel(preset), []
        for u in torques:
            x = model.step(x, u, DT, 10)
            ref.append(x)
        assert np.abs(fmu[:, :3] - np.array(ref)[:, :3]).max() < 1e-6


def test_outputs_are_first_principles_energy_and_position(fmu_path):
    rng = np.random.default_rng(5)
    p = TRUE.as_dict()
    with ArmFMU(fmu_path, step=DT) as arm:
        for _ in range(20):
            x = np.concatenate([rng.uniform(-np.pi, np.pi, 3), rng.uniform(-3, 3, 3)])
            arm.reset(x)
            y = arm.outputs()
            T, xe, ye = first_principles(p, x)
            np.testing.assert_array_equal(y[:6], x)
            assert y[8] == pytest.approx(T, rel=1e-12)
            assert (y[6], y[7]) == (pytest.approx(xe, abs=1e-14), pytest.approx(ye, abs=1e-14))


def test_energy_conserved_without_friction_and_cables(fmu_path):
    with ArmFMU(fmu_path, params=TRUE.without_friction_and_cables(), step=DT) as arm:
        arm.reset(X_HOME + [0.2, -0.4, 0.1, 1.5, -2.0, 3.0])
        e0 = arm.outputs()[8]
        energies = []
        for _ in range(4000):
            arm.step((0.0, 0.0, 0.0))
            energies.append(arm.outputs()[8])
    assert e0 > 0.01
    assert np.abs(np.array(energies) / e0 - 1).max() < 1e-8


def test_energy_never_increases_with_friction(fmu_path):
    no_springs = TRUE.with_values(k1=0, k2=0, k3=0)  # friction and cable damping stay on
    with ArmFMU(fmu_path, params=no_springs, step=DT) as arm:
        arm.reset(X_HOME + [0.0, 0.0, 0.0, 1.5, -2.0, 3.0])
        energies = [arm.outputs()[8]]
        for _ in range(4000):
            arm.step((0.0, 0.0, 0.0))
            energies.append(arm.outputs()[8])
    e = np.array(energies)
    assert np.all(np.diff(e) <= 1e-15 * e[0])
    assert e[-1] < 0.5 * e[0]  # and it does dissipate


# ---- reset and snapshots -----------------------------------------------------------------------

def test_reset_returns_to_start_values(fmu_path):
    torques = smooth_torque(300, seed=6)
    with ArmFMU(fmu_path, params={"b1": 0.05, "m_ee": 0.3}, step=DT) as arm:
        first = run(arm, torques)
        assert arm.time == pytest.approx(0.3)
        np.testing.assert_array_equal(arm.reset(), X_HOME)
        assert arm.time == 0.0
        assert arm.slave.getFloat64([arm._vr["b1"], arm._vr["m_ee"], 0]) == [0.05, 0.3, 0.0]
        np.testing.assert_array_equal(run(arm, torques), first)  # overrides re-applied, same trial

        x_other = X_HOME + [0.3, 0.0, -0.2, 0.0, 0.1, 0.0]
        np.testing.assert_array_equal(arm.reset(x_other), x_other)
        run(arm, torques[:10])
        np.testing.assert_array_equal(arm.reset(), X_HOME)  # a one-off x0 does not stick

        arm.slave.reset()  # the FMU's own reset: every parameter back to its default
        vrs = [arm._vr[p.name] for p in PARAMETERS]
        assert arm.slave.getFloat64(vrs) == [TRUE.as_dict()[p.name] for p in PARAMETERS]
        assert arm.slave.getFloat64([arm._vr[n] for n in START] + [0]) == [*X_HOME, 0.0]


def test_constructor_x0_is_the_default_start(fmu_path):
    x0 = X_HOME + [0.1, 0.2, 0.3, 0.0, 0.0, 0.5]
    with ArmFMU(fmu_path, x0=x0) as arm:
        np.testing.assert_array_equal(arm.outputs()[:6], x0)
        arm.step((0.0, 0.0, 0.0))
        np.testing.assert_array_equal(arm.reset(), x0)


def test_snapshot_restore_reproduces_trajectory_exactly(fmu_path):
    torques = smooth_torque(500, seed=7)
    with ArmFMU(fmu_path, params={"m_ee": 0.3}, step=DT) as arm:
        run(arm, torques[:200])
        blob = arm.snapshot()
        t_snap = arm.time
        a = run(arm, torques[200:])
        arm.restore(blob)
        assert arm.time == t_snap
        b = run(arm, torques[200:])
        np.testing.assert_array_equal(a, b)

    # serialized round trip into a fresh instance with other parameters: state and parameters move
    with ArmFMU(fmu_path, step=DT) as other:
        other.restore(blob)
        assert other.time == pytest.approx(0.2)
        assert other.slave.getFloat64([other._vr["m_ee"]]) == [0.3]
        np.testing.assert_array_equal(run(other, torques[200:]), a)


def test_bad_snapshot_is_refused(arm):
    blob = arm.snapshot()
    for bad in (b"garbage", blob[:-8], b"X" + blob[1:]):
        with pytest.raises(UserError) as exc:
            arm.restore(bad)
        assert "DeserializeFMUState" in assert_one_line(exc)
    with pytest.raises(UserError):
        arm.restore("not bytes")
    arm.step((0.01, 0.0, 0.0))  # still usable


# ---- bad input -------------------------------------------------------------------------------

def test_missing_fmu_path(tmp_path):
    with pytest.raises(UserError) as exc:
        ArmFMU(tmp_path / "nope.fmu")
    assert "not found" in assert_one_line(exc)


def test_non_zip_and_truncated_fmu(tmp_path, fmu_path):
    junk = tmp_path / "junk.fmu"
    junk.write_bytes(b"this is not a zip archive")
    with pytest.raises(UserError) as exc:
        ArmFMU(junk)
    assert "zip" in assert_one_line(exc)

    data = fmu_path.read_bytes()
    for cut in (len(data) // 2, len(data) - 30):
        short = tmp_path / f"short{cut}.fmu"
        short.write_bytes(data[:cut])
        with pytest.raises(UserError) as exc:
            ArmFMU(short)
        assert_one_line(exc)


def test_fmu_that_is_not_ours(tmp_path, fmu_path):
    other = tmp_path / "other.fmu"
    with zipfile.ZipFile(fmu_path) as src, zipfile.ZipFile(other, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                lines = data.decode().splitlines()
                lines = [ln for ln in lines if '"E_kin"' not in ln and 'valueReference="18"' not in ln]
                data = "\n".join(lines).encode()
            dst.writestr(item, data)
    with pytest.raises(UserError) as exc:
        ArmFMU(other)
    assert "missing variables E_kin" in assert_one_line(exc)


def test_unknown_and_bad_parameters(fmu_path):
    with pytest.raises(UserError) as exc:
        ArmFMU(fmu_path, params={"m_motor4": 0.1})
    msg = assert_one_line(exc)
    assert "'m_motor4'" in msg and all(p.name in msg for p in PARAMETERS)
    with pytest.raises(UserError) as exc:
        ArmFMU(fmu_path, params={"q0_1": 0.1})
    assert "x0" in assert_one_line(exc)
    for bad in ({"l1": -0.2}, {"b1": float("nan")}, {"m1": "heavy"}):
        with pytest.raises(UserError) as exc:
            ArmFMU(fmu_path, params=bad)
        assert next(iter(bad)) in assert_one_line(exc)


def test_fmu_refuses_bad_parameters_too(arm):
    from fmpy.fmi1 import FMICallException

    arm.slave.reset()
    arm.slave.setFloat64([arm._vr["v_c"]], [0.0])
    arm.slave.enterInitializationMode()
    with pytest.raises(FMICallException):
        arm.slave.exitInitializationMode()
    assert "v_c" in arm.log[-1][2] and "> 0" in arm.log[-1][2]


def test_step_not_a_multiple_of_internal_step(arm, fmu_path):
    from fmpy.fmi1 import FMICallException

    for step in (1.5e-4, 1e-3 + 1e-9, 0.0, -1e-3, 5e-5):
        with pytest.raises(UserError) as exc:
            ArmFMU(fmu_path, step=step)
        assert "internal step" in assert_one_line(exc)
    ArmFMU(fmu_path, step=1e-3 * (1 + 1e-12)).close()  # within the 1e-9 relative tolerance

    x = arm.step((0.01, 0.0, 0.0))
    with pytest.raises(FMICallException):  # the FMU refuses it as well, naming both numbers
        arm.slave.doStep(arm.time, 1.5e-4)
    msg = arm.log[-1][2]
    assert "0.00015" in msg and "0.0001 " in msg
    assert arm.outputs()[:6].tolist() == x.tolist()  # refused step changed nothing
    arm.step((0.01, 0.0, 0.0))


def test_non_finite_torque(arm):
    from fmpy.fmi1 import FMICallException

    arm.step((0.02, -0.01, 0.0))
    before = arm.outputs()
    for tau in ((float("nan"), 0.0, 0.0), (0.0, float("inf"), 0.0), (0.0, 0.0, -float("inf"))):
        with pytest.raises(UserError) as exc:
            arm.step(tau)
        assert "finite" in assert_one_line(exc)
    for bad in ((0.1, 0.2), "abc", None):
        with pytest.raises(UserError):
            arm.step(bad)
    np.testing.assert_array_equal(arm.outputs(), before)

    n_before = len(arm.log)
    with pytest.raises(FMICallException):  # straight to the FMU: refused, input kept
        arm.slave.setFloat64([1, 2], [0.05, float("nan")])
    assert len(arm.log) == n_before + 1 and "tau2" in arm.log[-1][2]
    assert arm.slave.getFloat64([1, 2]) == [0.02, -0.01]
    arm.step((0.0, 0.0, 0.0))


def test_cli_errors_are_one_line_and_exit_2(tmp_path):
    cases = [
        ["fmu", "simulate", "--param", "nosuch=1"],
        ["fmu", "simulate", "--step", "0.00015"],
        ["fmu", "simulate", "--torque", "nan,0,0"],
    ]
    for argv in cases:
        r = subprocess.run([sys.executable, "-m", "harness.cli", *argv], capture_output=True, text=True)
        assert r.returncode == 2, (argv, r.stderr)
        assert r.stderr.startswith("hil: error:") and r.stderr.count("\n") == 1, r.stderr


def test_cli_simulate_info_build(capsys, fmu_path):
    from harness.cli import main

    assert main(["fmu", "simulate", "--stop", "0.5", "--torque", "0.1,0,0", "--param", "b1=0"]) == 0
    out = capsys.readouterr().out
    assert "500 steps" in out and "E_kin" in out
    assert main(["fmu", "info"]) == 0
    out = capsys.readouterr().out
    assert all(p.name in out for p in PARAMETERS) and "q0_1" in out
    assert main(["fmu", "build"]) == 0
    assert "up to date" in capsys.readouterr().out


def test_two_instances_are_independent(fmu_path):
    with ArmFMU(fmu_path) as a, ArmFMU(fmu_path, params={"m_ee": 0.5}) as b:
        xa = run(a, np.full((100, 3), 0.05))
        xb = run(b, np.full((100, 3), 0.05))
    assert np.abs(xa - xb).max() > 1e-3
    with pytest.raises(UserError):
        a.step((0.0, 0.0, 0.0))  # closed


def test_docs_parameter_table_matches_params_py():
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "fmu.md").read_text()
    rows = {m[0]: m for m in re.findall(r"^\| `(\w+)` \| ([^|]+?) \| ([^|]+?) \| ([^|]+?) \|", text, re.M)}
    true, nominal = TRUE.as_dict(), NOMINAL.as_dict()
    for p in PARAMETERS:
        _, unit, t, n = rows[p.name]
        assert unit == p.unit, p.name
        assert float(t) == pytest.approx(true[p.name], rel=1e-3, abs=1e-12), p.name
        assert float(n) == pytest.approx(nominal[p.name], rel=1e-3, abs=1e-12), p.name
