"""The zero-phase Butterworth low-pass of the model learning, without scipy.signal.

scipy.signal.sosfiltfilt(butter(order, fc, fs=..., output="sos"), x, padtype="odd") is
what this computes, and what the tests compare it with (1e-11 of the signal). It is ours because
importing scipy.signal costs 1.1 s in every process (it pulls in scipy.stats: 16 % of a
6-trial session, measured with py-spy), while the design is a few lines and the recursion
is one small loop, compiled with numba like the sweep (cached beside this file) and the
Python loop the reference.
"""
from __future__ import annotations

import math

import numpy as np

from controller.sweep_kernel import HAVE_NUMBA


def butter_sos(order: int, fc: float, fs: float) -> np.ndarray:
    """Second-order sections (order // 2, 6) of a digital Butterworth low-pass at fc Hz
    (order even): the analog prototype's poles, pre-warped, through the bilinear map; each
    section a conjugate pole pair over a double zero at z = -1, the gain in the first, the
    pairs nearest the unit circle last (as scipy's zpk2sos orders them)."""
    if order < 2 or order % 2 or not 0.0 < fc < fs / 2:
        raise ValueError(f"Butterworth order {order} at {fc} Hz (fs {fs} Hz): expected an even "
                         "order >= 2 and 0 < fc < fs/2")
    fs2 = 4.0                                   # the bilinear map at fs = 2 (normalised)
    warped = 4.0 * math.tan(math.pi * (2.0 * fc / fs) / 2.0)
    p = -np.exp(1j * math.pi * np.arange(-order + 1, order, 2) / (2 * order)) * warped
    pd = (fs2 + p) / (fs2 - p)
    k = warped ** order * float(np.real(1.0 / np.prod(fs2 - p)))
    upper = sorted((z for z in pd if z.imag > 0), key=lambda z: abs(z))   # one of each pair
    sos = np.zeros((order // 2, 6))
    for i, z in enumerate(upper):
        sos[i] = (1.0, 2.0, 1.0, 1.0, -2.0 * z.real, abs(z) ** 2)
    sos[0, :3] *= k
    return sos


def sos_zi(sos: np.ndarray) -> np.ndarray:
    """Initial states (n_sections, 2) for a unit step's steady state (scipy's sosfilt_zi):
    per section the 2 x 2 solve of lfilter_zi, scaled by the DC gain of the sections before."""
    zi = np.empty((len(sos), 2))
    scale = 1.0
    for s, (b0, b1, b2, _, a1, a2) in enumerate(sos):
        # (I - companion(a)^T) zi = b[1:] - a[1:] b0
        r0, r1 = b1 - a1 * b0, b2 - a2 * b0
        z0 = (r0 + r1) / (1.0 + a1 + a2)
        z1 = r1 - a2 * z0
        zi[s] = (scale * z0, scale * z1)
        scale *= (b0 + b1 + b2) / (1.0 + a1 + a2)
    return zi


def _sosfilt(sos, x, z):
    """Direct form II transposed, every column of x (M, c) in place; z (S, 2, c) the states."""
    M, c = x.shape
    for s in range(sos.shape[0]):
        b0, b1, b2, a1, a2 = sos[s, 0], sos[s, 1], sos[s, 2], sos[s, 4], sos[s, 5]
        for j in range(c):
            z0, z1 = z[s, 0, j], z[s, 1, j]
            for i in range(M):
                xi = x[i, j]
                y = b0 * xi + z0
                z0 = b1 * xi - a1 * y + z1
                z1 = b2 * xi - a2 * y
                x[i, j] = y


_compiled = None


def _filter(sos, x, z) -> None:
    global _compiled
    if not HAVE_NUMBA:
        _sosfilt(sos, x, z)
        return
    if _compiled is None:
        from numba import njit
        _compiled = njit(cache=True)(_sosfilt)
    _compiled(sos, x, z)


def filtfilt(sos: np.ndarray, a: np.ndarray, padlen: int, compiled: bool = True) -> np.ndarray:
    """Forward and backward through the sections along axis 0, odd extension by padlen
    samples at both ends, each pass started in the steady state of its first sample."""
    a = np.asarray(a, float)
    flat = a.reshape(len(a), -1)
    if not 0 <= padlen < len(a):
        raise ValueError(f"padlen {padlen}: expected 0 <= padlen < {len(a)} samples")
    if padlen:
        ext = np.concatenate([2 * flat[0] - flat[padlen:0:-1], flat,
                              2 * flat[-1] - flat[-2:-padlen - 2:-1]])
    else:
        ext = flat.copy()
    zi = sos_zi(sos)[:, :, None]
    run = _filter if compiled else _sosfilt
    run(sos, ext, zi * ext[0])
    ext = np.ascontiguousarray(ext[::-1])
    run(sos, ext, zi * ext[0])
    out = ext[::-1][padlen:len(ext) - padlen]
    return np.ascontiguousarray(out).reshape(a.shape)
