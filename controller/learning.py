"""Model learning between trials (the paper's Future Work): the model's uncertain
parameters re-identified by least squares from all trials measured so far, regularised
toward the nominal values (a Gaussian prior). HIL-OC still uses the model only for
derivatives along the measured trajectory.

A learner: `update(X, U)` adds one trial (the steps run) and re-estimates; `model` (and
`problem`, when the cost depends on the model; None otherwise) is what the next sweep uses;
`report()` the estimates, their standard deviations and the fit residual, one JSON-able
dict per trial (the session's `/model/params` channel).

- `ArmLearner`: the arm's inverse dynamics is linear in its base parameters
  (plants.arm.BASE_NAMES): u = Y(q, qd, qdd) theta. qd and qdd come from the measured
  angles alone: a zero-phase low-pass (none on clean angles, 2-8 Hz on encoder counts,
  `auto_cutoff`), then central differences (the alpha-beta velocity lags by 1/(2 pi f)
  and is not used); u passes through the same filter (parallel filtering, so the
  filter's own distortion cancels where the dynamics are linear). Identified: the 7
  inertial base parameters (rotor inertia is part of D_jj), viscous friction b_j + d_j,
  Coulomb friction tau_c_j, cable stiffness k_j (the cable relaxed at the prior's q_rest,
  the home pose), and the Coulomb velocity scale v_c by a grid search on the likelihood
  within a factor 4 of the prior's.
  Bounded (friction and stiffness >= 0, D_jj large enough for nonnegative inertias),
  weighted per joint by the residual's spread. The estimate maps back to the parameter
  table (`base_to_params`: masses and lengths stay at the prior's, the COMs, link and
  rotor inertias, friction and cables carry the estimate), so a learned model is a set of
  [model] parameter overrides (plants.params_file).
- `LinearLearner` (Section V): [Ad Bd] by least squares on x_{k+1} = Ad x_k + Bd u_k,
  regularised toward the model's; the continuous (A, B) by the matrix logarithm, and,
  given `rebuild(system) -> (problem, model)`, the controller's problem rebuilt with the
  learned system (its cost is discretised with the model).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.linalg import logm

from controller import lowpass
from controller.problem import ArmDiscreteModel, LinearModel
from plants.arm import BASE_NAMES, ArmModel
from plants.lti import LTISystem
from plants.params import ArmParams
from plants.params_file import save_params_file

# The parameters the arm learner estimates (BASE_NAMES without kq: q_rest stays the prior's).
ARM_THETA = BASE_NAMES[:16]
# Prior scales of parameters whose nominal value may be 0 (absolute, SI): a few per cent
# of the 0.2 N m torque limit at ~1 rad/s; the off-axis first moments a tenth of the on-axis.
ZERO_SCALES = {"visc": 0.01, "tau_c": 0.01, "k": 0.01}
# v_c by grid search within a factor 4 of the prior's: on quantised angles the residual
# prefers ever smoother friction (measured: v_c = 0.2 at the top of a 100x grid), which
# turns Coulomb friction into viscous
V_C_SPAN = 4.0
V_C_POINTS = 9
# The inertial base parameters (the rest, friction and cables near 0, have no relative
# scale) and how well the data must know them for the estimate to count as identified
INERTIAL = ("D11", "D22", "D33", "sx2", "sx3")
TRUST_REL_STD = 0.10
# A trial whose joints all stay within this range carries no usable excitation: a u = 0
# trial from where homing or a reset left the arm (a few counts off x0, drifting back on the
# cables) fitted sx2 = -0.11 +- 0.004 (true +0.11) and the next trial cost 46x its
# reference; 20 encoder counts, far above homing's tolerance, far below a task's motion.
MIN_EXCURSION = 20 * 2 * math.pi / 4096


# ---- the arm --------------------------------------------------------------------------

def low_pass(a: np.ndarray, dt: float, fc: float | None) -> np.ndarray:
    """Zero-phase 4th-order Butterworth low-pass at fc Hz along axis 0 (None: unfiltered)."""
    if fc is None:
        return a
    return lowpass.filtfilt(lowpass.butter_sos(4, fc, 1.0 / dt), a, min(len(a) - 1, int(3 / (fc * dt))))


def derivatives(q: np.ndarray, dt: float, fc: float | None):
    """(q, qd, qdd) at the sample times: low-passed, then central differences."""
    qs = low_pass(q, dt, fc)
    qd = np.gradient(qs, dt, axis=0)
    return qs, qd, np.gradient(qd, dt, axis=0)


def noise_level(q: np.ndarray) -> float:
    """Std of white noise on q, from fourth differences (var = 70 sigma^2 for white noise;
    a smooth trajectory at 1 kHz contributes ~1e-10 rad)."""
    if len(q) < 10:
        return 0.0
    d4 = np.diff(q, 4, axis=0)
    return float(np.sqrt(np.mean(d4 ** 2) / 70.0))


def auto_cutoff(sigma: float) -> float | None:
    """The low-pass corner for angles whose white noise is sigma (`noise_level`): none for
    clean angles. For an encoder it depends on how the motion samples the counts: a slow
    joint turns quantisation into a slow staircase (little white noise, sigma ~ 2e-4 rad on
    the arm's closed-loop trials), which biases the inertias unless the corner is low
    (measured: -7 % at 3 Hz, -40 % at 5 Hz); a fast one makes it white (sigma -> one count
    / sqrt(12) = 4.4e-4 rad), and a higher corner keeps more of the motion (measured on
    multi-sine trials: inertias within 3 % at 5-8 Hz, 20 % at 3 Hz)."""
    if sigma < 1e-7:
        return None
    return float(np.clip(3.0 * (sigma / 2.3e-4) ** 1.1, 2.0, 8.0))


def base_to_params(theta: np.ndarray, prior: ArmParams, v_c: float) -> tuple[ArmParams, list[str]]:
    """The parameter table's values that reproduce ARM_THETA `theta` (module docstring);
    also the names of any value clamped to stay physical."""
    p = prior
    L = np.array([p.l1, p.l2, p.l3])
    m = np.array([p.m1, p.m2, p.m3])
    tip = np.array([p.m_motor2, p.m_motor3, p.m_ee])
    mu = m + tip
    beyond = np.array([mu[1] + mu[2], mu[2], 0.0])
    t = dict(zip(ARM_THETA, theta))
    for name in ARM_THETA[7:]:           # bounded at 0 by the fit, up to its round-off
        t[name] = max(t[name], 0.0)
    # a link without mass of its own has no COM to move: its first moment stays the prior's
    massless = [f"sx{j + 1}" for j in (1, 2) if not m[j] > 0]
    c2x = (t["sx2"] - L[1] * (p.m_motor3 + mu[2])) / m[1] if m[1] > 0 else p.c2x
    c3x = (t["sx3"] - p.m_ee * L[2]) / m[2] if m[2] > 0 else p.c3x
    c2y = t["sy2"] / m[1] if m[1] > 0 else p.c2y
    c3y = t["sy3"] / m[2] if m[2] > 0 else p.c3y
    cx = np.array([p.c1x, c2x, c3x])
    cy = np.array([p.c1y, c2y, c3y])
    D = np.array([t["D11"], t["D22"], t["D33"]])
    ieff = D - L ** 2 * beyond - m * (cx ** 2 + cy ** 2) - tip * L ** 2
    clamped = [f"D{j + 1}{j + 1}" for j in range(3) if ieff[j] < 0] + massless
    ieff = np.maximum(ieff, 0.0)
    I_prior = np.array([p.I1, p.I2, p.I3])
    I = np.minimum(ieff, I_prior)
    rotor = ieff - I
    d_prior = np.array([p.d1, p.d2, p.d3])
    visc = np.array([t["visc1"], t["visc2"], t["visc3"]])
    d = np.minimum(d_prior, visc)
    b = visc - d
    vals = {"c2x": c2x, "c3x": c3x, "c2y": c2y, "c3y": c3y, "v_c": v_c}
    for j in range(3):
        vals.update({f"I{j + 1}": I[j], f"J_rotor{j + 1}": rotor[j], f"b{j + 1}": b[j], f"d{j + 1}": d[j],
                     f"tau_c{j + 1}": t[f"tau_c{j + 1}"], f"k{j + 1}": t[f"k{j + 1}"]})
    return p.with_values(**vals), clamped


def theta_of(model: ArmModel) -> np.ndarray:
    return model.base_parameters()[:16]


def prior_scales(theta0: np.ndarray) -> np.ndarray:
    t = dict(zip(ARM_THETA, theta0))
    out = []
    for name, v in t.items():
        if name.startswith(("visc", "tau_c", "k")):
            key = "visc" if name.startswith("visc") else "tau_c" if name.startswith("tau_c") else "k"
            out.append(max(abs(v), ZERO_SCALES[key]))
        elif name.startswith("sy"):
            out.append(max(abs(v), 0.1 * abs(t["sx" + name[2:]])))
        else:
            out.append(abs(v))
    return np.array(out)


class ArmLearner:
    """The arm's base parameters from measured trials (module docstring)."""

    def __init__(self, problem, model, prior_scale: float = 1.0, cutoff: float | None = None,
                 fit_v_c: bool = True):
        self.problem, self.prior_model = None, model      # the arm's cost does not depend on it
        self.dt, self.substeps = model.dt, model.substeps
        self.prior: ArmParams = model.model.params
        self.arm = model.model
        self.theta0 = theta_of(self.arm)
        self.sd0 = prior_scale * prior_scales(self.theta0)
        self.cutoff, self.fit_v_c = cutoff, fit_v_c   # cutoff None: from the noise level
        self.grid = (tuple(self.prior.v_c * np.geomspace(1 / V_C_SPAN, V_C_SPAN, V_C_POINTS)) if fit_v_c
                     else (self.prior.v_c,))
        k = len(ARM_THETA)
        # per v_c: normal equations of each joint's rows (weights come later)
        self.G = np.zeros((len(self.grid), 3, k, k))
        self.g = np.zeros((len(self.grid), 3, k))
        self.uu = np.zeros((len(self.grid), 3))
        self.rows = 0
        self.trials = 0
        self.corr = 1.0
        self.model = model
        self.params = self.prior
        self._make = lambda params: ArmDiscreteModel(ArmModel(params), self.dt, self.substeps)
        self._report: dict = {}

    def regressors(self, X: np.ndarray, U: np.ndarray):
        """Per v_c of the grid, (Y (M, 3, 16), u (M, 3)) from one trial's measured angles;
        None for a trial too short or that did not move the arm (MIN_EXCURSION)."""
        q = np.asarray(X, float)[:, :3]
        if len(U) < 200 or not np.ptp(q, axis=0).max() >= MIN_EXCURSION:
            return None
        fc = self.cutoff if self.cutoff is not None else auto_cutoff(noise_level(q))
        qs, qd, qdd = derivatives(q, self.dt, fc)
        # u_k holds over [t_k, t_k+1): at t_k the torque's centred average is (u_k-1 + u_k)/2;
        # then the same low-pass as the angles (parallel filtering)
        uc = np.empty((len(q), 3))
        uc[0], uc[-1] = U[0], U[-1]
        uc[1:-1] = 0.5 * (U[:-1] + U[1:])
        us = low_pass(uc, self.dt, fc)
        edge = 2 if fc is None else int(0.5 / (fc * self.dt))   # the filter's settling at the ends
        self.corr = max(self.corr, 1.0 if fc is None else 0.5 / (fc * self.dt))
        cut = slice(edge, len(q) - edge)
        x = np.concatenate([qs, qd], axis=1)[cut]
        out = []
        for v_c in self.grid:
            Y = self.arm.regressor(x, qdd[cut], v_c)
            Y[..., 13:16] += Y[..., 16:19] * self.arm.q_rest   # k (q - q_rest), q_rest known
            out.append((Y[..., :16], us[cut]))
        return out

    def update(self, X: np.ndarray, U: np.ndarray) -> None:
        data = self.regressors(X, U)
        self.trials += 1
        if data is None:
            self._report = {**self._make_report(None),
                            "skipped": f"trial {self.trials - 1}: too short, or no joint moved {MIN_EXCURSION:.3g} rad"}
            return
        for i, (Y, u) in enumerate(data):
            for r in range(3):
                self.G[i, r] += Y[:, r].T @ Y[:, r]
                self.g[i, r] += Y[:, r].T @ u[:, r]
                self.uu[i, r] += u[:, r] @ u[:, r]
        self.rows += len(data[0][1])
        self._estimate()

    def _solve(self, i: int, w: np.ndarray, lower: np.ndarray):
        """Weighted, regularised, bounded least squares for grid point i."""
        G = sum(w[r] ** 2 * self.G[i, r] for r in range(3))
        g = sum(w[r] ** 2 * self.g[i, r] for r in range(3))
        Pinv = np.diag(1.0 / self.sd0 ** 2)
        A = G + Pinv
        b = g + Pinv @ self.theta0
        R = np.linalg.cholesky(A).T          # A = R'R: min |R th - R^-T b|^2 is the same problem
        rhs = np.linalg.solve(R.T, b)
        upper = np.full(len(b), np.inf)
        from scipy.optimize import lsq_linear   # lazy: scipy.optimize is heavy at start-up
        res = lsq_linear(R, rhs, bounds=(lower, upper), method="bvls", tol=1e-12)
        th = res.x
        sse = [float(th @ self.G[i, r] @ th - 2 * th @ self.g[i, r] + self.uu[i, r]) for r in range(3)]
        return th, np.maximum(sse, 0.0), A

    def _lower(self) -> np.ndarray:
        lo = np.full(len(ARM_THETA), -np.inf)
        lo[7:] = 0.0                 # friction and stiffness
        lo[:3] = 1e-9
        return lo

    def _estimate(self) -> None:
        n = self.rows
        best = None
        for i in range(len(self.grid)):
            w = np.ones(3)
            th, sse, _ = self._solve(i, w, self._lower())
            # weights: each joint's residual spread (a torque-equation noise per joint), per
            # independent sample (the filtered residual is correlated over ~corr rows)
            sig = np.sqrt(np.maximum(sse / max(n, 1), 1e-24))
            w = 1.0 / (sig * math.sqrt(self.corr))
            lower = self._lower()
            th, sse, A = self._solve(i, w, lower)
            params, clamped = base_to_params(th, self.prior, self.grid[i])
            if any(c.startswith("D") for c in clamped):   # D_jj below what the masses allow: refit
                lo_D = theta_of(ArmModel(params))[:3]
                lower[:3] = np.maximum(lower[:3], lo_D * (1 + 1e-9))
                th, sse, A = self._solve(i, w, lower)
                params, clamped = base_to_params(th, self.prior, self.grid[i])
            score = float(np.sum(np.log(np.maximum(sse, 1e-300))))   # Gaussian likelihood
            if best is None or score < best[0]:
                best = (score, i, th, sse, A, params, clamped)
        _, i, th, sse, A, params, clamped = best
        model = self._make(params)
        why = model.problem_with_it()
        if why:   # an estimate no sweep could use: the last usable model stays
            self._report = {**self._make_report(None), "updated": False, "rejected": why}
            return
        self.theta, self.v_c, self.params = th, self.grid[i], params
        self.cov = np.linalg.inv(A)     # the posterior covariance
        self.residual_rms = np.sqrt(sse / max(n, 1))
        self.model = model
        self._report = self._make_report(clamped)

    def _make_report(self, clamped) -> dict:
        if clamped is None and not hasattr(self, "theta"):
            return {"trials": self.trials, "samples": self.rows, "updated": False}
        std = np.sqrt(np.diag(self.cov))
        rms_u = np.sqrt(self.uu[0] / max(self.rows, 1))
        return {"trials": self.trials, "samples": self.rows, "updated": clamped is not None,
                "base": {k: float(v) for k, v in zip(ARM_THETA, self.theta)},
                "base_std": {k: float(v) for k, v in zip(ARM_THETA, std)},
                "base_prior": {k: float(v) for k, v in zip(ARM_THETA, self.theta0)},
                "v_c": float(self.v_c),
                "params": self.overrides(),
                "residual_rms": [float(v) for v in self.residual_rms],
                "residual_rel": [float(a / b) if b > 0 else 0.0 for a, b in zip(self.residual_rms, rms_u)],
                "clamped": list(clamped or []), "trust": self.trust()}

    def trust(self) -> dict:
        """How far the data determine the estimate: each inertial base parameter's posterior
        std relative to its value. Identified when all are within TRUST_REL_STD; otherwise
        the estimate is mostly the prior plus noise (3 trials of 1 s, the first at u = 0:
        12-17 %; 6 trials of 4 s: 3-6 %), no better than the nominal model, which is itself
        up to 15 % off (D33)."""
        if not hasattr(self, "theta"):
            return {"identified": False, "why": "no trial excited the arm (no estimate)",
                    "limit": TRUST_REL_STD, "rel_std": {}}
        std = np.sqrt(np.diag(self.cov))
        rel = {k: float(sd / max(abs(v), 1e-12)) for k, v, sd in zip(ARM_THETA, self.theta, std)}
        worst = max(INERTIAL, key=rel.get)
        ok = rel[worst] <= TRUST_REL_STD
        why = "" if ok else (f"{worst} known to +-{rel[worst]:.0%} only (at most {TRUST_REL_STD:.0%}) "
                             f"from {self.trials} trials, {self.rows} samples")
        return {"identified": ok, "why": why, "limit": TRUST_REL_STD, "rel_std": rel}

    def overrides(self) -> dict[str, float]:
        """The learned model as parameter-table overrides of the prior (changed values only)."""
        now, was = self.params.as_dict(), self.prior.as_dict()
        return {k: v for k, v in now.items() if v != was[k]}

    def report(self) -> dict:
        return self._report

    def save(self, path: str | Path) -> None:
        r = self._report
        save_params_file(path, self.overrides(), trials=self.trials, samples=self.rows,
                         trust=self.trust(), residual_rms=r.get("residual_rms"), base=r.get("base"),
                         base_std=r.get("base_std"))


# ---- linear plants (Section V) -------------------------------------------------------------

class LinearLearner:
    """[Ad Bd] from x_{k+1} = Ad x_k + Bd u_k, regularised toward the model's (module docstring)."""

    def __init__(self, problem, model, dt: float | None = None, rebuild=None, prior_scale: float = 1.0):
        self.Ad0, self.Bd0 = np.array(model.Ad, float), np.array(model.Bd, float)
        self.n, self.m = self.Bd0.shape
        self.dt = problem.dt if dt is None else dt
        self.rebuild = rebuild
        self.theta0 = np.hstack([self.Ad0, self.Bd0])      # (n, n + m)
        self.sd0 = prior_scale * max(np.abs(self.theta0).max(), 1e-12)
        k = self.n + self.m
        self.ZZ = np.zeros((k, k))
        self.YZ = np.zeros((self.n, k))
        self.YY = 0.0
        self.rows = 0
        self.trials = 0
        self.model, self.problem = model, None
        self.theta = self.theta0.copy()
        self._LinearModel = LinearModel
        self._report: dict = {"trials": 0, "samples": 0, "updated": False}

    def update(self, X: np.ndarray, U: np.ndarray) -> None:
        X, U = np.asarray(X, float), np.asarray(U, float)
        Z = np.hstack([X[:-1], U])
        Y = X[1:]
        self.ZZ += Z.T @ Z
        self.YZ += Y.T @ Z
        self.YY += float(np.sum(Y * Y))
        self.rows += len(Z)
        self.trials += 1
        self._estimate()

    def _fit(self, lam: float) -> np.ndarray:
        k = self.n + self.m
        # ridge toward the prior: (YZ' + lam th0) (ZZ' + lam I)^-1, via the deviation
        D = self.YZ - self.theta0 @ self.ZZ
        return self.theta0 + np.linalg.lstsq(self.ZZ + lam * np.eye(k), D.T, rcond=1e-14)[0].T

    def _sse(self, th: np.ndarray) -> float:
        return float(self.YY - 2 * np.sum(th * self.YZ) + np.sum((th @ self.ZZ) * th))

    def _estimate(self) -> None:
        # lam = noise variance / prior variance, the noise estimated from the fit itself
        # (exact data: lam -> 0, the least-squares solution, the prior kept where unexcited)
        scale = max(np.trace(self.ZZ) / len(self.ZZ), 1e-300)
        lam = 1e-12 * scale
        for _ in range(3):
            th = self._fit(lam)
            dof = max(self.rows * self.n - th.size, 1)
            sigma2 = max(self._sse(th), 0.0) / dof
            lam = max(sigma2 / self.sd0 ** 2, 1e-12 * scale)
        self.theta, self.sigma2, self.lam = th, sigma2, lam
        Ad, Bd = th[:, :self.n], th[:, self.n:]
        self.model = self._LinearModel(Ad, Bd)
        if self.rebuild is not None:
            self.problem, self.model = self.rebuild(self.system())
        cov_row = sigma2 * np.linalg.pinv(self.ZZ + lam * np.eye(len(self.ZZ)))
        self._report = {"trials": self.trials, "samples": self.rows, "updated": True,
                        "residual_rms": math.sqrt(sigma2),
                        "theta_std_max": float(np.sqrt(np.max(np.diag(cov_row)))),
                        "change_from_prior": float(np.abs(th - self.theta0).max())}

    def system(self):
        """The continuous-time (A, B) of the estimate (matrix logarithm of the ZOH map)."""

        n, m = self.n, self.m
        M = np.eye(n + m)
        M[:n] = self.theta
        Lg = np.real(logm(M)) / self.dt
        return LTISystem(Lg[:n, :n], Lg[:n, n:])

    def report(self) -> dict:
        return self._report


def default_learner(problem, model, settings):
    """The learner for a model type (HILOC with `learning` and no learner given)."""
    if isinstance(model, ArmDiscreteModel):
        return ArmLearner(problem, model, prior_scale=settings.learn_prior)
    if isinstance(model, LinearModel):
        return LinearLearner(problem, model, prior_scale=settings.learn_prior)
    raise ValueError(f"learning: no learner for a model of type {type(model).__name__}")
