"""Compiled (numba) kernels: the hand model, the keypoint likelihood, the LM core's algebra, the particle filter's
step, the pose prior's filter.

Each kernel is the compiled twin of a numpy reference, which stays the definition and the
test oracle (``tests/test_kernels.py`` compares every kernel with it over shapes with and
without joint tilts):

====================================  ===================================================
kernel                                numpy reference
====================================  ===================================================
``forward_kinematics``                ``hand_model.forward_kinematics_numpy``
``project``                           ``hand_model.project_keypoints_numpy``
``jacobian`` (3D or projected,        ``hand_model.forward_kinematics_jacobian[_local]_numpy``,
local increment or raw quaternion)    ``hand_model.projected_jacobian[_local]_numpy``
``apply_increment``                   ``hand_model.apply_increment_numpy``
``keypoint_errors``                   ``keypoint_fit.log_likelihood_numpy`` (its squared errors)
``project_log_likelihood``            ``keypoint_fit.log_likelihood_numpy(project_keypoints(...))``
``damped_step``, ``normal_equations``  numpy's ``linalg.solve`` and ``einsum`` (the LM core's algebra)
``model_log_mass``, ``action_pose``,   the particle filter's per-model log-sum-exp, ``MotionModel.pose``
``pf_dynamics``                       and its dynamics as numpy code (``tests/test_kernels.py``)
``filter_predict``, ``filter_update``, ``angle_prior.PoseFilter.predict_numpy``, ``_update_numpy``,
``filter_gate``                       ``gate_numpy`` (the pose prior's Kalman filter)
``gauss_markov_transition``           ``angle_prior.GaussMarkov.transition_numpy``
``effective_parameters``              ``angle_prior.effective_parameters_numpy`` (``VarianceFactor``)
``pose_difference``                   ``angle_prior._pose_difference_1`` (one pair)
``pf_refine_terms``, ``pf_refine``    ``particle_filter.refine_numpy`` (the refinement for the pose prior: its
                                      objective, and its Gauss-Newton solve by ``levenberg_marquardt``)
``mixture_regime``                    ``prior_fusion.PriorFusion._mixture_numpy`` (``_ActionTables.marginals``
                                      and ``angle_prior.mixture_of``)
====================================  ===================================================

The numpy versions batch over poses with elementwise array operations; these loop over
poses and joints in compiled code, so that a call on a handful of poses (a tracker's model
means, one pose in an optimiser's callback) costs microseconds instead of the ~100 numpy
calls of the reference, and a call on 1000 particles does one pass over memory. Results
agree with the references to rounding (a few 1e-16 m; the references use the half-angle
tangent for cos and sin).

The kernels take the shape's constants as arrays (``hand_model._Kinematics``: ``E`` (21, 3)
rest axes, bases and wrist; ``L`` (5, 3) bone lengths; ``T`` (2, 5, 3, 3) joint tilts and
whether any is non-zero) and the camera as ``(fx, fy, cx, cy)``; the wrappers in
``hand_model`` and ``keypoint_fit`` convert and check arguments. Pure numerics: no I/O.

Compilation: numba compiles each kernel on its first call (seconds) and caches the machine
code on disk (``cache=True``): in the ``__pycache__`` folder beside this file when that is
writable, else (a read-only site-packages) in numba's user-wide cache folder
(``$XDG_CACHE_HOME/numba``, by default ``~/.cache/numba``); ``NUMBA_CACHE_DIR`` overrides
both. A later process loads a kernel from the cache in milliseconds. Where no cache folder
is writable at all, each process compiles the kernels it uses (``tests/test_kernels.py``
runs both cases). Nothing is compiled at import, and ``hand_model`` imports this module
(and numba) on the first kernel call: a process that never computes kinematics never pays
for numba.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_EPS = 1e-12  # rotations._EPS: the smallest quaternion norm divided by


def _jit(fn):
    """``numba.njit(cache=True)``; without a usable cache folder, compiled in every process.

    numba raises RuntimeError at decoration when no cache location is writable (neither the
    ``__pycache__`` beside this file, nor numba's user-wide cache folder, nor
    ``NUMBA_CACHE_DIR``); the kernel then still works, compiled on first use in each process.
    ``error_model="numpy"``: a division by zero gives inf or nan as in numpy, not an exception.
    """
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError:
        return numba.njit(cache=False, nogil=True, error_model="numpy")(fn)


# --------------------------------------------------------------------------- cos and sin

# fdlibm's kernels (__kernel_sin, __kernel_cos: minimax polynomials on [-pi/4, pi/4], error
# below 1 ulp) after a Cody-Waite reduction by pi/2 in three parts: within 1 ulp of libm for
# |x| < 1000 (tests/test_kernels.py), libm beyond.
# Written without calls or data-dependent branches, the loop over a pose's 20 angles compiles
# to SIMD code: libm's scalar cos and sin took two thirds of FK + projection.
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_PIO2_1, _PIO2_2, _PIO2_2T = 1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624879595063154e-21
_INVPIO2 = 6.36619772367581382433e-01
_REDUCE_MAX = 1.0e3  # beyond this |x| the reduction's rounding reaches 2 ulp: libm takes over


@_jit
def _sincos(a, c, s):
    """c, s = cos(a), sin(a) for a 1-d array (within 1 ulp of libm)."""
    n = a.shape[0]
    for i in range(n):
        x = a[i]
        k = math.floor(x * _INVPIO2 + 0.5)
        r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_2T
        z = r * r
        sn = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
        hz = 0.5 * z
        w = 1.0 - hz
        cn = w + (((1.0 - w) - hz) + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))))
        q = k - 4.0 * math.floor(k * 0.25)  # quadrant 0..3
        odd = q == 1.0 or q == 3.0
        bc = sn if odd else cn
        bs = cn if odd else sn
        c[i] = -bc if (q == 1.0 or q == 2.0) else bc
        s[i] = -bs if q >= 2.0 else bs
    for i in range(n):
        if not abs(a[i]) < _REDUCE_MAX:  # also inf and nan: libm gives nan
            c[i] = math.cos(a[i])
            s[i] = math.sin(a[i])


# --------------------------------------------------------------------------- one pose


@_jit
def _chain(p, E, L, T, tilted, X, W, want_axes, cs):
    """FK of one pose p (27,) into X (21, 3); finger joint axes into W (5, 4, 3) if ``want_axes``.

    cs (2, 20) is work space for the angles' cos and sin.
    The chain of ``hand_model``'s module docstring: R0 = A Rz(abduction) Rx(flex_base),
    R1 = R0 T1 Rx(flex_middle), R2 = R1 T2 Rx(flex_distal), bone k along -R_k e_y, all in
    the camera frame (the rest axes, bases and wrist rotated by the global rotation first).
    W holds the camera-frame axes [abduction, base, middle, distal flexion]. Returns
    (|q|, qw, qx, qy, qz) of the normalised quaternion.
    """
    _sincos(p[7:], cs[0], cs[1])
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


# --------------------------------------------------------------------------- batches


@_jit
def forward_kinematics(poses, E, L, T, tilted, out):
    """Camera-frame joints out (N, 21, 3) of poses (N, 27)."""
    W = np.empty((5, 4, 3))
    cs = np.empty((2, 20))
    for n in range(poses.shape[0]):
        _chain(poses[n], E, L, T, tilted, out[n], W, False, cs)


@_jit
def project(poses, E, L, T, tilted, cam, out):
    """Pixels out (N, 21, 2) of poses (N, 27): u = fx x / z + cx, v = fy y / z + cy."""
    X = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    cs = np.empty((2, 20))
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    for n in range(poses.shape[0]):
        _chain(poses[n], E, L, T, tilted, X, W, False, cs)
        o = out[n]
        for k in range(21):
            iz = 1.0 / X[k, 2]
            o[k, 0] = fx * X[k, 0] * iz + cx
            o[k, 1] = fy * X[k, 1] * iz + cy


@_jit
def _column(J, k, c, dx, dy, dz, projected, fx, fy, u, v, iz):
    """Store d X_k / d param c (dx, dy, dz) in J[k, :, c], projected: d(u, v) = (fx dX - (u, v) dz) / z."""
    if projected:
        J[k, 0, c] = (fx * dx - u * dz) * iz
        J[k, 1, c] = (fy * dy - v * dz) * iz
    else:
        J[k, 0, c] = dx
        J[k, 1, c] = dy
        J[k, 2, c] = dz


@_jit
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
        qn, w, x, y, z = _chain(poses[n], E, L, T, tilted, X, W, True, cs)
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
            _column(J, k, 0, 1.0, 0.0, 0.0, projected, fx, fy, u, v, iz)
            _column(J, k, 1, 0.0, 1.0, 0.0, projected, fx, fy, u, v, iz)
            _column(J, k, 2, 0.0, 0.0, 1.0, projected, fx, fy, u, v, iz)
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


@_jit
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


@_jit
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


@_jit
def project_log_likelihood(poses, E, L, T, tilted, cam, z, conf, inv_s2):
    """-sum_j c_j log(1 + |u_j(x) - z_j|^2 / s^2) of poses (N, 27): FK, projection and likelihood in one pass."""
    X = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    cs = np.empty((2, 20))
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    out = np.empty(poses.shape[0])
    for n in range(poses.shape[0]):
        _chain(poses[n], E, L, T, tilted, X, W, False, cs)
        total = 0.0
        for k in range(21):
            if conf[k] > 0.0:
                iz = 1.0 / X[k, 2]
                du = fx * X[k, 0] * iz + cx - z[k, 0]
                dv = fy * X[k, 1] * iz + cy - z[k, 1]
                total += conf[k] * math.log(1.0 + (du * du + dv * dv) * inv_s2)
        out[n] = -total
    return out


# --------------------------------------------------------------------------- least squares


@_jit
def damped_step(H, g, mu, free, scale, out):
    """Levenberg-Marquardt steps out (n, p): (H + mu D) delta = -g on the free variables, per problem.

    H (n, p, p) symmetric positive semi-definite, g (n, p), mu (n,), free (n, p) bool, scale (n, p)
    the damping's diagonal D (``levenberg_marquardt.Damping``); fixed variables get delta = 0.
    Solved by Cholesky (the damped matrix is positive definite); a problem whose matrix is not
    (damping 0 on a singular H) gets NaN steps, which no cost accepts.
    """
    n, p = g.shape
    A = np.empty((p, p))
    y = np.empty(p)
    for k in range(n):
        for i in range(p):
            for j in range(p):
                A[i, j] = H[k, i, j] if (free[k, i] and free[k, j]) else 0.0
            A[i, i] = H[k, i, i] + mu[k] * scale[k, i] if free[k, i] else 1.0
        ok = True
        # Cholesky A = L L^T in the lower triangle.
        for j in range(p):
            d = A[j, j]
            for m in range(j):
                d -= A[j, m] * A[j, m]
            if not d > 0.0:
                ok = False
                break
            d = math.sqrt(d)
            A[j, j] = d
            for i in range(j + 1, p):
                v = A[i, j]
                for m in range(j):
                    v -= A[i, m] * A[j, m]
                A[i, j] = v / d
        if not ok:
            for i in range(p):
                out[k, i] = math.nan
            continue
        for i in range(p):
            v = -g[k, i] if free[k, i] else 0.0
            for m in range(i):
                v -= A[i, m] * y[m]
            y[i] = v / A[i, i]
        for i in range(p - 1, -1, -1):
            v = y[i]
            for m in range(i + 1, p):
                v -= A[m, i] * out[k, m]
            out[k, i] = v / A[i, i]


# --------------------------------------------------------------------------- particle filter


@_jit
def model_log_mass(logw, mid, n_models, wn_out):
    """Per model m: log sum of exp(logw) over its particles (-inf without any), (n_models,); and each
    particle's weight normalised within its model, wn_out (N,) (``ParticleFilter._per_model``)."""
    n = logw.shape[0]
    mx = np.full(n_models, -np.inf)
    for i in range(n):
        if logw[i] > mx[mid[i]]:
            mx[mid[i]] = logw[i]
    s = np.zeros(n_models)
    for i in range(n):
        m = mid[i]
        v = math.exp(logw[i] - mx[m]) if mx[m] > -np.inf else math.nan
        wn_out[i] = v
        s[m] += v
    out = np.empty(n_models)
    for m in range(n_models):
        out[m] = mx[m] + math.log(s[m]) if s[m] > 0.0 else -np.inf
    for i in range(n):
        wn_out[i] /= s[mid[i]]
    return out


