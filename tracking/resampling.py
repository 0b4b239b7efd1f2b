"""Systematic resampling and the effective sample size of a particle filter's weights.

Systematic resampling (Kitagawa 1996; Douc, Cappé & Moulines 2005) draws ``n`` indices
from normalised weights w with a single uniform u in [0, 1):

    positions_i = (u + i) / n,   index_i = min{ j : sum_{k <= j} w_k > positions_i }

so particle j is copied either floor(n w_j) or ceil(n w_j) times. The caller draws u from
its ``numpy.random.Generator``; nothing here touches numpy's global random state.
"""

from __future__ import annotations

import numpy as np

_SUM_TOL = 1e-9


def _check_weights(weights: np.ndarray) -> np.ndarray:
    w = np.asarray(weights, dtype=float)
    if w.ndim != 1 or w.size == 0:
        raise ValueError(f"weights must be a non-empty 1-D array, got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and non-negative")
    if abs(w.sum() - 1.0) > _SUM_TOL:
        raise ValueError(f"weights must sum to one, got {w.sum()!r}")
    return w


def effective_sample_size(weights: np.ndarray) -> float:
    """ESS = 1 / sum_i w_i^2 of normalised weights (N for uniform weights, 1 for a single particle)."""
    w = _check_weights(weights)
    return float(1.0 / np.dot(w, w))


def systematic_resample(weights: np.ndarray, u: float, n: int | None = None) -> np.ndarray:
    """Indices (n,) int64 drawn systematically from normalised ``weights`` with offset ``u`` in [0, 1).

    ``n`` defaults to the number of weights. With ``n`` the default this matches
    ``filterpy.monte_carlo.systematic_resample`` given the same u (filterpy draws u itself).
    """
    w = _check_weights(weights)
    if not 0.0 <= u < 1.0:
        raise ValueError(f"u must be in [0, 1), got {u}")
    n = w.size if n is None else int(n)
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    positions = (u + np.arange(n)) / n
    idx = np.searchsorted(np.cumsum(w), positions, side="right")
    # Rounding can leave the cumulative sum a hair below the last position: take the last
    # particle with weight rather than run off the end.
    return np.minimum(idx, np.flatnonzero(w)[-1])


__all__ = ["effective_sample_size", "systematic_resample"]
