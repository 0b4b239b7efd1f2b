"""numpy reference of the keypoint likelihood's kernels (``tracking.kernels.likelihood`` through ``keypoint_fit``)."""

from __future__ import annotations

import numpy as np

from handreplay.tracking.keypoint_fit import DEFAULT_SIGMA_PX
from handreplay.tracking.tracker import Observation


def log_likelihood(keypoints: np.ndarray, observation: Observation, sigma_px: float = DEFAULT_SIGMA_PX) -> np.ndarray:
    """numpy reference of ``keypoint_fit.log_likelihood`` (and, of projected keypoints, of ``pose_log_likelihood``)."""
    d = keypoints - observation.keypoints
    e = np.einsum("...jk,...jk->...j", d, d) / (sigma_px * sigma_px)
    return -np.log1p(e) @ observation.confidence