@_jit
def _segment(n_frames, mu):
    """Where phase ``mu`` falls in a model of ``n_frames`` key frames (eq. 3.12's linear interpolation):
    the segment's first row j and the fraction t along it, the phase clipped to [0, 1]."""
    nf1 = n_frames - 1
    s = min(max(mu, 0.0), 1.0) * nf1
    j = min(int(s), nf1 - 1)
    return j, s - j


@_jit
def action_pose(table, n_frames, F, mid, mu, a, out):
    """pose_k(mu, a) (eq. 3.12) of each row (mid, mu, a) into out (n, D), from stacked [mean | eigenposes]
    tables (K1 F, D (1 + q)) (``motion_model.MotionTables``): the segment's two ends contracted with
    [1, a] and interpolated linearly in the clipped phase."""
    D = out.shape[1]
    q1 = a.shape[1] + 1
    for i in range(mid.shape[0]):
        j, t = _segment(n_frames[mid[i]], mu[i])
        r0 = table[mid[i] * F + j]
        r1 = table[mid[i] * F + j + 1]
        for d in range(D):
            y0 = r0[d * q1]
            y1 = r1[d * q1]
            for c in range(1, q1):
                y0 += r0[d * q1 + c] * a[i, c - 1]
                y1 += r1[d * q1 + c] * a[i, c - 1]
            out[i, d] = y0 + t * (y1 - y0)


