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


def stratified_systematic_resample(weights: np.ndarray, strata: np.ndarray, counts: np.ndarray, u: float) -> np.ndarray:
    """Systematic resampling within strata, in one pass: indices (counts.sum(),) int64.

    ``weights`` (N,) are normalised within each stratum (each stratum's weights sum to one),
    ``strata`` (N,) its stratum id in [0, S), ``counts`` (S,) how many draws each stratum gets
    (zero for a stratum without particles). Stratum s draws ``counts[s]`` indices of its own
    particles with positions (u + i) / counts[s], as ``systematic_resample`` of its weights
    would; the draws come out ordered by stratum, then by particle index.
    """
    strata = np.asarray(strata, dtype=np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    w = np.asarray(weights, dtype=float)
    if w.shape != strata.shape or w.ndim != 1:
        raise ValueError(f"weights {w.shape} and strata {strata.shape} must be equal 1-D shapes")
    if not 0.0 <= u < 1.0:
        raise ValueError(f"u must be in [0, 1), got {u}")
    size = np.bincount(strata, minlength=counts.size)
    if size.size != counts.size or np.any((counts > 0) & (size == 0)) or np.any(counts < 0):
        raise ValueError("every stratum with draws needs particles, and strata ids must be < len(counts)")
    order = np.argsort(strata, kind="stable")
    # Stratum rank r covers [r, r + 1) of the cumulative weight of the sorted particles.
    rank = np.cumsum(size > 0) - 1
    cw = np.cumsum(w[order])
    s = np.repeat(np.arange(counts.size), counts)
    first = np.cumsum(counts) - counts
    positions = rank[s] + (u + (np.arange(s.size) - first[s])) / counts[s]
    idx = np.searchsorted(cw, positions, side="right")
    # Rounding can leave a stratum's cumulative sum a hair below its last position: stay
    # inside the stratum, on its last particle with weight.
    end = np.cumsum(size)
    last = np.empty(counts.size, dtype=np.int64)
    positive = np.flatnonzero(w[order] > 0)
    last[size > 0] = positive[np.searchsorted(positive, end[size > 0], side="left") - 1]
    return order[np.minimum(idx, last[s])]


__all__ = ["effective_sample_size", "stratified_systematic_resample", "systematic_resample"]
