"""The hand model in compiled code: forward kinematics, projection, Jacobians, the pose increment.

====================================  ===================================================
kernel                                numpy reference (``tests/reference/``)
====================================  ===================================================
``forward_kinematics``                ``hand_model.forward_kinematics``
``project``                           ``hand_model.project_keypoints``
``jacobian`` (3D or projected,        ``hand_model.forward_kinematics_jacobian[_local]``,
local increment or raw quaternion)    ``hand_model.projected_jacobian[_local]``
``apply_increment``                   ``hand_model.apply_increment``
``pose_difference``                   ``tracking.pose_prior._pose_difference_1`` (one pair; it stays
                                      in production, where ``pose_difference`` of any other
                                      pair of 1-d poses runs it)
``pixels_of``                         one pose's ``project`` and ``jacobian`` (for the particle
                                      filter's per-problem loops)
====================================  ===================================================

``hand_model``'s wrappers (``forward_kinematics``, ``project_keypoints``, the Jacobians,
``apply_increment``) and ``pose_prior.pose_difference`` call these. The chain of one pose
(``chain``) is that of ``hand_model``'s module docstring.
"""

from __future__ import annotations

import math

import numpy as np

from handreplay.tracking.kernels.jit import jit
from handreplay.tracking.kernels.trig import sincos

_EPS = 1e-12  # rotations._EPS: the smallest quaternion norm divided by