@_jit
def pf_dynamics(x, mid, mu, mu_prev, rate, a, entered, e, shift, sd_global, sigma_angle, phase_rate, spread, jitter,
                sigma_latent, lo, hi, table, n_frames, F, x_out):
    """One dynamics step of ``ParticleFilter._propagate`` with its normal draws ``e`` (in the order
    drawn: 6 global per particle, then 20 per free particle, then 1 + q per action particle).

    Global pose and free angles: random walk plus the model's mean shift, angles clipped to
    [lo, hi]; an action particle's rate is drawn log-normal when it entered this frame (median
    phase_rate, spread) and walks log-normally (jitter) after, its phase advances by it (not on
    entry) plus the shift, never below mu_prev nor above 1, its latent takes an AR(1) step, and
    its angles are its model's pose. Updates mu, rate, a in place; the poses go to x_out.
    """
    n = x.shape[0]
    q = a.shape[1]
    delta = np.empty((1, 26))
    pose = np.empty((1, 27))
    newx = np.empty((1, 27))
    n_free = 0
    for i in range(n):
        if mid[i] == 0:
            n_free += 1
    cut = n * 6 + n_free * 20
    jf = 0
    ja = 0
    rho = math.sqrt(1.0 - sigma_latent * sigma_latent)
    one_id = np.empty(1, dtype=np.int64)
    one_mu = np.empty(1)
    one_a = np.empty((1, q))
    angles = np.empty((1, 20))
    for i in range(n):
        m = mid[i]
        for c in range(6):
            delta[0, c] = e[6 * i + c] * sd_global[c] + shift[m, c]
        if m == 0:
            base = n * 6 + 20 * jf
            for c in range(20):
                delta[0, 6 + c] = e[base + c] * sigma_angle + shift[0, 6 + c]
            jf += 1
        else:
            for c in range(20):
                delta[0, 6 + c] = 0.0
        for c in range(27):
            pose[0, c] = x[i, c]
        apply_increment(pose, delta, newx)
        for c in range(20):
            v = newx[0, 7 + c]
            newx[0, 7 + c] = min(max(v, lo[c]), hi[c])
        if m > 0:
            base = cut + (1 + q) * ja
            ja += 1
            if entered[i]:
                r = phase_rate * math.exp(spread * e[base] - 0.5 * spread * spread)
                adv = 0.0
            else:
                r = rate[i] * math.exp(jitter * e[base] - 0.5 * jitter * jitter)
                adv = r
            rate[i] = r
            v = mu[i] + adv + shift[m, 6]
            mu[i] = min(max(v, mu_prev[i]), 1.0)
            for c in range(q):
                a[i, c] = rho * a[i, c] + sigma_latent * e[base + 1 + c] + shift[m, 7 + c]
                one_a[0, c] = a[i, c]
            one_id[0] = m
            one_mu[0] = mu[i]
            action_pose(table, n_frames, F, one_id, one_mu, one_a, angles)
            for c in range(20):
                newx[0, 7 + c] = angles[0, c]
        for c in range(27):
            x_out[i, c] = newx[0, c]


@_jit
def normal_equations(J, r, omega, g_out, H_out):
    """g = J^T Omega r (n, p) and H = J^T Omega J (n, p, p) of residual blocks r (n, K, d), their
    Jacobians J (n, K, d, p) and block weights omega (n, K) (``levenberg_marquardt.normal_equations``).
    Blocks of weight 0 are skipped."""
    n, K, d, p = J.shape
    for k in range(n):
        for i in range(p):
            g_out[k, i] = 0.0
            for j in range(p):
                H_out[k, i, j] = 0.0
        for b in range(K):
            w = omega[k, b]
            if w == 0.0:
                continue
            for c in range(d):
                row = J[k, b, c]
                rv = w * r[k, b, c]
                for i in range(p):
                    wi = w * row[i]
                    if wi == 0.0:
                        continue
                    g_out[k, i] += row[i] * rv
                    for j in range(i, p):
                        H_out[k, i, j] += wi * row[j]
        for i in range(p):
            for j in range(i):
                H_out[k, i, j] = H_out[k, j, i]


