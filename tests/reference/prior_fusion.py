"""numpy reference of the fusion's mixture regime (``tracking.kernels.pose_filter.mixture_regime`` through
``prior_fusion.PriorFusion._mixture``)."""

from __future__ import annotations

import numpy as np

from handreplay.tracking.hand_model import N_FINGER_ANGLES
from handreplay.tracking.pose_prior import Regime, mixture_of
from handreplay.tracking.prior_fusion import PriorFusion, _ActionTables


def marginals(tables: _ActionTables, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Means (K, 20) and covariances (K, 20, 20) of every action of ``tables`` at its phase (K,)."""
    s = np.clip(phases, 0.0, 1.0) * (tables.n_frames - 1)
    k = np.minimum(s.astype(np.int64), tables.n_frames - 2)
    t = (s - k)[:, None]
    r = np.arange(len(tables.n_frames))
    mean = (1.0 - t) * tables.mean[r, k] + t * tables.mean[r, k + 1]
    B = (1.0 - t[..., None]) * tables.E[r, k] + t[..., None] * tables.E[r, k + 1]
    C = B @ np.swapaxes(B, 1, 2)
    C[:, np.arange(N_FINGER_ANGLES), np.arange(N_FINGER_ANGLES)] += tables.sigma2[:, None]
    return mean, C


def mixture(fusion: PriorFusion, phase: np.ndarray, w: np.ndarray) -> Regime:
    """``fusion._mixture(phase, w)`` in numpy: the moment-matched mixture of the pooled prior (weight w[0])
    and the actions' marginals at ``phase`` (weights w[1:])."""
    assert fusion._tables is not None
    means, covs = marginals(fusion._tables, phase)
    pooled = fusion.prior.angles.regime()
    return mixture_of(np.vstack([pooled.mean[None], means]), np.concatenate([pooled.cov[None], covs]), w)