@jit
def chain(p, E, L, T, tilted, X, W, want_axes, cs):
    """FK of one pose p (27,) into X (21, 3); finger joint axes into W (5, 4, 3) if ``want_axes``.

    cs (2, 20) is work space for the angles' cos and sin.
    The chain of ``hand_model``'s module docstring: R0 = A Rz(abduction) Rx(flex_base),
    R1 = R0 T1 Rx(flex_middle), R2 = R1 T2 Rx(flex_distal), bone k along -R_k e_y, all in
    the camera frame (the rest axes, bases and wrist rotated by the global rotation first).
    W holds the camera-frame axes [abduction, base, middle, distal flexion]. Returns
    (|q|, qw, qx, qy, qz) of the normalised quaternion.
    """
    sincos(p[7:], cs[0], cs[1])
    qn = math.sqrt(p[3] * p[3] + p[4] * p[4] + p[5] * p[5] + p[6] * p[6])
    w = p[3] / qn
    x = p[4] / qn
    y = p[5] / qn
    z = p[6] / qn
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r01 = 2.0 * (x * y - w * z)
    r02 = 2.0 * (x * z + w * y)
    r10 = 2.0 * (x * y + w * z)
    r11 = 1.0 - 2.0 * (x * x + z * z)
    r12 = 2.0 * (y * z - w * x)
    r20 = 2.0 * (x * z - w * y)
    r21 = 2.0 * (y * z + w * x)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    t0, t1, t2 = p[0], p[1], p[2]
    e = E[20]
    X[0, 0] = r00 * e[0] + r01 * e[1] + r02 * e[2] + t0
    X[0, 1] = r10 * e[0] + r11 * e[1] + r12 * e[2] + t1
    X[0, 2] = r20 * e[0] + r21 * e[1] + r22 * e[2] + t2
    for f in range(5):
        e = E[f]
        xx = r00 * e[0] + r01 * e[1] + r02 * e[2]
        xy = r10 * e[0] + r11 * e[1] + r12 * e[2]
        xz = r20 * e[0] + r21 * e[1] + r22 * e[2]
        e = E[5 + f]
        yx = r00 * e[0] + r01 * e[1] + r02 * e[2]
        yy = r10 * e[0] + r11 * e[1] + r12 * e[2]
        yz = r20 * e[0] + r21 * e[1] + r22 * e[2]
        e = E[10 + f]
        zx = r00 * e[0] + r01 * e[1] + r02 * e[2]
        zy = r10 * e[0] + r11 * e[1] + r12 * e[2]
        zz = r20 * e[0] + r21 * e[1] + r22 * e[2]
        e = E[15 + f]
        px = r00 * e[0] + r01 * e[1] + r02 * e[2] + t0
        py = r10 * e[0] + r11 * e[1] + r12 * e[2] + t1
        pz = r20 * e[0] + r21 * e[1] + r22 * e[2] + t2
        j = 1 + 4 * f
        X[j, 0] = px
        X[j, 1] = py
        X[j, 2] = pz
        # Abduction about z: x' = c x + s y, y' = c y - s x.
        c = cs[0, 4 * f]
        s = cs[1, 4 * f]
        nx, ny, nz = c * xx + s * yx, c * xy + s * yy, c * xz + s * yz
        yx, yy, yz = c * yx - s * xx, c * yy - s * xy, c * yz - s * xz
        xx, xy, xz = nx, ny, nz
        if want_axes:
            W[f, 0, 0] = zx
            W[f, 0, 1] = zy
            W[f, 0, 2] = zz
            W[f, 1, 0] = xx
            W[f, 1, 1] = xy
            W[f, 1, 2] = xz
        for k in range(3):
            if k > 0:
                if tilted:
                    # Columns of R T: axis_j = sum_i T[i, j] axis_i.
                    M = T[k - 1, f]
                    ax = M[0, 0] * xx + M[1, 0] * yx + M[2, 0] * zx
                    ay = M[0, 0] * xy + M[1, 0] * yy + M[2, 0] * zy
                    az = M[0, 0] * xz + M[1, 0] * yz + M[2, 0] * zz
                    bx = M[0, 1] * xx + M[1, 1] * yx + M[2, 1] * zx
                    by = M[0, 1] * xy + M[1, 1] * yy + M[2, 1] * zy
                    bz = M[0, 1] * xz + M[1, 1] * yz + M[2, 1] * zz
                    cx = M[0, 2] * xx + M[1, 2] * yx + M[2, 2] * zx
                    cy = M[0, 2] * xy + M[1, 2] * yy + M[2, 2] * zy
                    cz = M[0, 2] * xz + M[1, 2] * yz + M[2, 2] * zz
                    xx, xy, xz = ax, ay, az
                    yx, yy, yz = bx, by, bz
                    zx, zy, zz = cx, cy, cz
                if want_axes:
                    W[f, k + 1, 0] = xx
                    W[f, k + 1, 1] = xy
                    W[f, k + 1, 2] = xz
            # Flexion about x: y' = c y + s z, z' = c z - s y; the bone runs along -y'.
            c = cs[0, 4 * f + 1 + k]
            s = cs[1, 4 * f + 1 + k]
            ny, nyy, nyz = c * yx + s * zx, c * yy + s * zy, c * yz + s * zz
            zx, zy, zz = c * zx - s * yx, c * zy - s * yy, c * zz - s * yz
            yx, yy, yz = ny, nyy, nyz
            length = L[f, k]
            px -= length * yx
            py -= length * yy
            pz -= length * yz
            X[j + 1 + k, 0] = px
            X[j + 1 + k, 1] = py
            X[j + 1 + k, 2] = pz
    return qn, w, x, y, z


@jit
def forward_kinematics(poses, E, L, T, tilted, out):
    """Camera-frame joints out (N, 21, 3) of poses (N, 27)."""
    W = np.empty((5, 4, 3))
    cs = np.empty((2, 20))
    for n in range(poses.shape[0]):
        chain(poses[n], E, L, T, tilted, out[n], W, bool(False), cs)


@jit
def project(poses, E, L, T, tilted, cam, out):
    """Pixels out (N, 21, 2) of poses (N, 27): u = fx x / z + cx, v = fy y / z + cy."""
    X = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    cs = np.empty((2, 20))
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    for n in range(poses.shape[0]):
        chain(poses[n], E, L, T, tilted, X, W, bool(False), cs)
        o = out[n]
        for k in range(21):
            iz = 1.0 / X[k, 2]
            o[k, 0] = fx * X[k, 0] * iz + cx
            o[k, 1] = fy * X[k, 1] * iz + cy


