/* Equations of motion of the three-link arm: exactly docs/physics.md. */
#include <math.h>

#include "model.h"

void arm_lump(const double p[ARM_N_PARAMS], ArmConst *c) {
    const double L[3] = {p[ARM_P_l1], p[ARM_P_l2], p[ARM_P_l3]};
    const double m[3] = {p[ARM_P_m1], p[ARM_P_m2], p[ARM_P_m3]};
    const double cx[3] = {p[ARM_P_c1x], p[ARM_P_c2x], p[ARM_P_c3x]};
    const double cy[3] = {p[ARM_P_c1y], p[ARM_P_c2y], p[ARM_P_c3y]};
    const double Ic[3] = {p[ARM_P_I1], p[ARM_P_I2], p[ARM_P_I3]};
    const double tip[3] = {p[ARM_P_m_motor2], p[ARM_P_m_motor3], p[ARM_P_m_ee]};
    const double rotor[3] = {p[ARM_P_J_rotor1], p[ARM_P_J_rotor2], p[ARM_P_J_rotor3]};
    double mu[3], sx[3], sy[3], Ij[3], Mgt[3];
    int a, b;

    for (a = 0; a < 3; a++) {
        mu[a] = m[a] + tip[a];
        sx[a] = m[a] * cx[a] + tip[a] * L[a];
        sy[a] = m[a] * cy[a];
        Ij[a] = Ic[a] + m[a] * (cx[a] * cx[a] + cy[a] * cy[a]) + tip[a] * L[a] * L[a] + rotor[a];
    }
    Mgt[2] = 0.0;
    Mgt[1] = mu[2];
    Mgt[0] = mu[1] + mu[2];

    for (a = 0; a < 3; a++) {
        c->L[a] = L[a];
        c->Dd[a] = Ij[a] + L[a] * L[a] * Mgt[a];
        for (b = 0; b < 3; b++) {
            c->g[a][b] = (a < b) ? L[a] * (sx[b] + L[b] * Mgt[b]) : 0.0;
            c->hh[a][b] = (a < b) ? L[a] * sy[b] : 0.0;
        }
    }

    c->b[0] = p[ARM_P_b1];      c->b[1] = p[ARM_P_b2];      c->b[2] = p[ARM_P_b3];
    c->tc[0] = p[ARM_P_tau_c1]; c->tc[1] = p[ARM_P_tau_c2]; c->tc[2] = p[ARM_P_tau_c3];
    c->vc = p[ARM_P_v_c];
    c->k[0] = p[ARM_P_k1];      c->k[1] = p[ARM_P_k2];      c->k[2] = p[ARM_P_k3];
    c->d[0] = p[ARM_P_d1];      c->d[1] = p[ARM_P_d2];      c->d[2] = p[ARM_P_d3];
    c->qrest[0] = p[ARM_P_q_rest1]; c->qrest[1] = p[ARM_P_q_rest2]; c->qrest[2] = p[ARM_P_q_rest3];
}

int arm_check_params(const double p[ARM_N_PARAMS], const char **why) {
    int j;

    /* Finite first, then positive, then non-negative: the order of ArmParams' checks, so
     * both name the same parameter when several are bad. Bounds: arm_params.h. */
    for (j = 0; j < ARM_N_PARAMS; j++) {
        if (!isfinite(p[j])) { *why = "must be finite"; return j; }
    }
    for (j = 0; j < ARM_N_PARAMS; j++) {
        if (arm_param_bound[j] == ARM_BOUND_POSITIVE && !(p[j] > 0.0)) { *why = "must be > 0"; return j; }
    }
    for (j = 0; j < ARM_N_PARAMS; j++) {
        if (arm_param_bound[j] == ARM_BOUND_NONNEG && !(p[j] >= 0.0)) { *why = "must be >= 0"; return j; }
    }
    *why = "";
    return -1;
}

