"""HIL-OC's backward sweep (controller.hiloc.DDPSweep.sweep) compiled with numba: the same
Riccati recursion step for step, in one call instead of 4000 Python iterations of small
numpy and LAPACK calls (measured on the arm, N = 4000: 190 ms of Python loop -> see
`hil bench session`). The Python loop stays the reference: tests compare the two on every
case they have (1e-10 relative).

The box QP of a step whose full step leaves the box is solved exactly by its KKT
conditions over the 3^m assignments of each control to its lower bound, free or its upper
bound (m = 3: 27 small solves); the Hessian is strictly positive definite there (the
sweep makes it so), so exactly one assignment satisfies them. numba compiles on first use
and caches the machine code beside this file (`cache=True`).
"""
from __future__ import annotations

import importlib.util

import numpy as np

# numba is imported on the first sweep, not with this module (0.3 s and 40 MB in every
# process that imports the controller); without it the Python reference runs
HAVE_NUMBA = importlib.util.find_spec("numba") is not None

MAX_M = 6                 # 3^m assignments: beyond this the reference loop is faster


def _modified_cholesky(A):
    """GMW81 as controller.boxqp.modified_cholesky (A symmetric, not PD)."""
    m = A.shape[0]
    eps = 2.220446049250313e-16
    gamma = 0.0
    xi = 0.0
    for i in range(m):
        gamma = max(gamma, abs(A[i, i]))
        for j in range(m):
            if i != j:
                xi = max(xi, abs(A[i, j]))
    beta2 = max(gamma, xi / np.sqrt(m * m - 1.0) if m > 1 else 0.0, eps)
    delta = eps * max(gamma + xi, 1.0)
    L = np.eye(m)
    d = np.zeros(m)
    C = np.zeros((m, m))
    for j in range(m):
        s = 0.0
        for t in range(j):
            s += d[t] * L[j, t] * L[j, t]
        C[j, j] = A[j, j] - s
        for i in range(j + 1, m):
            s = 0.0
            for t in range(j):
                s += d[t] * L[i, t] * L[j, t]
            C[i, j] = A[i, j] - s
        theta = 0.0
        for i in range(j + 1, m):
            theta = max(theta, abs(C[i, j]))
        d[j] = max(abs(C[j, j]), theta * theta / beta2, delta)
        for i in range(j + 1, m):
            L[i, j] = C[i, j] / d[j]
    return (L * d) @ L.T


def _is_pd(A) -> bool:
    """Cholesky succeeds (as LAPACK's potrf decides it)."""
    m = A.shape[0]
    L = np.zeros((m, m))
    for j in range(m):
        s = A[j, j]
        for t in range(j):
            s -= L[j, t] * L[j, t]
        if not s > 0.0:
            return False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, m):
            s = A[i, j]
            for t in range(j):
                s -= L[i, t] * L[j, t]
            L[i, j] = s / L[j, j]
    return True


def _box_qp(H, f, lo, hi):
    """argmin 1/2 z'Hz + f'z on lo <= z <= hi, H PD: the KKT point over all assignments."""
    m = f.shape[0]
    n_sets = 3 ** m
    best = np.empty(m)
    best_obj = np.inf
    z = np.empty(m)
    state = np.empty(m, np.int64)
    for code in range(n_sets):
        c = code
        nf = 0
        for i in range(m):
            state[i] = c % 3          # 0 lower, 1 free, 2 upper
            c //= 3
            if state[i] == 1:
                nf += 1
        for i in range(m):
            z[i] = lo[i] if state[i] == 0 else hi[i] if state[i] == 2 else 0.0
        if nf > 0:
            idx = np.empty(nf, np.int64)
            k = 0
            for i in range(m):
                if state[i] == 1:
                    idx[k] = i
                    k += 1
            Hff = np.empty((nf, nf))
            rhs = np.empty(nf)
            for a in range(nf):
                s = -f[idx[a]]
                for i in range(m):
                    if state[i] != 1:
                        s -= H[idx[a], i] * z[i]
                rhs[a] = s
                for b in range(nf):
                    Hff[a, b] = H[idx[a], idx[b]]
            zf = np.linalg.solve(Hff, rhs)
            ok = True
            for a in range(nf):
                if zf[a] < lo[idx[a]] or zf[a] > hi[idx[a]]:
                    ok = False
                z[idx[a]] = zf[a]
            if not ok:
                continue
        g = H @ z + f
        scale = 1e-12 * (1.0 + np.abs(g).max())
        ok = True
        for i in range(m):
            if (state[i] == 0 and g[i] < -scale) or (state[i] == 2 and g[i] > scale):
                ok = False
        if ok:
            obj = 0.5 * z @ (H @ z) + f @ z
            if obj < best_obj:
                best_obj = obj
                best[:] = z
    return best