@jit
def _column(J, k, c, dx, dy, dz, projected, fx, fy, u, v, iz):
    """Store d X_k / d param c (dx, dy, dz) in J[k, :, c], projected: d(u, v) = (fx dX - (u, v) dz) / z."""
    if projected:
        J[k, 0, c] = (fx * dx - u * dz) * iz
        J[k, 1, c] = (fy * dy - v * dz) * iz
    else:
        J[k, 0, c] = dx
        J[k, 1, c] = dy
        J[k, 2, c] = dz


@jit
def jacobian(poses, E, L, T, tilted, cam, raw_quaternion, projected, X_out, J_out):
    """Joints or pixels and their Jacobian of poses (N, 27).

    ``projected``: X_out (N, 21, 2) pixels and J_out (N, 21, 2, P); else X_out (N, 21, 3)
    joints and J_out (N, 21, 3, P). Columns: translation (3), rotation, 20 angles. Rotation:
    with ``raw_quaternion`` the 4 raw quaternion components (P = 27; FK depends on q / |q|,
    so ``J @ q = 0``), else a camera-frame rotation vector of ``apply_increment`` (P = 26).
    A small rotation omega moves X by omega x r, r = X - t; for the raw quaternion
    omega = (2 / |q|) [-v, w I + [v]x] dq. A revolute joint with unit axis w through p_j
    moves a downstream point p at w x (p - p_j): abduction and base flexion pivot at the
    finger's base, middle flexion at its second joint, distal flexion at its third.
    J_out must be zero on entry (the kernel writes only the non-zero entries).
    """
    X = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    cs = np.empty((2, 20))
    m = np.empty((4, 3))
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    a0 = 7 if raw_quaternion else 6
    nr = 4 if raw_quaternion else 3
    for n in range(poses.shape[0]):
        qn, w, x, y, z = chain(poses[n], E, L, T, tilted, X, W, bool(True), cs)
        J = J_out[n]
        Y = X_out[n]
        t0, t1, t2 = poses[n, 0], poses[n, 1], poses[n, 2]
        if raw_quaternion:
            s = 2.0 / qn
            m[0, 0], m[0, 1], m[0, 2] = -x * s, -y * s, -z * s
            m[1, 0], m[1, 1], m[1, 2] = w * s, z * s, -y * s
            m[2, 0], m[2, 1], m[2, 2] = -z * s, w * s, x * s
            m[3, 0], m[3, 1], m[3, 2] = y * s, -x * s, w * s
        for k in range(21):
            X0, X1, X2 = X[k, 0], X[k, 1], X[k, 2]
            iz = 1.0 / X2
            u = fx * X0 * iz
            v = fy * X1 * iz
            if projected:
                Y[k, 0] = u + cx
                Y[k, 1] = v + cy
            else:
                Y[k, 0] = X0
                Y[k, 1] = X1
                Y[k, 2] = X2
            _column(J, k, int(0), 1.0, 0.0, 0.0, projected, fx, fy, u, v, iz)
            _column(J, k, int(1), 0.0, 1.0, 0.0, projected, fx, fy, u, v, iz)
            _column(J, k, int(2), 0.0, 0.0, 1.0, projected, fx, fy, u, v, iz)
            rx, ry, rz = X0 - t0, X1 - t1, X2 - t2
            for c in range(nr):
                if raw_quaternion:
                    ox, oy, oz = m[c, 0], m[c, 1], m[c, 2]
                else:
                    ox, oy, oz = (1.0 if c == 0 else 0.0), (1.0 if c == 1 else 0.0), (1.0 if c == 2 else 0.0)
                _column(J, k, 3 + c, oy * rz - oz * ry, oz * rx - ox * rz, ox * ry - oy * rx, projected, fx, fy, u, v, iz)
        for f in range(5):
            b = 1 + 4 * f
            for k in range(1, 4):
                kk = b + k
                iz = 1.0 / X[kk, 2]
                u = fx * X[kk, 0] * iz
                v = fy * X[kk, 1] * iz
                for axis in range(4):
                    # Pivot: the base for abduction and base flexion, else the joint before it.
                    pivot = b if axis < 2 else b + axis - 1
                    if kk <= pivot:
                        continue
                    ox, oy, oz = W[f, axis, 0], W[f, axis, 1], W[f, axis, 2]
                    lx = X[kk, 0] - X[pivot, 0]
                    ly = X[kk, 1] - X[pivot, 1]
                    lz = X[kk, 2] - X[pivot, 2]
                    _column(J, kk, a0 + 4 * f + axis, oy * lz - oz * ly, oz * lx - ox * lz, ox * ly - oy * lx,
                            projected, fx, fy, u, v, iz)