@_jit
def lm_update(rows, f, ft, x, trial, mu, decrease, increase, minimum, maximum, monotone, accepted, track_best, best_x,
              best_f, ftol, freeze, running):
    """One iteration's bookkeeping of ``levenberg_marquardt`` for problems ``rows`` (in place).

    A trial is kept if ``monotone`` is off, or if it lowers the cost and is ``accepted``; the damping
    then shrinks (``decrease``, not below ``minimum``), else grows (``increase``). With ``track_best``
    each problem's lowest-cost iterate is kept apart. With ``freeze`` a problem stops running when a
    kept step lowered its cost by at most ``ftol`` of it, or its damping passed ``maximum``; without,
    returns whether every problem's damping passed ``maximum``.
    """
    all_over = True
    k = x.shape[1]
    for i in range(rows.shape[0]):
        r = rows[i]
        f_old = f[r]
        better = True
        if monotone:
            better = ft[i] < f_old and accepted[i]
        if better:
            for c in range(k):
                x[r, c] = trial[i, c]
            f[r] = ft[i]
            mu[r] = max(mu[r] * decrease, minimum)
        else:
            mu[r] *= increase
        if track_best and ft[i] < best_f[r]:
            for c in range(k):
                best_x[r, c] = trial[i, c]
            best_f[r] = ft[i]
        over = mu[r] > maximum
        if not over:
            all_over = False
        if freeze:
            gain = f_old - ft[i]
            if (better and gain >= 0.0 and gain <= ftol * f_old) or over:
                running[r] = False
    return all_over


# --------------------------------------------------------------------------- Levenberg-Marquardt tracker


@_jit
def action_fit_terms(x, ids, table, n_frames, F, G0, b0, c0, theta0, dg0, w_g, w_mu, mu_centre, info, a_hat, w_e,
                     centre, want, cost_out, g_out, H_out, T_out):
    """The linearised action fits of ``LMTracker._fit_actions`` for problems x (m, 6 + 1 + q + 20).

    Unknowns x = (dg, mu, a, e): angles pose_k(mu, a) + e (stacked tables as ``action_pose``), the
    data term c0 + 2 b0^T D + D^T G0 D with D = (dg, angles - theta0) (the free fit's Gauss-Newton
    model), priors w_g |dg0 + dg|^2, w_mu (mu - mu_centre)^2, |a|^2 + (a - a_hat)^T info (a - a_hat),
    w_e |e - centre|^2, all halved. Writes the objective (m,) and, with ``want``, its gradient (m, n),
    Gauss-Newton Hessian (m, n, n) and T (m, 26, n) = d D / d x. The phase derivative is 0 outside [0, 1].
    """
    m_count = x.shape[0]
    q = a_hat.shape[1]
    n = 6 + 1 + q + 20
    ia = 7
    ie = 7 + q
    q1 = q + 1
    D = np.empty(26)
    gi = np.empty(26)
    GT = np.empty((20, q + 1))
    for m in range(m_count):
        k = ids[m]
        mu = x[m, 6]
        nf1 = n_frames[k] - 1
        j, t = _segment(n_frames[k], mu)
        r0 = table[k * F + j]
        r1 = table[k * F + j + 1]
        inside = 0.0 <= mu <= 1.0
        T = T_out[m]
        if want:
            for i in range(26):
                for c in range(n):
                    T[i, c] = 0.0
            for i in range(6):
                T[i, i] = 1.0
        for d in range(20):
            y0 = r0[d * q1]
            y1 = r1[d * q1]
            for c in range(1, q1):
                y0 += r0[d * q1 + c] * x[m, ia + c - 1]
                y1 += r1[d * q1 + c] * x[m, ia + c - 1]
            theta = y0 + t * (y1 - y0)
            D[6 + d] = theta + x[m, ie + d] - theta0[d]
            if want:
                dmu = 0.0
                if inside:
                    dmu = nf1 * (r1[d * q1] - r0[d * q1])
                    for c in range(1, q1):
                        dmu += nf1 * (r1[d * q1 + c] - r0[d * q1 + c]) * x[m, ia + c - 1]
                T[6 + d, 6] = dmu
                for c in range(1, q1):
                    T[6 + d, 6 + c] = r0[d * q1 + c] + t * (r1[d * q1 + c] - r0[d * q1 + c])
                T[6 + d, ie + d] = 1.0
        for i in range(6):
            D[i] = x[m, i]
        # data: c0 + 2 b0.D + D G0 D
        rr = c0
        for i in range(26):
            acc = b0[i]
            for l in range(26):
                acc += G0[i, l] * D[l]
            gi[i] = acc
            rr += (b0[i] + acc) * D[i]
        cost = 0.5 * rr
        # priors
        for i in range(6):
            v = dg0[i] + x[m, i]
            cost += 0.5 * w_g[i] * v * v
        dm = mu - mu_centre[m]
        cost += 0.5 * w_mu * dm * dm
        for p in range(q):
            ap = x[m, ia + p]
            da = 0.0
            for r in range(q):
                da += info[m, p, r] * (x[m, ia + r] - a_hat[m, r])
            cost += 0.5 * (ap * ap + (ap - a_hat[m, p]) * da)
            if want:
                g_out[m, ia + p] = ap + da
        for d in range(20):
            de = x[m, ie + d] - centre[m, d]
            cost += 0.5 * w_e * de * de
            if want:
                g_out[m, ie + d] = w_e * de
        cost_out[m] = cost
        if not want:
            continue
        for i in range(6):
            g_out[m, i] = w_g[i] * (dg0[i] + x[m, i])
        g_out[m, 6] = w_mu * dm
        # Gradient T^T gi and Hessian T^T G0 T by blocks: T = [I 0 0; 0 dtheta I] with dtheta (20, 1 + q)
        # in columns 6 .. ie of rows 6 .. 26 (G0 = [Ggg Ggt; Gtg Gtt]).
        H = H_out[m]
        for c in range(6):
            g_out[m, c] += gi[c]
        for c in range(q1):
            acc = 0.0
            for d in range(20):
                acc += T[6 + d, 6 + c] * gi[6 + d]
            g_out[m, 6 + c] += acc
        for d in range(20):
            g_out[m, ie + d] += gi[6 + d]
        for d in range(20):  # GT = Gtt dtheta (20, 1 + q), and Ggt dtheta (6, 1 + q)
            for c in range(q1):
                acc = 0.0
                for l in range(20):
                    acc += G0[6 + d, 6 + l] * T[6 + l, 6 + c]
                GT[d, c] = acc
        for i in range(6):
            for c in range(6):
                H[i, c] = G0[i, c]
            for c in range(q1):
                acc = 0.0
                for l in range(20):
                    acc += G0[i, 6 + l] * T[6 + l, 6 + c]
                H[i, 6 + c] = acc
            for d in range(20):
                H[i, ie + d] = G0[i, 6 + d]
        for r in range(q1):
            for c in range(r, q1):
                acc = 0.0
                for d in range(20):
                    acc += T[6 + d, 6 + r] * GT[d, c]
                H[6 + r, 6 + c] = acc
            for d in range(20):
                H[6 + r, ie + d] = GT[d, r]
        for d in range(20):
            for l in range(d, 20):
                H[ie + d, ie + l] = G0[6 + d, 6 + l]
        for i in range(6):
            H[i, i] += w_g[i]
        H[6, 6] += w_mu
        for p in range(q):
            H[ia + p, ia + p] += 1.0
            for r in range(p, q):
                H[ia + p, ia + r] += info[m, p, r]
        for d in range(20):
            H[ie + d, ie + d] += w_e
        for r in range(n):
            for c in range(r):
                H[r, c] = H[c, r]


