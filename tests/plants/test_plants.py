"""plants.arm and plants.lti against independent truth."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp, quad_vec

from plants.arm import ArmModel
from plants.lti import LTIFamily, LTISystem, random_orthogonal
from plants.params import NOMINAL, TRUE, ArmParams, PARAMETER_NAMES
from plants.errors import UserError

rng = np.random.default_rng(7)
MODELS = {"nominal": ArmModel(NOMINAL), "true": ArmModel(TRUE)}


def random_states(n):
    x = rng.uniform(-np.pi, np.pi, size=(n, 6))
    x[:, 3:] = rng.normal(scale=2.0, size=(n, 3))
    u = rng.uniform(-0.2, 0.2, size=(n, 3))
    return x, u


def direct_mass_matrix(p: ArmParams, q: np.ndarray) -> np.ndarray:
    """M(q) from the bodies themselves: point masses and rotational inertias, with the
    point velocities' Jacobians taken by central differences of their positions."""
    L = [p.l1, p.l2, p.l3]
    links = [(p.m1, p.c1x, p.c1y, p.I1), (p.m2, p.c2x, p.c2y, p.I2), (p.m3, p.c3x, p.c3y, p.I3)]
    tips = [p.m_motor2, p.m_motor3, p.m_ee]
    rotors = [p.J_rotor1, p.J_rotor2, p.J_rotor3]

    def points(q):
        th = np.cumsum(q)
        joint = np.zeros(2)
        out = []
        for j in range(3):
            c, s = np.cos(th[j]), np.sin(th[j])
            m, cx, cy, _ = links[j]
            out.append((m, joint + np.array([c * cx - s * cy, s * cx + c * cy])))
            joint = joint + L[j] * np.array([c, s])
            out.append((tips[j], joint.copy()))
        return out

    h = 1e-6
    M = np.zeros((3, 3))
    base = points(q)
    for k, (mass, _) in enumerate(base):
        J = np.zeros((2, 3))
        for i in range(3):
            e = np.zeros(3)
            e[i] = h
            J[:, i] = (points(q + e)[k][1] - points(q - e)[k][1]) / (2 * h)
        M += mass * J.T @ J
    S = np.tril(np.ones((3, 3)))  # theta_dot = S q_dot: every body turns with its absolute angle
    for j in range(3):
        M += (links[j][3] + rotors[j]) * np.outer(S[j], S[j])
    return M


