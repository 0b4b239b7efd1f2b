"""Which finger postures are plausible: a Gaussian over each finger's four angles, learnt from training poses.

A 2D keypoint fit cannot always tell a finger's postures apart: a finger flexed at its MCP joint and
one hyperextended at the MCP and flexed further at the PIP project to nearly the same pixels (seen on
the demo with an estimated shape: the ring finger at MCP -23 deg, PIP 110 deg, within 1 px of every
keypoint, 50 mm from the truth). Such a posture is rare in real hands. ``FingerPrior`` scores each
finger f by its squared Mahalanobis distance under the training poses' Gaussian of its angles,

    d_f(theta) = (theta_f - mean_f)^T Sigma_f^-1 (theta_f - mean_f)        (4 angles a finger)

and flags it implausible above ``threshold_[f]``, the ``quantile`` of d_f over the training frames
(so that 1 training frame in 1000 would be flagged at the default 0.999). ``tracking.track_recovery`` uses
it to test the finger restarted from its mean posture.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from handreplay.tracking.hand_model import N_FINGER_ANGLES


class FingerPrior:
    """Per-finger Gaussian of the 20 finger angles (module docstring); sklearn-style: ``fit`` sets the ``_`` attributes."""

    def __init__(self, quantile: float = 0.999, ridge: float = 1e-4) -> None:
        self.quantile = quantile
        self.ridge = ridge

    def fit(self, angles: np.ndarray) -> FingerPrior:
        """Learn from training frames' finger angles (N, 20) (radians)."""
        A = np.asarray(angles, dtype=float)
        if A.ndim != 2 or A.shape[1] != N_FINGER_ANGLES or A.shape[0] < 10 or not np.all(np.isfinite(A)):
            raise ValueError(f"a finger prior needs at least 10 finite frames of {N_FINGER_ANGLES} angles, got {A.shape}")
        if not 0.5 <= self.quantile < 1.0:
            raise ValueError(f"quantile must be in [0.5, 1), got {self.quantile}")
        self.mean_ = A.mean(axis=0)
        blocks = np.stack([np.cov(A[:, 4 * f:4 * f + 4].T) + self.ridge * np.eye(4) for f in range(5)])
        self.precision_ = np.linalg.inv(blocks)
        self.threshold_ = np.quantile(self.distances(A), self.quantile, axis=0)
        self.n_frames_ = int(A.shape[0])
        return self

    def distances(self, angles: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance of each finger, (..., 5), of angles (..., 20)."""
        d = (np.asarray(angles, dtype=float) - self.mean_).reshape(*np.shape(angles)[:-1], 5, 4)
        return np.einsum("...fi,fij,...fj->...f", d, self.precision_, d)

    def implausible(self, angles: np.ndarray) -> np.ndarray:
        """(..., 5) bool: fingers beyond their threshold."""
        return self.distances(angles) > self.threshold_

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"finger_mean": self.mean_.copy(), "finger_precision": self.precision_.copy(),
                "finger_threshold": self.threshold_.copy(),
                "finger_settings": np.array([self.quantile, self.ridge, float(self.n_frames_)])}

    @classmethod
    def from_arrays(cls, d: Mapping[str, np.ndarray]) -> FingerPrior:
        """Inverse of ``to_arrays``; ``ValueError`` on missing, misshapen or non-finite arrays."""
        keys = ("finger_mean", "finger_precision", "finger_threshold", "finger_settings")
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"finger prior lacks {', '.join(missing)}")
        a = {k: np.asarray(d[k], dtype=float) for k in keys}
        shapes = {"finger_mean": (20,), "finger_precision": (5, 4, 4), "finger_threshold": (5,), "finger_settings": (3,)}
        if any(a[k].shape != s for k, s in shapes.items()) or not all(np.all(np.isfinite(v)) for v in a.values()):
            raise ValueError("finger prior arrays have the wrong shapes or are not finite")
        prior = cls(quantile=float(a["finger_settings"][0]), ridge=float(a["finger_settings"][1]))
        prior.mean_, prior.precision_, prior.threshold_ = a["finger_mean"], a["finger_precision"], a["finger_threshold"]
        prior.n_frames_ = int(a["finger_settings"][2])
        return prior


__all__ = ["FingerPrior"]