@_jit
def _pixels_of(x, E, L, T, tilted, cam, want, pose, uv, J, Xk, W, cs):
    """Pixels uv (1, 21, 2) of one pose x (27,) and, with ``want``, their Jacobian J (1, 21, 2, 26) in the local
    increment (pose (1, 27), Xk (21, 3), W, cs: scratch)."""
    for c in range(27):
        pose[0, c] = x[c]
    if want:
        for i in range(21):
            for d in range(2):
                for c in range(26):
                    J[0, i, d, c] = 0.0
        jacobian(pose, E, L, T, tilted, cam, False, True, uv, J)
    else:
        _chain(pose[0], E, L, T, tilted, Xk, W, False, cs)
        fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
        for i in range(21):
            iz = 1.0 / Xk[i, 2]
            uv[0, i, 0] = fx * Xk[i, 0] * iz + cx
            uv[0, i, 1] = fy * Xk[i, 1] * iz + cy


@_jit
def pf_shift_terms(X, ids, q, E, L, T, tilted, cam, z, conf, s2, table, n_frames, F, P, lat, want, cost_out, g_out,
                   H_out, D_out, Hdata_out):
    """The particle filter's mean-shift objective (``ParticleFilter._gauss_newton``) for problems X (m, 27 + 1 + q + 26):
    pose, phase, latent and the summed increment delta from the prediction.

    E = sum_j c_j log(1 + |u_j - z_j|^2 / s^2) + 1/2 delta^T P delta + 1/2 |lat a|^2; with ``want``, its
    gradient (m, 26) and Gauss-Newton Hessian (IRLS weights 2 c / (s^2 (1 + e))) in the shift
    coordinates: [dt, rotation vector, 20 angle steps] for free motion (id 0), [dt, rotation vector,
    d mu, d a, 0...] for an action, whose angles pose_k(mu, a) enter by the chain rule through the
    stacked tables (phase derivative 0 outside [0, 1]). D_out: the data Hessian's diagonal (what the
    damping scales), Hdata_out: the data Hessian.
    """
    m_count = X.shape[0]
    q1 = q + 1
    pose = np.empty((1, 27))
    uv = np.empty((1, 21, 2))
    J = np.zeros((1, 21, 2, 26))
    Jc = np.empty((21, 2, 26))
    cs = np.empty((2, 20))
    Xk = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    dmu = np.empty(20)
    B = np.empty((20, q + 1))
    for m in range(m_count):
        _pixels_of(X[m], E, L, T, tilted, cam, want, pose, uv, J, Xk, W, cs)
        cost = 0.0
        for i in range(21):
            du = uv[0, i, 0] - z[i, 0]
            dv = uv[0, i, 1] - z[i, 1]
            cost += conf[i] * math.log1p((du * du + dv * dv) / s2)
        for c in range(26):
            dl = X[m, 27 + q1 + c]
            cost += 0.5 * P[m, c] * dl * dl
        for p in range(q):
            ap = lat[m, 7 + p] * X[m, 28 + p]
            cost += 0.5 * ap * ap
        cost_out[m] = cost
        if not want:
            continue
        k = ids[m]
        for i in range(21):
            for d in range(2):
                for c in range(26):
                    Jc[i, d, c] = J[0, i, d, c]
        if k > 0:
            # chain rule: angles = pose_k(mu, a); d/dmu and d/da from the tables
            mu = X[m, 27]
            nf1 = n_frames[k] - 1
            j, t = _segment(n_frames[k], mu)
            r0 = table[k * F + j]
            r1 = table[k * F + j + 1]
            inside = 0.0 <= mu <= 1.0
            for d in range(20):
                dd0 = r1[d * q1] - r0[d * q1]
                v = nf1 * dd0 if inside else 0.0
                for c in range(1, q1):
                    Dt = r1[d * q1 + c] - r0[d * q1 + c]
                    B[d, c] = r0[d * q1 + c] + t * Dt
                    if inside:
                        v += (nf1 * Dt) * X[m, 27 + c]
                dmu[d] = v
            for i in range(21):
                for dd in range(2):
                    acc = 0.0
                    for d in range(20):
                        acc += J[0, i, dd, 6 + d] * dmu[d]
                    Jc[i, dd, 6] = acc
                    for c in range(1, q1):
                        acc = 0.0
                        for d in range(20):
                            acc += J[0, i, dd, 6 + d] * B[d, c]
                        Jc[i, dd, 6 + c] = acc
                    for c in range(6 + q1, 26):
                        Jc[i, dd, c] = 0.0
        g = g_out[m]
        Hd = Hdata_out[m]
        for r in range(26):
            g[r] = 0.0
            for c in range(26):
                Hd[r, c] = 0.0
        for i in range(21):
            du = uv[0, i, 0] - z[i, 0]
            dv = uv[0, i, 1] - z[i, 1]
            w = 2.0 * conf[i] / (s2 * (1.0 + (du * du + dv * dv) / s2))
            if w == 0.0:
                continue
            for dd in range(2):
                res = du if dd == 0 else dv
                row = Jc[i, dd]
                for r in range(26):
                    wr = w * row[r]
                    if wr == 0.0:
                        continue
                    g[r] += wr * res
                    for c in range(r, 26):
                        Hd[r, c] += wr * row[c]
        for r in range(26):
            for c in range(r):
                Hd[r, c] = Hd[c, r]
        H = H_out[m]
        for r in range(26):
            for c in range(26):
                H[r, c] = Hd[r, c]
            H[r, r] += P[m, r] + lat[m, r]
            D_out[m, r] = Hd[r, r]
            g[r] += P[m, r] * X[m, 27 + q1 + r]
        for p in range(q):
            g[7 + p] += lat[m, 7 + p] * lat[m, 7 + p] * X[m, 28 + p]