@pytest.mark.parametrize("name", ["nominal", "true"])
def test_mass_matrix_matches_the_bodies(name):
    model = MODELS[name]
    for q in rng.uniform(-np.pi, np.pi, size=(5, 3)):
        np.testing.assert_allclose(model.mass_matrix(q), direct_mass_matrix(model.params, q),
                                   rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("name", ["nominal", "true"])
def test_equations_of_motion_are_lagrange(name):
    """M qdd + (d/dt M) qd - 1/2 d/dq (qd' M qd) = tau_joint, derivatives of M by differences."""
    model = MODELS[name]
    x, u = random_states(4)
    for xi, ui in zip(x, u):
        q, qd = xi[:3], xi[3:]
        qdd = model.f(xi, ui)[3:]
        h = 1e-6
        dM = np.zeros((3, 3, 3))  # dM/dq_k
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            dM[k] = (model.mass_matrix(q + e) - model.mass_matrix(q - e)) / (2 * h)
        Mdot = np.einsum("kij,k->ij", dM, qd)
        dT = 0.5 * np.einsum("kij,i,j->k", dM, qd, qd)
        lhs = model.mass_matrix(q) @ qdd + Mdot @ qd - dT
        np.testing.assert_allclose(lhs, model.joint_torque(xi, ui), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name", ["nominal", "true"])
def test_jacobians_against_central_differences(name):
    model = MODELS[name]
    x, u = random_states(20)
    f, fx, fu = model.f_jac(x, u)
    np.testing.assert_allclose(f, model.f(x, u), rtol=1e-12, atol=1e-12)
    h = 1e-6
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        fd = (model.f(x + e, u) - model.f(x - e, u)) / (2 * h)
        np.testing.assert_allclose(fx[:, :, i], fd, rtol=1e-6, atol=1e-6 * np.abs(fx).max())
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (model.f(x, u + e) - model.f(x, u - e)) / (2 * h)
        np.testing.assert_allclose(fu[:, :, i], fd, rtol=1e-6, atol=1e-6 * np.abs(fu).max())


def test_discrete_step_jacobian_against_central_differences():
    model = MODELS["true"]
    x, u = random_states(5)
    dt = 1e-3
    xn, A, B = model.step_jac(x, u, dt, substeps=2)
    np.testing.assert_allclose(xn, model.step(x, u, dt, 2), rtol=1e-13, atol=1e-13)
    h = 1e-6
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        fd = (model.step(x + e, u, dt, 2) - model.step(x - e, u, dt, 2)) / (2 * h)
        np.testing.assert_allclose(A[:, :, i], fd, rtol=1e-6, atol=1e-8)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (model.step(x, u + e, dt, 2) - model.step(x, u - e, dt, 2)) / (2 * h)
        np.testing.assert_allclose(B[:, :, i], fd, rtol=1e-6, atol=1e-9)


def test_scalar_path_equals_batched():
    model = MODELS["true"]
    x, u = random_states(3)
    for xi, ui in zip(x, u):
        np.testing.assert_allclose(model.f_scalar(list(xi), list(ui)), model.f(xi, ui), rtol=1e-14, atol=1e-14)


def test_kinematics_derivatives():
    model = MODELS["nominal"]
    q = rng.uniform(-np.pi, np.pi, size=(6, 3))
    J = model.ee_jac(q)
    Hs = model.ee_hess(q)
    h = 1e-5
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        np.testing.assert_allclose(J[:, :, i], (model.ee(q + e) - model.ee(q - e)) / (2 * h), atol=1e-9)
        np.testing.assert_allclose(Hs[:, :, :, i], (model.ee_jac(q + e) - model.ee_jac(q - e)) / (2 * h),
                                   atol=1e-8)
    # the straight arm reaches l1 + l2 + l3
    assert np.isclose(np.linalg.norm(model.ee(np.array([0.3, 0, 0]))), 0.55)


def test_energy_conserved_without_dissipation():
    """Zero torque, no friction or cables: the model's kinetic energy is constant (RK4, 0.1 ms)."""
    model = ArmModel(TRUE.without_friction_and_cables())
    x = np.array([-np.pi / 4, 0.3, -0.2, 1.0, -2.0, 3.0])
    E0 = model.kinetic_energy(x)
    for _ in range(2000):
        x = model.step(x, np.zeros(3), 1e-3, substeps=10)
    assert abs(model.kinetic_energy(x) - E0) / E0 < 1e-8


def test_energy_never_increases_with_friction():
    model = ArmModel(TRUE.with_values(k1=0, k2=0, k3=0))
    x = np.array([0.0, 0.5, -0.5, 2.0, -1.0, 1.0])
    E = model.kinetic_energy(x)
    for _ in range(500):
        x = model.step(x, np.zeros(3), 1e-3, substeps=5)
        En = model.kinetic_energy(x)
        assert En <= E + 1e-15
        E = En


def test_params_reject_bad_values_and_names():
    with pytest.raises(ValueError, match="m1"):
        NOMINAL.with_values(m1=-1.0)
    with pytest.raises(ValueError, match="unknown arm parameter 'mass1'"):
        NOMINAL.with_values(mass1=1.0)
    with pytest.raises(ValueError, match="finite"):
        NOMINAL.with_values(b1=float("nan"))
    assert set(NOMINAL.as_dict()) == set(PARAMETER_NAMES)
    assert issubclass(UserError, ValueError)


def test_true_differs_from_nominal_where_documented():
    for name in ("c1x", "I1", "m_motor2", "J_rotor1", "b1", "tau_c1", "k1"):
        assert getattr(TRUE, name) != getattr(NOMINAL, name), name
    for name in ("l1", "l2", "l3"):
        assert getattr(TRUE, name) == getattr(NOMINAL, name)


# ---- linear plants ----------------------------------------------------------

def test_family_structure():
    fam = LTIFamily.make(n=8, eig_range=(-0.25, 0.25), seed=3)
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(fam.true.A)), np.linspace(-0.25, 0.25, 8), atol=1e-12)
    V = random_orthogonal(8, 3)
    np.testing.assert_allclose(V.T @ V, np.eye(8), atol=1e-12)
    mdl = fam.model(0.3)
    np.testing.assert_allclose(mdl.A, fam.true.A + 0.3 * np.eye(8))
    np.testing.assert_allclose(mdl.B, 0.7 * fam.true.B)
    # the same seed gives the same system, another seed another
    np.testing.assert_array_equal(LTIFamily.make(n=8, seed=3).true.A, LTIFamily.make(n=8, seed=3).true.A)
    assert not np.allclose(LTIFamily.make(n=8, seed=4).true.A, fam.true.A)


def test_zoh_discretisation_matches_ode_solution():
    fam = LTIFamily.make(n=4, seed=1)
    sys_ = LTISystem(fam.true.A + 0.2, rng.normal(size=(4, 4)))
    dt = 0.1
    Ad, Bd = sys_.discretize(dt)
    x0 = rng.normal(size=4)
    u = rng.normal(size=4)
    sol = solve_ivp(lambda t, x: sys_.A @ x + sys_.B @ u, (0, dt), x0, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Ad @ x0 + Bd @ u, sol.y[:, -1], rtol=1e-9, atol=1e-12)


def test_zoh_cost_matches_quadrature():
    sys_ = LTISystem(np.array([[0.1, 1.0], [-0.5, 0.2]]), np.array([[0.0], [1.0]]))
    Q = np.diag([2.0, 0.5])
    R = np.array([[0.3]])
    dt = 0.2
    Qd, Sd, Rd = sys_.discretize_cost(Q, R, dt)
    x0 = np.array([0.7, -0.4])
    u = np.array([0.9])

    def x_at(t):
        A2, B2 = sys_.discretize(t) if t > 0 else (np.eye(2), np.zeros((2, 1)))
        return A2 @ x0 + B2 @ u

    integral, _ = quad_vec(lambda t: 0.5 * (x_at(t) @ Q @ x_at(t) + u @ R @ u), 0, dt, epsabs=1e-14)
    exact = 0.5 * x0 @ Qd @ x0 + u @ Sd @ x0 + 0.5 * u @ Rd @ u
    assert abs(integral - exact) < 1e-11


def test_lti_rejects_bad_shapes():
    with pytest.raises(ValueError, match="A: expected a square"):
        LTISystem(np.zeros((2, 3)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="B: expected shape"):
        LTISystem(np.zeros((2, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="eig_range"):
        LTIFamily.make(n=3, eig_range=(1, -1))
