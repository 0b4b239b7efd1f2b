"""Which finger postures are plausible: a Gaussian over each finger's four angles, learnt from training poses.

A 2D keypoint fit cannot always tell a finger's postures apart: a finger flexed at its MCP joint and
one hyperextended at the MCP and flexed further at the PIP project to nearly the same pixels (seen on
the demo with an estimated shape: the ring finger at MCP -23 deg, PIP 110 deg, within 1 px of every
keypoint, 50 mm from the truth). Such a posture is rare in real hands. ``FingerPrior`` scores each
finger f by its squared Mahalanobis distance under the training poses' Gaussian of its angles,

    d_f(theta) = (theta_f - mean_f)^T Sigma_f^-1 (theta_f - mean_f)        (4 angles a finger)

and flags it implausible above ``threshold_[f]``, the ``quantile`` of d_f over the training frames
(so that 1 training frame in 1000 would be flagged at the default 0.999). ``tracking.track_recovery``
restarts a doubted finger from its mean posture and scores the refit by ``penalty``; which fingers to doubt is
``tracking.finger_anatomy``'s test since issue 21, and this threshold's only while the grasps explain the
hand (alone it doubted every posture the grasps never showed, 90 % of STB's counting frames;
``TrackRecovery(implausible="prior")`` keeps it).

Which of two explanations of the same keypoints is likelier is the finger's density, and the training
frames are grasps (DexYCB 01-07 and the synthetic actions): counting, pointing or a flat hand lie far
outside them (on STB counting 90 % of the frames have a finger beyond the threshold, d_f up to 240, and
no training posture within 60-90 degrees). The Gaussian alone would charge such a posture d_f / 2, tens
of nats, against a keypoint cost of about one, so a grasp-like refit that fits worse would win. The
density is therefore a mixture: the Gaussian with weight 1 - ``broad_weight`` and a uniform density
over the finger's joint-limit box (every posture the hand model allows) with weight ``broad_weight``:

    penalty_f(theta) = -log((1 - w) N(theta_f; mean_f, Sigma_f) + w / V_f) + its value at mean_f

(V_f the box's volume). Near the training postures it is the Gaussian's d_f / 2; beyond them it
levels off at about log((1 - w) V_f / (w Z_f)) (Z_f the Gaussian's normaliser: 5-6 nats at w = 0.5),
so a posture the grasps never showed is not judged by how far from the grasps it is: the keypoints
decide. ``broad_weight`` 0 is the Gaussian alone.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from handreplay.tracking.hand_model import N_FINGER_ANGLES, POSE_LOWER, POSE_UPPER

BROAD_WEIGHT = 0.5
"""Share of the broad component (uniform over the joint-limit box) in each finger's density: chosen on STB
frames 0-299 (lm-free; 0, 0.5 and 0.99 measured, the choice changes little once ``posture_margin`` is 0)."""
_LOG_BOX = np.log(POSE_UPPER[7:] - POSE_LOWER[7:]).reshape(5, 4).sum(axis=1)
"""log volume of each finger's joint-limit box (radians^4)."""


class FingerPrior:
    """Per-finger Gaussian of the 20 finger angles and its mixture with a broad component (module docstring);
    sklearn-style: ``fit`` sets the ``_`` attributes. ``broad_weight`` is not stored in ``to_arrays`` (a setting
    of the density, not learnt): ``from_arrays`` takes it."""

    def __init__(self, quantile: float = 0.999, ridge: float = 1e-4, broad_weight: float = BROAD_WEIGHT) -> None:
        self.quantile = quantile
        self.ridge = ridge
        self.broad_weight = broad_weight

    def fit(self, angles: np.ndarray) -> FingerPrior:
        """Learn from training frames' finger angles (N, 20) (radians)."""
        A = np.asarray(angles, dtype=float)
        if A.ndim != 2 or A.shape[1] != N_FINGER_ANGLES or A.shape[0] < 10 or not np.all(np.isfinite(A)):
            raise ValueError(f"a finger prior needs at least 10 finite frames of {N_FINGER_ANGLES} angles, got {A.shape}")
        if not 0.5 <= self.quantile < 1.0:
            raise ValueError(f"quantile must be in [0.5, 1), got {self.quantile}")
        _check_weight(self.broad_weight)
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

    def penalty(self, angles: np.ndarray) -> np.ndarray:
        """(..., 5): each finger's negative log density under the mixture, 0 at the training mean."""
        d = self.distances(angles)
        eps = self.broad_weight
        if eps == 0.0:
            return 0.5 * d
        log_z = 2.0 * np.log(2.0 * np.pi) - 0.5 * np.linalg.slogdet(self.precision_)[1]
        grasp, broad = np.log1p(-eps) - log_z, np.log(eps) - _LOG_BOX
        return np.logaddexp(grasp, broad) - np.logaddexp(grasp - 0.5 * d, broad)

    def implausible(self, angles: np.ndarray) -> np.ndarray:
        """(..., 5) bool: fingers beyond their threshold."""
        return self.distances(angles) > self.threshold_

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"finger_mean": self.mean_.copy(), "finger_precision": self.precision_.copy(),
                "finger_threshold": self.threshold_.copy(),
                "finger_settings": np.array([self.quantile, self.ridge, float(self.n_frames_)])}

    @classmethod
    def from_arrays(cls, d: Mapping[str, np.ndarray], broad_weight: float = BROAD_WEIGHT) -> FingerPrior:
        """Inverse of ``to_arrays``; ``ValueError`` on missing, misshapen or non-finite arrays."""
        keys = ("finger_mean", "finger_precision", "finger_threshold", "finger_settings")
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"finger prior lacks {', '.join(missing)}")
        a = {k: np.asarray(d[k], dtype=float) for k in keys}
        shapes = {"finger_mean": (20,), "finger_precision": (5, 4, 4), "finger_threshold": (5,), "finger_settings": (3,)}
        if any(a[k].shape != s for k, s in shapes.items()) or not all(np.all(np.isfinite(v)) for v in a.values()):
            raise ValueError("finger prior arrays have the wrong shapes or are not finite")
        _check_weight(broad_weight)
        prior = cls(quantile=float(a["finger_settings"][0]), ridge=float(a["finger_settings"][1]), broad_weight=broad_weight)
        prior.mean_, prior.precision_, prior.threshold_ = a["finger_mean"], a["finger_precision"], a["finger_threshold"]
        prior.n_frames_ = int(a["finger_settings"][2])
        return prior


def _check_weight(weight: float) -> None:
    if not 0.0 <= weight < 1.0:
        raise ValueError(f"broad_weight must be in [0, 1), got {weight}")


__all__ = ["BROAD_WEIGHT", "FingerPrior"]