@_jit
def pf_refine_terms(x, starts, rows, E, L, T, tilted, cam, vis, scale, z, P0, want, cost_out, g_out, H_out, rr_out):
    """The objective of the particle filter's refinement for the pose prior (``ParticleFilter._refine``) at poses
    x (m, 27), problem i held to its start ``starts[rows[i]]``: 1/2 |r|^2 + 1/2 d^T P0 d, d = x (-) start
    (``pose_difference``), r = scale (u_vis(x) - z) the weighted residuals (2 v,) of the visible keypoints
    ``vis`` (v,); rr_out the |r|^2 (m,). With ``want``, its gradient J^T r + P0 d (m, 26) and Gauss-Newton
    Hessian J^T J + diag(P0) (m, 26, 26), J the weighted residuals' Jacobian in the local increment
    (P0 = 0 gives the data terms alone). Reference: the objective of ``particle_filter.refine_numpy``.
    """
    n_vis = vis.shape[0]
    pose = np.empty((1, 27))
    uv = np.empty((1, 21, 2))
    J = np.zeros((1, 21, 2, 26))
    Jk = np.empty((2 * n_vis, 26))
    r = np.empty(2 * n_vis)
    d = np.empty(26)
    cs = np.empty((2, 20))
    Xk = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    for m in range(x.shape[0]):
        _pixels_of(x[m], E, L, T, tilted, cam, want, pose, uv, J, Xk, W, cs)
        rr = 0.0
        for j in range(n_vis):
            for dd in range(2):
                k = 2 * j + dd
                r[k] = scale[k] * (uv[0, vis[j], dd] - z[k])
                rr += r[k] * r[k]
        pose_difference(x[m], starts[rows[m]], d)
        prior = 0.0
        for c in range(26):
            prior += P0[c] * d[c] * d[c]
        rr_out[m] = rr
        cost_out[m] = 0.5 * rr + 0.5 * prior
        if not want:
            continue
        for j in range(n_vis):
            for dd in range(2):
                k = 2 * j + dd
                for c in range(26):
                    Jk[k, c] = scale[k] * J[0, vis[j], dd, c]
        g = g_out[m]
        H = H_out[m]
        g[:] = 0.0
        H[:, :] = 0.0
        # Row by row (each sum in the order of the rows; vectorises over b): a keypoint's row depends on
        # the global pose and its finger's angles only, so most products are zero and skipped.
        for k in range(2 * n_vis):
            row = Jk[k]
            rk = r[k]
            for a in range(26):
                ja = row[a]
                if ja == 0.0:
                    continue
                g[a] += ja * rk
                Ha = H[a]
                for b in range(a, 26):
                    Ha[b] += ja * row[b]
        for a in range(26):
            for b in range(a + 1, 26):
                H[b, a] = H[a, b]
            g[a] += P0[a] * d[a]
            H[a, a] += P0[a]


@_jit
def pf_refine(starts, iterations, E, L, T, tilted, cam, vis, scale, z, P0, lower, upper, damping, shift, x_out,
              cost_out, g_out, H_out, rr_out):
    """``ParticleFilter._refine``: per start (m, 27), the best iterate x_out (m, 27) and its objective cost_out (m,) of
    ``iterations`` Gauss-Newton steps on ``pf_refine_terms`` (held to the start), as ``levenberg_marquardt`` takes
    them in its Gauss-Newton mode: (H + ``damping`` (diag(H) + ``shift``)) delta = -g, x = x (+) delta with the
    angles clipped to [lower, upper] (20,), every step taken, the start counting as an iterate, a problem done
    when a step leaves its objective exactly unchanged (ftol 0). g_out (m, 26), H_out (m, 26, 26), rr_out (m,):
    the data terms J^T r, J^T J and |r|^2 at x_out. Reference: ``particle_filter.refine_numpy``.
    """
    x = np.empty((1, 27))
    trial = np.empty((1, 27))
    best = np.empty((1, 27))
    row = np.zeros(1, dtype=np.int64)
    c1 = np.empty(1)
    r1 = np.empty(1)
    g1 = np.empty((1, 26))
    H1 = np.empty((1, 26, 26))
    mu = np.full(1, damping)
    free = np.ones((1, 26), dtype=np.bool_)
    sc = np.empty((1, 26))
    delta = np.empty((1, 26))
    none = np.zeros(26)
    for s in range(starts.shape[0]):
        row[0] = s
        for c in range(27):
            x[0, c] = starts[s, c]
            best[0, c] = starts[s, c]
        pf_refine_terms(x, starts, row, E, L, T, tilted, cam, vis, scale, z, P0, False, c1, g1, H1, r1)
        f = c1[0]
        best_f = f
        for _ in range(iterations):
            pf_refine_terms(x, starts, row, E, L, T, tilted, cam, vis, scale, z, P0, True, c1, g1, H1, r1)
            for i in range(26):
                sc[0, i] = H1[0, i, i] + shift
            damped_step(H1, g1, mu, free, sc, delta)
            apply_increment(x, delta, trial)
            for i in range(20):
                trial[0, 7 + i] = min(max(trial[0, 7 + i], lower[i]), upper[i])
            pf_refine_terms(trial, starts, row, E, L, T, tilted, cam, vis, scale, z, P0, False, c1, g1, H1, r1)
            ft = c1[0]
            gain = f - ft
            for c in range(27):
                x[0, c] = trial[0, c]
            f = ft
            if ft < best_f:
                for c in range(27):
                    best[0, c] = trial[0, c]
                best_f = ft
            if gain == 0.0:  # levenberg_marquardt's freeze at ftol 0
                break
        for c in range(27):
            x_out[s, c] = best[0, c]
        cost_out[s] = best_f
        row[0] = 0
        pf_refine_terms(best, best, row, E, L, T, tilted, cam, vis, scale, z, none, True, c1, g1, H1, r1)
        rr_out[s] = r1[0]
        for i in range(26):
            g_out[s, i] = g1[0, i]
            for j in range(26):
                H_out[s, i, j] = H1[0, i, j]