def _sweep(L, lg, AB, ABt, phixx, phix, lb, ub, mu, rel):
    N = L.shape[0]
    n = phix.shape[0]
    m = L.shape[1] - n
    P = np.empty((N + 1, n, n))
    p = np.empty((N + 1, n))
    P[N] = phixx
    p[N] = phix
    H = np.empty((N, m, m))
    Qx_all = np.empty((N, n))
    Qxx_all = np.empty((N, n, n))
    qu_all = np.empty((N, m))
    qux_all = np.empty((N, m, n))
    quu_all = np.empty((N, m, m))
    dv0 = 0.0
    dv1 = 0.0
    status = 0
    for k in range(N - 1, -1, -1):
        Q = L[k] + (ABt[k] @ P[k + 1]) @ AB[k]
        q = lg[k] + ABt[k] @ p[k + 1]
        Qxx = Q[:n, :n].copy()
        Qux = Q[n:, :n].copy()
        Qx = q[:n].copy()
        Qu = q[n:].copy()
        S = Q[n:, n:]
        Quu = 0.5 * (S + S.T)
        if not _is_pd(Quu):
            Quu = _modified_cholesky(Quu)
        Hk = Quu + mu * np.eye(m) if mu > 0 else Quu.copy()
        if rel > 0:
            w, V = np.linalg.eigh(Hk)
            wmax = w[m - 1]
            for i in range(m):
                w[i] = max(w[i], rel * wmax)
            Hk = (V * w) @ V.T
        rhs = np.empty((m, n + 1))
        rhs[:, 0] = Qu
        rhs[:, 1:] = Qux
        sol = np.linalg.solve(Hk, rhs)
        du = np.ascontiguousarray(-sol[:, 0])
        lbk, ubk = lb[k], ub[k]
        inside = True
        for i in range(m):
            if du[i] < lbk[i] or du[i] > ubk[i]:
                inside = False
        if inside:
            Kf = np.ascontiguousarray(-sol[:, 1:])
        else:
            du = _box_qp(Hk, Qu, lbk, ubk)
            Kf = np.zeros((m, n))
            nf = 0
            free = np.zeros(m, np.bool_)
            for i in range(m):
                tol = 1e-9 * (ubk[i] - lbk[i])     # controller.hiloc.BOUND_TOL
                free[i] = du[i] > lbk[i] + tol and du[i] < ubk[i] - tol
                if free[i]:
                    nf += 1
            if nf > 0:
                idx = np.empty(nf, np.int64)
                c = 0
                for i in range(m):
                    if free[i]:
                        idx[c] = i
                        c += 1
                Hff = np.empty((nf, nf))
                R = np.empty((nf, n))
                for a in range(nf):
                    R[a] = Qux[idx[a]]
                    for b in range(nf):
                        Hff[a, b] = Hk[idx[a], idx[b]]
                Kff = np.linalg.solve(Hff, R)
                for a in range(nf):
                    Kf[idx[a]] = -Kff[a]
        dv0 += du @ Qu
        dv1 += 0.5 * du @ (Quu @ du)
        KfT = np.ascontiguousarray(Kf.T)
        QuxT = np.ascontiguousarray(Qux.T)
        KQ = KfT @ Quu
        Pk = Qxx + KQ @ Kf + KfT @ Qux + QuxT @ Kf
        P[k] = 0.5 * (Pk + Pk.T)
        p[k] = Qx + KQ @ du + KfT @ Qu + QuxT @ du
        H[k] = Hk
        Qx_all[k] = Qx
        Qxx_all[k] = Qxx
        qu_all[k] = Qu
        qux_all[k] = Qux
        quu_all[k] = Quu
    return P, p, H, Qx_all, Qxx_all, qu_all, qux_all, quu_all, dv0, dv1, status


_compiled = None


def sweep(*args):
    """`_sweep` compiled (numba, cached on disk), compiled or loaded on the first call."""
    global _compiled, _modified_cholesky, _is_pd, _box_qp
    if _compiled is None:
        from numba import njit
        _modified_cholesky = njit(cache=True)(_modified_cholesky)
        _is_pd = njit(cache=True)(_is_pd)
        _box_qp = njit(cache=True)(_box_qp)
        _compiled = njit(cache=True)(_sweep)
    return _compiled(*args)


def available(m: int) -> bool:
    return HAVE_NUMBA and m <= MAX_M


def needs_compile() -> bool:
    """True when the first sweep would compile the kernel (no numba cache beside this
    file yet): about 20 s once, which a caller may want to announce."""
    from pathlib import Path
    if not HAVE_NUMBA:
        return False
    return not any((Path(__file__).parent / "__pycache__").glob("sweep_kernel._sweep-*.nbi"))


def warm() -> None:
    """Compile (or load) the kernel for the types the sweep passes, on a tiny problem."""
    if not HAVE_NUMBA:
        return
    N, n, m = 2, 2, 1
    L = np.tile(np.eye(n + m), (N, 1, 1))
    AB = np.tile(np.eye(n, n + m), (N, 1, 1))
    sweep(L, np.zeros((N, n + m)), AB, np.ascontiguousarray(AB.transpose(0, 2, 1)), np.eye(n),
          np.zeros(n), -np.ones((N, m)), np.ones((N, m)), 0.0, 0.1)
