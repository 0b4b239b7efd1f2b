"""Rotation helpers, vectorised over any leading batch shape.

Quaternions are ``(w, x, y, z)``, scalar first, and rotate vectors actively:
``v' = q v q*`` equals ``quat_to_matrix(q) @ v``. Rotation vectors (axis times angle,
radians) follow Rodrigues' formula ``R = I + sin(t) [k]x + (1 - cos(t)) [k]x^2``.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]x`` (..., 3, 3) with ``[v]x @ u == v x u``."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) with a non-negative scalar part (one of the two signs)."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.maximum(n, _EPS)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4); normalises ``q`` first."""
    q = np.asarray(q, dtype=float)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[..., 0, 1] = 2.0 * (x * y - w * z)
    R[..., 0, 2] = 2.0 * (x * z + w * y)
    R[..., 1, 0] = 2.0 * (x * y + w * z)
    R[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[..., 1, 2] = 2.0 * (y * z - w * x)
    R[..., 2, 0] = 2.0 * (x * z - w * y)
    R[..., 2, 1] = 2.0 * (y * z + w * x)
    R[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), ``w >= 0``, of rotation matrices (..., 3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Four candidate (unnormalised) quaternions; pick the best-conditioned per matrix.
    cands = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                      R[..., 1, 0] - R[..., 0, 1]], -1),
            np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                      R[..., 0, 2] + R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22,
                      R[..., 1, 2] + R[..., 2, 1]], -1),
            np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                      1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    diag = np.stack([m00 + m11 + m22, m00, m11, m22], -1)
    k = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    return quat_normalize(q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (rotate by ``b`` first, then ``a``)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate ``(w, -x, -y, -z)``: the inverse rotation for unit quaternions."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def rotvec_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation vectors (..., 3)."""
    r = np.asarray(r, dtype=float)
    t = np.linalg.norm(r, axis=-1)
    half = 0.5 * t
    # sin(t/2)/t, with its Taylor series near zero.
    small = t < 1e-6
    s = np.where(small, 0.5 - t * t / 48.0, np.sin(half) / np.where(small, 1.0, t))
    return np.concatenate([np.cos(half)[..., None], r * s[..., None]], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), angle in [0, pi], of quaternions (..., 4) (normalised first)."""
    q = quat_normalize(q)
    w = np.clip(q[..., 0], -1.0, 1.0)
    v = q[..., 1:]
    sn = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(sn, w)
    small = sn < 1e-9
    scale = np.where(small, 2.0 / np.maximum(w, _EPS), angle / np.where(small, 1.0, sn))
    return v * scale[..., None]


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3), by Rodrigues' formula."""
    r = np.asarray(r, dtype=float)
    t = np.linalg.norm(r, axis=-1)
    small = t < 1e-6
    ts = np.where(small, 1.0, t)
    a = np.where(small, 1.0 - t * t / 6.0, np.sin(t) / ts)
    b = np.where(small, 0.5 - t * t / 24.0, (1.0 - np.cos(t)) / (ts * ts))
    K = skew(r)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3)."""
    return quat_to_rotvec(matrix_to_quat(R))


def rot_x(angle: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about +x by ``angle`` radians."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1] = c
    R[..., 1, 2] = -s
    R[..., 2, 1] = s
    R[..., 2, 2] = c
    return R


def rot_y(angle: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about +y by ``angle`` radians."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 1, 1] = 1.0
    R[..., 0, 0] = c
    R[..., 0, 2] = s
    R[..., 2, 0] = -s
    R[..., 2, 2] = c
    return R


def rot_z(angle: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about +z by ``angle`` radians."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 2, 2] = 1.0
    R[..., 0, 0] = c
    R[..., 0, 1] = -s
    R[..., 1, 0] = s
    R[..., 1, 1] = c
    return R


def quat_point_jacobian(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d(R(q / |q|) p) / dq for raw (unnormalised) quaternions: shape (..., 3, 4).

    With ``Q(q) = (w^2 - v.v) I + 2 v v^T + 2 w [v]x`` (so ``R = Q / |q|^2``):
    ``d(Rp)/dq = (d(Qp)/dq - 2 (Rp) q^T) / |q|^2``, where
    ``d(Qp)/dw = 2 (w p + v x p)`` and ``d(Qp)/dv = 2 ((v.p) I + v p^T - p v^T - w [p]x)``.
    ``q`` (..., 4) and ``p`` (..., 3) broadcast against each other.
    """
    q = np.asarray(q, dtype=float)
    p = np.asarray(p, dtype=float)
    batch = np.broadcast_shapes(q.shape[:-1], p.shape[:-1])
    q = np.broadcast_to(q, batch + (4,))
    p = np.broadcast_to(p, batch + (3,))
    n2 = np.sum(q * q, axis=-1)
    w = q[..., 0]
    v = q[..., 1:]
    vxp = np.cross(v, p)
    vp = np.sum(v * p, axis=-1)
    Rp = ((w * w - np.sum(v * v, axis=-1))[..., None] * p + 2.0 * vp[..., None] * v + 2.0 * w[..., None] * vxp) / n2[..., None]
    J = np.empty(q.shape[:-1] + (3, 4))
    J[..., :, 0] = 2.0 * (w[..., None] * p + vxp)
    Jv = 2.0 * (vp[..., None, None] * np.eye(3) + v[..., :, None] * p[..., None, :] - p[..., :, None] * v[..., None, :]
                - w[..., None, None] * skew(p))
    J[..., :, 1:] = Jv
    J -= 2.0 * Rp[..., :, None] * q[..., None, :]
    return J / n2[..., None, None]


def quat_from_z(v: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) [w, x, y, z] of the shortest rotation taking +z to the directions v (..., 3).

    q = normalise([1 + z.v, z x v]) for unit v; for v = -z (where that vanishes) a half turn about x.
    """
    v = np.asarray(v, dtype=float)
    v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)
    q = np.stack([1.0 + v[..., 2], -v[..., 1], v[..., 0], np.zeros(v.shape[:-1])], axis=-1)
    opposite = q[..., 0] < 1e-12
    q[opposite] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def left_jacobian(r: np.ndarray) -> np.ndarray:
    """Left Jacobians (..., 3, 3) of SO(3) at rotation vectors (..., 3): exp(r + h) = exp(J_l(r) h) exp(r) to first order.

    ``J_l = I + (1 - cos t) / t^2 K + (t - sin t) / t^3 K^2`` with ``K = [r]x``, ``t = |r|`` (Taylor series near 0).
    """
    r = np.asarray(r, dtype=float)
    t = np.linalg.norm(r, axis=-1)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t * t / 24.0, (1.0 - np.cos(t)) / (ts * ts))
    b = np.where(small, 1.0 / 6.0 - t * t / 120.0, (ts - np.sin(ts)) / (ts * ts * ts))
    K = skew(r)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)
