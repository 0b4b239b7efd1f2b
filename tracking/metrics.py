"""Per-keypoint errors of estimates against ground truth (pure numerics; definitions in docs/METRICS.md).

All functions take arrays with the keypoints on the second-to-last axis and return one
error per keypoint, so callers choose which keypoints (visible, occluded, all) to average.
"""

from __future__ import annotations

import numpy as np


def joint_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean distance (..., 21) between estimated and true 3D joints (..., 21, 3), in their unit."""
    return np.linalg.norm(np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float), axis=-1)


def wrist_aligned_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``joint_errors`` after moving both hands so their wrists (joint 0) coincide (..., 21).

    The wrist's own error is 0 by construction; what remains is the error of the hand's
    articulation and orientation, free of the depth ambiguity of a single camera.
    """
    estimate = np.asarray(estimate, dtype=float)
    truth = np.asarray(truth, dtype=float)
    return joint_errors(estimate - estimate[..., :1, :], truth - truth[..., :1, :])


def pixel_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance in pixels (..., 21) between estimated and reference keypoints (..., 21, 2)."""
    return np.linalg.norm(np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float), axis=-1)