# --------------------------------------------------------------------------- pose-prior filter
#
# The per-frame algebra of ``angle_prior.PoseFilter`` and ``prior_fusion.PriorFusion``: a
# handful of 20-32-dimensional matrices, where numpy's per-call overhead (~60 calls a frame)
# cost more than the arithmetic. The numpy references stay in ``angle_prior`` and
# ``prior_fusion`` (``*_numpy``); ``tests/test_kernels.py`` compares the two. Linear systems
# are solved by LU with partial pivoting, as numpy's ``linalg.solve`` (LAPACK getrf/getrs).


@_jit
def _lu_solve(A, B):
    """Solve A X = B in place (A (n, n) overwritten by its LU factors, B (n, m) by X), partial pivoting,
    as LAPACK's getrf/getrs (numpy's ``solve``).

    Returns False on an exactly singular A (a zero pivot: numpy's ``solve`` raises there)."""
    n = A.shape[0]
    m = B.shape[1]
    for j in range(n):
        p = j
        big = abs(A[j, j])
        for i in range(j + 1, n):
            v = abs(A[i, j])
            if v > big:
                big = v
                p = i
        if p != j:
            for c in range(n):
                t = A[j, c]
                A[j, c] = A[p, c]
                A[p, c] = t
            for c in range(m):
                t = B[j, c]
                B[j, c] = B[p, c]
                B[p, c] = t
        piv = A[j, j]
        if piv == 0.0 or not math.isfinite(piv):
            return False
        for i in range(j + 1, n):
            f = A[i, j] / piv
            A[i, j] = f
            if f == 0.0:
                continue
            for c in range(j + 1, n):
                A[i, c] -= f * A[j, c]
            for c in range(m):
                B[i, c] -= f * B[j, c]
    for i in range(n - 1, -1, -1):
        for c in range(i + 1, n):
            f = A[i, c]
            if f == 0.0:
                continue
            for k in range(m):
                B[i, k] -= f * B[c, k]
        piv = A[i, i]
        for k in range(m):
            B[i, k] /= piv
    return True


@_jit
def _is_cholesky_pd(S, work):
    """Whether the symmetric S (n, n) has a Cholesky factor (every pivot > 0), as ``np.linalg.cholesky``
    succeeds; ``work`` (n, n) is scratch."""
    n = S.shape[0]
    for j in range(n):
        d = S[j, j]
        for m in range(j):
            d -= work[j, m] * work[j, m]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        work[j, j] = d
        for i in range(j + 1, n):
            v = S[i, j]
            for m in range(j):
                v -= work[i, m] * work[j, m]
            work[i, j] = v / d
    return True


@_jit
def effective_parameters(H, precision):
    """p_eff = tr((H + diag(precision))^-1 H) of ``angle_prior.VarianceFactor``; NaN where singular."""
    n = H.shape[0]
    A = np.empty((n, n))
    B = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            A[i, j] = H[i, j]
            B[i, j] = H[i, j]
        A[i, i] += precision[i]
    if not _lu_solve(A, B):
        return math.nan
    t = 0.0
    for i in range(n):
        t += B[i, i]
    return t


@_jit
def gauss_markov_transition(C, Q, A_out, S_out):
    """A = I - Q C^-1 / 2 and S = sym(Q - Q C^-1 Q / 4) (``GaussMarkov.transition``) into A_out, S_out.

    Returns 1 where S passed the Cholesky test (positive definite: the reference keeps it), 0 where it
    did not (the caller clips its negative eigenvalues), -1 where C is singular."""
    d = C.shape[0]
    Cw = np.empty((d, d))
    X = np.empty((d, d))
    for i in range(d):
        for j in range(d):
            Cw[i, j] = C[i, j]
            X[i, j] = Q[i, j]
    if not _lu_solve(Cw, X):  # X = C^-1 Q; Q C^-1 = X^T
        return -1
    for i in range(d):
        for j in range(d):
            A_out[i, j] = (1.0 if i == j else 0.0) - 0.5 * X[j, i]
    # T = Q - (Q C^-1) Q / 4, row i: Q[i] - 0.25 sum_k X[k, i] Q[k]
    T = np.empty((d, d))
    for i in range(d):
        for j in range(d):
            T[i, j] = 0.0
        for k in range(d):
            f = X[k, i]
            for j in range(d):
                T[i, j] += f * Q[k, j]
        for j in range(d):
            T[i, j] = Q[i, j] - 0.25 * T[i, j]
    for i in range(d):
        for j in range(d):
            S_out[i, j] = 0.5 * (T[i, j] + T[j, i])
    return 1 if _is_cholesky_pd(S_out, T) else 0


@_jit
def mixture_regime(mean_table, E_table, n_frames, sigma2, phases, weights, pooled_mean, pooled_cov, mean_out,
                   cov_out):
    """The moment-matched mixture (``angle_prior.mixture_of``) of the pooled prior (weight ``weights[0]``)
    and every action's marginal at its phase (``prior_fusion._ActionTables.marginals``; weights[1:]),
    into mean_out (d,) and cov_out (d, d). Components of weight 0 are left out (never evaluated)."""
    K = mean_table.shape[0]
    d = mean_table.shape[2]
    q = E_table.shape[3]
    total = 0.0
    for k in range(K + 1):
        total += weights[k]
    w = np.empty(K + 1)
    for k in range(K + 1):
        w[k] = weights[k] / total
    means = np.empty((K + 1, d))
    covs = np.empty((K + 1, d, d))
    B = np.empty((d, q))
    for i in range(d):
        means[0, i] = pooled_mean[i]
        for j in range(d):
            covs[0, i, j] = pooled_cov[i, j]
    for k in range(K):
        if not w[k + 1] > 0.0:
            continue
        j0, t = _segment(n_frames[k], phases[k])
        for i in range(d):
            means[k + 1, i] = (1.0 - t) * mean_table[k, j0, i] + t * mean_table[k, j0 + 1, i]
            for c in range(q):
                B[i, c] = (1.0 - t) * E_table[k, j0, i, c] + t * E_table[k, j0 + 1, i, c]
        for i in range(d):
            for j in range(d):
                acc = 0.0
                for c in range(q):
                    acc += B[i, c] * B[j, c]
                covs[k + 1, i, j] = acc
            covs[k + 1, i, i] += sigma2[k]
    for i in range(d):
        acc = 0.0
        for k in range(K + 1):
            if w[k] > 0.0:
                acc += w[k] * means[k, i]
        mean_out[i] = acc
    dev = np.empty(d)
    for i in range(d):
        for j in range(d):
            cov_out[i, j] = 0.0
    for k in range(K + 1):
        wk = w[k]
        if not wk > 0.0:
            continue
        for i in range(d):
            dev[i] = means[k, i] - mean_out[i]
        for i in range(d):
            for j in range(d):
                cov_out[i, j] += wk * (covs[k, i, j] + dev[i] * dev[j])
    for i in range(d):
        for j in range(i + 1, d):
            v = 0.5 * (cov_out[i, j] + cov_out[j, i])
            cov_out[i, j] = v
            cov_out[j, i] = v