@jit
def apply_increment(poses, delta, out):
    """out = poses moved by delta (N, 26): t += dt, q = exp(dr) * q (unit, qw >= 0), angles += d."""
    for n in range(poses.shape[0]):
        p = poses[n]
        d = delta[n]
        o = out[n]
        o[0] = p[0] + d[0]
        o[1] = p[1] + d[1]
        o[2] = p[2] + d[2]
        r0, r1, r2 = d[3], d[4], d[5]
        th = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        # sin(th / 2) / th, with its Taylor series near zero (rotations.rotvec_to_quat).
        s = 0.5 - th * th / 48.0 if th < 1e-6 else math.sin(0.5 * th) / th
        aw, ax, ay, az = math.cos(0.5 * th), r0 * s, r1 * s, r2 * s
        bw, bx, by, bz = p[3], p[4], p[5], p[6]
        qw = aw * bw - ax * bx - ay * by - az * bz
        qx = aw * bx + ax * bw + ay * bz - az * by
        qy = aw * by - ax * bz + ay * bw + az * bx
        qz = aw * bz + ax * by - ay * bx + az * bw
        nq = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), _EPS)
        sign = -1.0 if qw / nq < 0.0 else 1.0
        o[3] = sign * (qw / nq)
        o[4] = sign * (qx / nq)
        o[5] = sign * (qy / nq)
        o[6] = sign * (qz / nq)
        for i in range(20):
            o[7 + i] = p[7 + i] + d[6 + i]


@jit
def pose_difference(a, b, out):
    """The increment out (26,) with a = b (+) out (``pose_prior.pose_difference`` of one pair)."""
    aw, ax, ay, az = a[3], a[4], a[5], a[6]
    bw, bx, by, bz = b[3], b[4], b[5], b[6]
    w = aw * bw + ax * bx + ay * by + az * bz
    x = -aw * bx + ax * bw - ay * bz + az * by
    y = -aw * by + ax * bz + ay * bw - az * bx
    z = -aw * bz - ax * by + ay * bx + az * bw
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    s = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 * math.atan2(s, w) / s if s > 1e-9 else 2.0 / max(w, 1e-12)
    for i in range(3):
        out[i] = a[i] - b[i]
    out[3] = x * scale
    out[4] = y * scale
    out[5] = z * scale
    for i in range(20):
        out[6 + i] = a[7 + i] - b[7 + i]


@jit
def pixels_of(x, E, L, T, tilted, cam, want, pose, uv, J, Xk, W, cs):
    """Pixels uv (1, 21, 2) of one pose x (27,) and, with ``want``, their Jacobian J (1, 21, 2, 26) in the local
    increment (pose (1, 27), Xk (21, 3), W, cs: scratch)."""
    for c in range(27):
        pose[0, c] = x[c]
    if want:
        for i in range(21):
            for d in range(2):
                for c in range(26):
                    J[0, i, d, c] = 0.0
        jacobian(pose, E, L, T, tilted, cam, bool(False), bool(True), uv, J)
    else:
        chain(pose[0], E, L, T, tilted, Xk, W, bool(False), cs)
        fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
        for i in range(21):
            iz = 1.0 / Xk[i, 2]
            uv[0, i, 0] = fx * Xk[i, 0] * iz + cx
            uv[0, i, 1] = fy * Xk[i, 1] * iz + cy
