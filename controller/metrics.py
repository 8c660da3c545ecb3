"""Measures of a closed-loop trajectory that every bench applies to every method alike."""
from __future__ import annotations

import numpy as np

# A trajectory is unstable (diverged) when its state norm grows beyond this factor of
# its start, or it is not finite.
DIVERGENCE_FACTOR = 10.0


def growth(X: np.ndarray) -> float:
    """max_k |x_k| / |x_0| (inf for a non-finite trajectory or for growth from x_0 = 0)."""
    X = np.asarray(X, float)
    if X.ndim != 2 or len(X) == 0:
        raise ValueError(f"trajectory: expected states of shape (N+1, n), got {X.shape}")
    if not np.all(np.isfinite(X)):
        return float("inf")
    norms = np.linalg.norm(X, axis=1)
    if norms[0] == 0:
        return 1.0 if norms.max() == 0 else float("inf")
    return float(norms.max() / norms[0])


def diverged(X: np.ndarray, factor: float = DIVERGENCE_FACTOR) -> bool:
    """The one definition of "unstable": max_k |x_k| > factor |x_0|, or non-finite."""
    return growth(X) > factor
