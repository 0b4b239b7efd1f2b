"""The motion models' key-frame tables in compiled code (``motion_model.MotionTables``).

====================================  ===================================================
kernel                                reference
====================================  ===================================================
``action_pose``                       ``MotionModel.pose`` (``tests/test_kernels.py``)
``segment``                           where a phase falls in the key frames (the particle
                                      filter's, the LM tracker's and the pose filter's kernels)
====================================  ===================================================
"""

from __future__ import annotations

from handreplay.tracking.kernels.jit import jit


@jit
def segment(n_frames, mu):
    """Where phase ``mu`` falls in a model of ``n_frames`` key frames (eq. 3.12's linear interpolation):
    the segment's first row j and the fraction t along it, the phase clipped to [0, 1]."""
    nf1 = n_frames - 1
    s = min(max(mu, 0.0), 1.0) * nf1
    j = min(int(s), nf1 - 1)
    return j, s - j


@jit
def action_pose(table, n_frames, F, mid, mu, a, out):
    """pose_k(mu, a) (eq. 3.12) of each row (mid, mu, a) into out (n, D), from stacked [mean | eigenposes]
    tables (K1 F, D (1 + q)) (``motion_model.MotionTables``): the segment's two ends contracted with
    [1, a] and interpolated linearly in the clipped phase."""
    D = out.shape[1]
    q1 = a.shape[1] + 1
    for i in range(mid.shape[0]):
        j, t = segment(n_frames[mid[i]], mu[i])
        r0 = table[mid[i] * F + j]
        r1 = table[mid[i] * F + j + 1]
        for d in range(D):
            y0 = r0[d * q1]
            y1 = r1[d * q1]
            for c in range(1, q1):
                y0 += r0[d * q1 + c] * a[i, c - 1]
                y1 += r1[d * q1 + c] * a[i, c - 1]
            out[i, d] = y0 + t * (y1 - y0)
