"""The keypoint likelihood in compiled code (``keypoint_fit``'s robust Cauchy cost).

====================================  ===================================================
kernel                                numpy reference (``tests/reference/``)
====================================  ===================================================
``keypoint_errors``                   ``keypoint_fit.log_likelihood`` (its squared errors)
``project_log_likelihood``            ``keypoint_fit.log_likelihood(hand_model.project_keypoints(...))``
====================================  ===================================================
"""

from __future__ import annotations

import math

import numpy as np

from handreplay.tracking.kernels.hand import chain
from handreplay.tracking.kernels.jit import jit


@jit
def keypoint_errors(uv, z, conf, inv_s2, e_out):
    """Scaled squared errors e (N, 21) = |uv - z|^2 / s^2 and the robust cost sum_j c_j log(1 + e_j) (N,).

    Keypoints with confidence 0 get e = 0 (their pixels are ignored). ``log(1 + e)`` rather than
    ``log1p(e)``: libm's log1p costs three times as much here, and for e >= 0 the two differ by at
    most 1.1e-16 (the rounding of 1 + e), i.e. 2.3e-15 on a sum over 21 keypoints.
    """
    n_poses = uv.shape[0]
    cost = np.zeros(n_poses)
    for n in range(n_poses):
        total = 0.0
        for k in range(21):
            if conf[k] > 0.0:
                du = uv[n, k, 0] - z[k, 0]
                dv = uv[n, k, 1] - z[k, 1]
                e = (du * du + dv * dv) * inv_s2
                e_out[n, k] = e
                total += conf[k] * math.log(1.0 + e)
            else:
                e_out[n, k] = 0.0
        cost[n] = total
    return cost


@jit
def project_log_likelihood(poses, E, L, T, tilted, cam, z, conf, inv_s2):
    """-sum_j c_j log(1 + |u_j(x) - z_j|^2 / s^2) of poses (N, 27): FK, projection and likelihood in one pass."""
    X = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    cs = np.empty((2, 20))
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    out = np.empty(poses.shape[0])
    for n in range(poses.shape[0]):
        chain(poses[n], E, L, T, tilted, X, W, bool(False), cs)
        total = 0.0
        for k in range(21):
            if conf[k] > 0.0:
                iz = 1.0 / X[k, 2]
                du = fx * X[k, 0] * iz + cx - z[k, 0]
                dv = fy * X[k, 1] * iz + cy - z[k, 1]
                total += conf[k] * math.log(1.0 + (du * du + dv * dv) * inv_s2)
        out[n] = -total
    return out