@_jit
def pose_difference(a, b, out):
    """The increment out (26,) with a = b (+) out (``angle_prior.pose_difference`` of one pair)."""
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


@_jit
def filter_predict(pose, cov, velocity, A, S, mean, prev_mean, G, motion, pose_out, P_out, F_out):
    """``PoseFilter.predict``: the predicted pose_out (27,), P_out = sym(F P F^T + W) and F_out (n, n).

    motion 0 ("fit": state = the angles), 1 ("random-walk": G = G1 on the global pose), 2
    ("constant-velocity": G = G2 on the velocity, which moves the pose)."""
    n = cov.shape[0]
    ia = 0 if motion == 0 else 6
    d = A.shape[0]
    delta = np.zeros((1, 26))
    dev = np.empty(d)
    for i in range(d):
        dev[i] = pose[7 + i] - prev_mean[i]
    for i in range(d):
        acc = 0.0
        for j in range(d):
            acc += A[i, j] * dev[j]
        delta[0, 6 + i] = mean[i] + acc - pose[7 + i]
    if motion == 2:
        for i in range(6):
            delta[0, i] = velocity[i]
    apply_increment(pose.reshape(1, 27), delta, pose_out.reshape(1, 27))
    for i in range(n):
        for j in range(n):
            F_out[i, j] = 1.0 if i == j else 0.0
    for i in range(d):
        for j in range(d):
            F_out[ia + i, ia + j] = A[i, j]
    if motion == 2:
        for i in range(6):
            F_out[i, 26 + i] = 1.0
    # Y = F P, then F P F^T = Y F^T, both as sums of scaled rows (F's zeros skipped)
    Y = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            f = F_out[i, k]
            if f == 0.0:
                continue
            for j in range(n):
                Y[i, j] += f * cov[k, j]
    Ft = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            Ft[i, j] = F_out[j, i]
    for i in range(n):
        for j in range(n):
            P_out[i, j] = 0.0
        for k in range(n):
            y = Y[i, k]
            if y == 0.0:
                continue
            for j in range(n):
                P_out[i, j] += y * Ft[k, j]
    for i in range(d):
        for j in range(d):
            P_out[ia + i, ia + j] += S[i, j]
    if motion == 1:
        for i in range(6):
            for j in range(6):
                P_out[i, j] += G[i, j]
    elif motion == 2:
        for i in range(6):
            for j in range(6):
                P_out[26 + i, 26 + j] += G[i, j]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (P_out[i, j] + P_out[j, i])
            P_out[i, j] = v
            P_out[j, i] = v


@_jit
def filter_update(pose, P, fit_pose, H, g, s2, motion, lower, upper, velocity, pose_out, cov_out, velocity_out):
    """``PoseFilter._update``: the posterior pose_out (27,), cov_out (n, n) and velocity_out (6,) of the
    prediction (pose, P) and the fit's data term (fit_pose, H, g, s2). Returns False where
    I + P H is singular (numpy's ``solve`` raises there; the outputs are then undefined)."""
    n = P.shape[0]
    e = np.empty(26)
    pose_difference(fit_pose, pose, e)
    if motion == 0:
        for i in range(6):
            e[i] = 0.0
    o = 6 if motion == 0 else 0  # the data term's first row/column in the state
    m = 26 - o
    Hs = np.empty((26, 26))  # H / s2
    for i in range(26):
        for j in range(26):
            Hs[i, j] = H[i, j] / s2
    b = np.zeros(n)
    for i in range(m):
        acc = 0.0
        for j in range(26):
            acc += Hs[o + i, j] * e[j]
        b[i] = acc - g[o + i] / s2
    # M = I + P Hn (Hn = H / s2 in the first m rows and columns), rhs R = [P b, P]
    M = np.empty((n, n))
    R = np.empty((n, n + 1))
    for i in range(n):
        for j in range(n):
            M[i, j] = 1.0 if i == j else 0.0
        for k in range(m):
            f = P[i, k]
            if f == 0.0:
                continue
            for j in range(m):
                M[i, j] += f * Hs[o + k, o + j]
        acc = 0.0
        for k in range(n):
            acc += P[i, k] * b[k]
        R[i, 0] = acc
        for j in range(n):
            R[i, 1 + j] = P[i, j]
    if not _lu_solve(M, R):
        return False
    for i in range(n):
        for j in range(n):
            cov_out[i, j] = 0.5 * (R[i, 1 + j] + R[j, 1 + i])
    if motion == 0:
        for i in range(27):
            pose_out[i] = fit_pose[i]
        for i in range(20):
            pose_out[7 + i] = pose[7 + i] + R[i, 0]
    else:
        delta = np.empty((1, 26))
        for i in range(26):
            delta[0, i] = R[i, 0]
        apply_increment(pose.reshape(1, 27), delta, pose_out.reshape(1, 27))
    for i in range(20):
        pose_out[7 + i] = min(max(pose_out[7 + i], lower[i]), upper[i])
    for i in range(6):
        velocity_out[i] = velocity[i] + R[26 + i, 0] if motion == 2 else 0.0
    return True


@_jit
def filter_gate(pose, at, H, motion):
    """d^T H d of d = pose (-) at (its global part 0 under motion 0, "fit"): ``PoseFilter.step``'s
    re-linearisation test."""
    d = np.empty(26)
    pose_difference(pose, at, d)
    if motion == 0:
        for i in range(6):
            d[i] = 0.0
    total = 0.0
    for i in range(26):
        acc = 0.0
        for j in range(26):
            acc += d[j] * H[j, i]
        total += acc * d[i]
    return total
