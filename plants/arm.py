"""The controller's model of the three-link arm (docs/physics.md), batched over time.

Every function takes arrays with leading batch axes: x (..., 6), u (..., 3), q (..., 3).
Derivatives are analytic (no finite differences); `step_jac` differentiates the
RK4 zero-order-hold map exactly, so the controller's discrete-time sweeps see
sensitivities consistent with the discrete dynamics they use.
"""
from __future__ import annotations

import math

import numpy as np

from plants.params import NOMINAL, TRUE, ArmParams

# Pairs (i < j) of bodies whose kinetic energy couples.
_PAIRS = ((0, 1), (0, 2), (1, 2))

# theta = S q (absolute from relative angles) and its inverse.
S = np.tril(np.ones((3, 3)))
S_INV = np.linalg.inv(S)


class ArmModel:
    """Rigid-body dynamics x' = f(x, u) of the planar arm with parameters `params`."""

    n = 6
    m = 3

    def __init__(self, params: ArmParams = NOMINAL):
        self.params = params
        c = params.lumped()
        L, mu, s, Ij = c["L"], c["mu"], c["s"], c["Ij"]
        beyond = np.array([mu[1] + mu[2], mu[2], 0.0])
        self.L = L
        self.d_diag = Ij + L**2 * beyond
        self.g = np.array([L[i] * (s[j, 0] + L[j] * beyond[j]) for i, j in _PAIRS])
        self.h = np.array([L[i] * s[j, 1] for i, j in _PAIRS])
        p = params
        self.k = np.array([p.k1, p.k2, p.k3])
        self.q_rest = np.array([p.q_rest1, p.q_rest2, p.q_rest3])
        self.visc = np.array([p.b1 + p.d1, p.b2 + p.d2, p.b3 + p.d3])
        self.tau_c = np.array([p.tau_c1, p.tau_c2, p.tau_c3])
        self.v_c = p.v_c

    # ---- kinematics -------------------------------------------------------------
    def ee(self, q: np.ndarray) -> np.ndarray:
        """End-effector position r_E(q), shape (..., 2)."""
        th = np.cumsum(q, axis=-1)
        return np.stack([(self.L * np.cos(th)).sum(-1), (self.L * np.sin(th)).sum(-1)], axis=-1)

    def ee_jac(self, q: np.ndarray) -> np.ndarray:
        """d r_E / d q, shape (..., 2, 3)."""
        th = np.cumsum(q, axis=-1)
        # d r_E / d theta_j, then chain through theta = S q (sum over j >= i).
        dx = -self.L * np.sin(th)
        dy = self.L * np.cos(th)
        jx = np.flip(np.cumsum(np.flip(dx, -1), -1), -1)
        jy = np.flip(np.cumsum(np.flip(dy, -1), -1), -1)
        return np.stack([jx, jy], axis=-2)

    def ee_hess(self, q: np.ndarray) -> np.ndarray:
        """d^2 r_E / d q_a d q_b, shape (..., 2, 3, 3)."""
        th = np.cumsum(q, axis=-1)
        cx = -self.L * np.cos(th)  # d^2 x / d theta_j^2
        cy = -self.L * np.sin(th)
        # r_E depends on q_a, q_b through theta_j for j >= max(a, b).
        tx = np.flip(np.cumsum(np.flip(cx, -1), -1), -1)
        ty = np.flip(np.cumsum(np.flip(cy, -1), -1), -1)
        idx = np.maximum.outer(np.arange(3), np.arange(3))
        return np.stack([tx[..., idx], ty[..., idx]], axis=-3)

    # ---- dynamics -----------------------------------------------------------------
    # The relative angles of the pairs (1,2), (1,3), (2,3) are q2, q2 + q3 and q3.
    def _pair_terms(self, q2, q3, cos, sin):
        """F (the D entries) and F' for the pairs (1,2), (1,3), (2,3)."""
        g, h = self.g, self.h
        phis = (q2, q2 + q3, q3)
        F, dF = [], []
        for p in range(3):
            c, s = cos(phis[p]), sin(phis[p])
            F.append(g[p] * c - h[p] * s)
            dF.append(-g[p] * s - h[p] * c)
        return F, dF

    def _accel_parts(self, q, qd, u, cos, sin, tanh):
        """theta_ddot and the pieces the Jacobian reuses; works on floats or arrays."""
        q1, q2, q3 = q
        w1, w2, w3 = qd
        (F12, F13, F23), (E12, E13, E23) = self._pair_terms(q2, q3, cos, sin)
        o1 = w1
        o2 = w1 + w2
        o3 = o2 + w3
        c1 = E12 * o2 * o2 + E13 * o3 * o3
        c2 = -E12 * o1 * o1 + E23 * o3 * o3
        c3 = -E13 * o1 * o1 - E23 * o2 * o2
        k, qr, vis, tc, vc = self.k, self.q_rest, self.visc, self.tau_c, self.v_c
        t1 = u[0] - vis[0] * w1 - tc[0] * tanh(w1 / vc) - k[0] * (q1 - qr[0])
        t2 = u[1] - vis[1] * w2 - tc[1] * tanh(w2 / vc) - k[1] * (q2 - qr[1])
        t3 = u[2] - vis[2] * w3 - tc[2] * tanh(w3 / vc) - k[2] * (q3 - qr[2])
        r1, r2, r3 = t1 - t2 - c1, t2 - t3 - c2, t3 - c3
        d1, d2, d3 = self.d_diag
        # symmetric 3x3 inverse by cofactors (cheaper than a batched LAPACK solve)
        a11 = d2 * d3 - F23 * F23
        a12 = F13 * F23 - F12 * d3
        a13 = F12 * F23 - F13 * d2
        a22 = d1 * d3 - F13 * F13
        a23 = F12 * F13 - d1 * F23
        a33 = d1 * d2 - F12 * F12
        inv_det = 1.0 / (d1 * a11 + F12 * a12 + F13 * a13)
        a = (a11 * inv_det, a12 * inv_det, a13 * inv_det, a22 * inv_det, a23 * inv_det, a33 * inv_det)
        b1 = a[0] * r1 + a[1] * r2 + a[2] * r3
        b2 = a[1] * r1 + a[3] * r2 + a[4] * r3
        b3 = a[2] * r1 + a[4] * r2 + a[5] * r3
        return (b1, b2, b3), (o1, o2, o3), (F12, F13, F23), (E12, E13, E23), a

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x' = f(x, u), shape (..., 6)."""
        x = np.asarray(x, float)
        u = np.asarray(u, float)
        q = np.moveaxis(x[..., :3], -1, 0)
        qd = np.moveaxis(x[..., 3:], -1, 0)
        (b1, b2, b3), *_ = self._accel_parts(q, qd, np.moveaxis(u, -1, 0), np.cos, np.sin, np.tanh)
        acc = np.stack(np.broadcast_arrays(b1, b2 - b1, b3 - b2), axis=-1)
        return np.concatenate(np.broadcast_arrays(x[..., 3:], acc), axis=-1)

    def f_scalar(self, x, u) -> list[float]:
        """f for one state as Python floats: the fast path for sequential rollouts."""
        (b1, b2, b3), *_ = self._accel_parts(x[:3], x[3:], u, math.cos, math.sin, math.tanh)
        return [x[3], x[4], x[5], b1, b2 - b1, b3 - b2]

    def f_jac(self, x: np.ndarray, u: np.ndarray):
        """(f, f_x, f_u) with shapes (..., 6), (..., 6, 6), (..., 6, 3)."""
        x = np.asarray(x, float)
        u = np.asarray(u, float)
        shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        # component-major, contiguous: every elementwise op below runs on (N,) rows
        X = np.ascontiguousarray(np.broadcast_to(x, shape + (6,)).reshape(-1, 6).T)
        U = np.ascontiguousarray(np.broadcast_to(u, shape + (3,)).reshape(-1, 3).T)
        n = X.shape[1]
        thdd, om, F, E, a = self._accel_parts(X[:3], X[3:], U, np.cos, np.sin, np.tanh)
        # W[r, c]: d w_r / d (theta_1..3, theta_dot_1..3) with w = S^-T tau - c, minus
        # the inertia's own dependence, sum_j dD_rj/dtheta_k thdd_j.
        W = np.zeros((3, 6, n))
        for p, (i, j) in enumerate(_PAIRS):
            Fp, Ep = F[p], E[p]
            oi2, oj2 = om[i] * om[i], om[j] * om[j]
            # c_i += F' om_j^2, c_j -= F' om_i^2, and F'' = -F
            W[i, j] += Fp * oj2 - Ep * thdd[j]
            W[i, i] += -Fp * oj2 + Ep * thdd[j]
            W[j, j] += -Fp * oi2 - Ep * thdd[i]
            W[j, i] += Fp * oi2 + Ep * thdd[i]
            W[i, 3 + j] -= 2 * Ep * om[j]
            W[j, 3 + i] += 2 * Ep * om[i]
        # chain theta = S q: d/dq_k = sum_{c >= k} d/dtheta_c (a reversed cumulative sum)
        W[:, 1] += W[:, 2]
        W[:, 0] += W[:, 1]
        W[:, 4] += W[:, 5]
        W[:, 3] += W[:, 4]
        # direct torque terms, S^-T diag(.): row r gets +tau_r' and -tau_{r+1}'
        sech2 = 1.0 - np.tanh(X[3:] / self.v_c) ** 2
        dtau = -(self.visc[:, None] + (self.tau_c / self.v_c)[:, None] * sech2)
        Jd = np.zeros((3, 9, n))
        Jd[:, :6] = W
        for r in range(3):
            Jd[r, r] -= self.k[r]
            Jd[r, 3 + r] += dtau[r]
            Jd[r, 6 + r] += 1.0
            if r < 2:
                Jd[r, r + 1] += self.k[r + 1]
                Jd[r, 4 + r] -= dtau[r + 1]
                Jd[r, 7 + r] -= 1.0
        a11, a12, a13, a22, a23, a33 = a
        t1 = a11 * Jd[0] + a12 * Jd[1] + a13 * Jd[2]
        t2 = a12 * Jd[0] + a22 * Jd[1] + a23 * Jd[2]
        t3 = a13 * Jd[0] + a23 * Jd[1] + a33 * Jd[2]
        out = np.zeros((n, 6, 9))
        out[:, 0, 3] = out[:, 1, 4] = out[:, 2, 5] = 1.0
        out[:, 3:, :] = np.stack([t1, t2 - t1, t3 - t2]).transpose(2, 0, 1)  # q_ddot = S^-1 theta_ddot
        f = np.empty((n, 6))
        f[:, :3] = X[3:].T
        f[:, 3] = thdd[0]
        f[:, 4] = thdd[1] - thdd[0]
        f[:, 5] = thdd[2] - thdd[1]
        return (f.reshape(shape + (6,)), out[:, :, :6].reshape(shape + (6, 6)),
                out[:, :, 6:].reshape(shape + (6, 3)))

    def joint_torque(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Motor torque minus friction and cable torques, shape (..., 3)."""
        q, qd = x[..., :3], x[..., 3:]
        return (u - self.visc * qd - self.tau_c * np.tanh(qd / self.v_c)
                - self.k * (q - self.q_rest))

    def inertia_abs(self, q: np.ndarray) -> np.ndarray:
        """D(theta): the kinetic-energy matrix in absolute angle rates, shape (..., 3, 3)."""
        q = np.asarray(q, float)
        F, _ = self._pair_terms(q[..., 1], q[..., 2], np.cos, np.sin)
        D = np.empty(q.shape[:-1] + (3, 3))
        D[..., [0, 1, 2], [0, 1, 2]] = self.d_diag
        for p, (i, j) in enumerate(_PAIRS):
            D[..., i, j] = D[..., j, i] = F[p]
        return D

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) = S^T D(theta) S, shape (..., 3, 3)."""
        return S.T @ self.inertia_abs(q) @ S

    def kinetic_energy(self, x: np.ndarray) -> np.ndarray:
        qd = x[..., 3:]
        M = self.mass_matrix(x[..., :3])
        return 0.5 * np.einsum("...i,...ij,...j->...", qd, M, qd)

    # ---- discrete time ----------------------------------------------------------
    def step(self, x: np.ndarray, u: np.ndarray, dt: float, substeps: int = 1) -> np.ndarray:
        """One control period of RK4 with u held (zero-order hold)."""
        h = dt / substeps
        x = np.asarray(x, float)
        for _ in range(substeps):
            k1 = self.f(x, u)
            k2 = self.f(x + 0.5 * h * k1, u)
            k3 = self.f(x + 0.5 * h * k2, u)
            k4 = self.f(x + h * k3, u)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    def step_jac(self, x: np.ndarray, u: np.ndarray, dt: float, substeps: int = 1):
        """(x_next, A, B): the RK4-ZOH map and its exact Jacobians d x_next/d x, d x_next/d u."""
        h = dt / substeps
        x = np.asarray(x, float)
        u = np.asarray(u, float)
        shape = x.shape[:-1]
        A = np.broadcast_to(np.eye(6), shape + (6, 6)).copy()
        B = np.zeros(shape + (6, 3))
        for _ in range(substeps):
            k1, a1, b1 = self.f_jac(x, u)
            # stage sensitivities w.r.t. the substep's start state (Xs) and u (Us)
            X1, U1 = a1, b1
            k2, a2, b2 = self.f_jac(x + 0.5 * h * k1, u)
            X2 = a2 + 0.5 * h * a2 @ X1
            U2 = b2 + 0.5 * h * a2 @ U1
            k3, a3, b3 = self.f_jac(x + 0.5 * h * k2, u)
            X3 = a3 + 0.5 * h * a3 @ X2
            U3 = b3 + 0.5 * h * a3 @ U2
            k4, a4, b4 = self.f_jac(x + h * k3, u)
            X4 = a4 + h * a4 @ X3
            U4 = b4 + h * a4 @ U3
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            Phi = np.eye(6) + h / 6.0 * (X1 + 2 * X2 + 2 * X3 + X4)
            Gam = h / 6.0 * (U1 + 2 * U2 + 2 * U3 + U4)
            if substeps == 1:
                return x, Phi, Gam
            A = Phi @ A
            B = Phi @ B + Gam
        return x, A, B


    # ---- linear in the parameters (identification) ------------------------------------
    def base_parameters(self) -> np.ndarray:
        """The model's dynamics as BASE_NAMES values: u = regressor(x, qdd) @ this."""
        L = self.L
        return np.concatenate([self.d_diag, [self.g[0] / L[0], self.g[2] / L[1],
                                             self.h[0] / L[0], self.h[2] / L[1]],
                               self.visc, self.tau_c, self.k, self.k * self.q_rest])

    def regressor(self, x: np.ndarray, qdd: np.ndarray, v_c: float | None = None) -> np.ndarray:
        """Y (..., 3, 19) with u = Y @ base_parameters() the motor torques that give the joint
        accelerations qdd at state x (the inverse dynamics, linear in the base parameters;
        only the link lengths and v_c enter Y)."""
        x = np.asarray(x, float)
        q, qd = x[..., :3], x[..., 3:]
        qdd = np.asarray(qdd, float)
        v_c = self.v_c if v_c is None else v_c
        th = np.cumsum(qdd, axis=-1)          # absolute angle accelerations
        om2 = np.cumsum(qd, axis=-1) ** 2     # squared absolute rates
        L = self.L
        W = np.zeros(x.shape[:-1] + (3, 7))   # D theta_dd + c, by inertial column
        for i in range(3):
            W[..., i, i] = th[..., i]
        phis = (q[..., 1], q[..., 1] + q[..., 2], q[..., 2])
        # pair p couples bodies (i, j) through g_p = L_i sx_j and h_p = L_i sy_j
        cols = ((3, 5, L[0]), (4, 6, L[0]), (4, 6, L[1]))
        for (i, j), phi, (cg, ch, li) in zip(_PAIRS, phis, cols):
            c, s = np.cos(phi), np.sin(phi)
            W[..., i, cg] += li * (c * th[..., j] - s * om2[..., j])
            W[..., i, ch] += li * (-s * th[..., j] - c * om2[..., j])
            W[..., j, cg] += li * (c * th[..., i] + s * om2[..., i])
            W[..., j, ch] += li * (-s * th[..., i] + c * om2[..., i])
        Y = np.zeros(x.shape[:-1] + (3, 19))
        Y[..., :7] = np.flip(np.cumsum(np.flip(W, -2), -2), -2)   # S' w: joint r sums bodies >= r
        for r in range(3):
            Y[..., r, 7 + r] = qd[..., r]
            Y[..., r, 10 + r] = np.tanh(qd[..., r] / v_c)
            Y[..., r, 13 + r] = q[..., r]
            Y[..., r, 16 + r] = -1.0
        return Y

    def inverse_dynamics(self, x: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """The motor torques u (..., 3) with f(x, u)[3:] = qdd."""
        return self.regressor(x, qdd) @ self.base_parameters()


# The base parameters of the rigid-body dynamics plus friction and cables (u = Y @ base):
# D_jj the kinetic-energy matrix's diagonal in absolute angles (rotor inertia included),
# sx2 = s2x + l2 (m3 + m_ee) and sx3, sy2, sy3 the first moments that couple the bodies,
# visc_j = b_j + d_j, tau_c_j, k_j and kq_j = k_j q_rest_j.
BASE_NAMES = ("D11", "D22", "D33", "sx2", "sx3", "sy2", "sy3", "visc1", "visc2", "visc3",
              "tau_c1", "tau_c2", "tau_c3", "k1", "k2", "k3", "kq1", "kq2", "kq3")


NOMINAL_MODEL = ArmModel(NOMINAL)
TRUE_MODEL = ArmModel(TRUE)