int arm_derivatives(const ArmConst *c, const double x[ARM_NX], const double u[ARM_NU],
                    double xdot[ARM_NX]) {
    const double *q = x, *qd = x + 3;
    double th[3], thd[3], tau[3], rhs[3], D[3][3], Lc[3][3], y[3], thdd[3];
    int a, b, j;

    th[0] = q[0];           th[1] = th[0] + q[1];     th[2] = th[1] + q[2];
    thd[0] = qd[0];         thd[1] = thd[0] + qd[1];  thd[2] = thd[1] + qd[2];

    for (j = 0; j < 3; j++) {
        tau[j] = u[j] - c->b[j] * qd[j] - c->tc[j] * tanh(qd[j] / c->vc)
                 - c->k[j] * (q[j] - c->qrest[j]) - c->d[j] * qd[j];
    }
    /* Generalised forces in absolute angles: S^-T tau. */
    rhs[0] = tau[0] - tau[1];
    rhs[1] = tau[1] - tau[2];
    rhs[2] = tau[2];

    for (a = 0; a < 3; a++) D[a][a] = c->Dd[a];
    for (a = 0; a < 3; a++) {
        for (b = a + 1; b < 3; b++) {
            const double phi = th[b] - th[a], cp = cos(phi), sp = sin(phi);
            const double g = c->g[a][b], h = c->hh[a][b];
            D[a][b] = D[b][a] = g * cp - h * sp;
            /* c_a += dD_ab/dth_b thd_b^2 and c_b += dD_ba/dth_a thd_a^2 */
            rhs[a] -= (-g * sp - h * cp) * thd[b] * thd[b];
            rhs[b] -= (g * sp + h * cp) * thd[a] * thd[a];
        }
    }

    /* D is symmetric positive definite for any physical mass distribution: Cholesky. */
    Lc[0][0] = D[0][0];
    if (!(Lc[0][0] > 0.0)) return -1;
    Lc[0][0] = sqrt(Lc[0][0]);
    Lc[1][0] = D[1][0] / Lc[0][0];
    Lc[2][0] = D[2][0] / Lc[0][0];
    Lc[1][1] = D[1][1] - Lc[1][0] * Lc[1][0];
    if (!(Lc[1][1] > 0.0)) return -1;
    Lc[1][1] = sqrt(Lc[1][1]);
    Lc[2][1] = (D[2][1] - Lc[2][0] * Lc[1][0]) / Lc[1][1];
    Lc[2][2] = D[2][2] - Lc[2][0] * Lc[2][0] - Lc[2][1] * Lc[2][1];
    if (!(Lc[2][2] > 0.0)) return -1;
    Lc[2][2] = sqrt(Lc[2][2]);

    y[0] = rhs[0] / Lc[0][0];
    y[1] = (rhs[1] - Lc[1][0] * y[0]) / Lc[1][1];
    y[2] = (rhs[2] - Lc[2][0] * y[0] - Lc[2][1] * y[1]) / Lc[2][2];
    thdd[2] = y[2] / Lc[2][2];
    thdd[1] = (y[1] - Lc[2][1] * thdd[2]) / Lc[1][1];
    thdd[0] = (y[0] - Lc[1][0] * thdd[1] - Lc[2][0] * thdd[2]) / Lc[0][0];

    xdot[0] = qd[0];
    xdot[1] = qd[1];
    xdot[2] = qd[2];
    xdot[3] = thdd[0];
    xdot[4] = thdd[1] - thdd[0];
    xdot[5] = thdd[2] - thdd[1];
    return 0;
}

int arm_rk4(const ArmConst *c, double x[ARM_NX], const double u[ARM_NU], double h, long n) {
    double k1[ARM_NX], k2[ARM_NX], k3[ARM_NX], k4[ARM_NX], xt[ARM_NX];
    long s;
    int i;

    for (s = 0; s < n; s++) {
        if (arm_derivatives(c, x, u, k1)) return -1;
        for (i = 0; i < ARM_NX; i++) xt[i] = x[i] + 0.5 * h * k1[i];
        if (arm_derivatives(c, xt, u, k2)) return -1;
        for (i = 0; i < ARM_NX; i++) xt[i] = x[i] + 0.5 * h * k2[i];
        if (arm_derivatives(c, xt, u, k3)) return -1;
        for (i = 0; i < ARM_NX; i++) xt[i] = x[i] + h * k3[i];
        if (arm_derivatives(c, xt, u, k4)) return -1;
        for (i = 0; i < ARM_NX; i++) x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    return 0;
}

void arm_outputs(const ArmConst *c, const double x[ARM_NX], double y[ARM_NY]) {
    double th[3], thd[3], T;
    int a, b;

    th[0] = x[0];   th[1] = th[0] + x[1];   th[2] = th[1] + x[2];
    thd[0] = x[3];  thd[1] = thd[0] + x[4]; thd[2] = thd[1] + x[5];

    for (a = 0; a < 6; a++) y[a] = x[a];
    y[6] = c->L[0] * cos(th[0]) + c->L[1] * cos(th[1]) + c->L[2] * cos(th[2]);
    y[7] = c->L[0] * sin(th[0]) + c->L[1] * sin(th[1]) + c->L[2] * sin(th[2]);

    T = 0.0;
    for (a = 0; a < 3; a++) {
        T += 0.5 * c->Dd[a] * thd[a] * thd[a];
        for (b = a + 1; b < 3; b++) {
            const double phi = th[b] - th[a];
            T += (c->g[a][b] * cos(phi) - c->hh[a][b] * sin(phi)) * thd[a] * thd[b];
        }
    }
    y[8] = T;
}
