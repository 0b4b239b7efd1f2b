"""numpy references of the hand model's kernels (``tracking.kernels.hand`` through ``tracking.hand_model``).

The definitions the compiled kernels are checked against (``tests/test_kernels.py``) and
benchmarked against (``benchmarks/bench_kernels.py``): FK directly in the camera frame with
elementwise operations on arrays laid out (rows, 3, N), contiguous over poses, and the
Jacobians' columns from the joints' rotation axes. Each function takes what its namesake in
``hand_model`` takes and returns what it returns.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import N_FINGER_ANGLES, HandShape, _check_poses, _shape_or_default
from handreplay.tracking.rotations import quat_multiply, quat_normalize, rotvec_to_quat


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over axis -2 (arrays laid out (..., 3, N))."""
    a0, a1, a2 = a[..., 0, :], a[..., 1, :], a[..., 2, :]
    b0, b1, b2 = b[..., 0, :], b[..., 1, :], b[..., 2, :]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-2)


def _tilt(T: np.ndarray, ex: np.ndarray, ey: np.ndarray, ez: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axes (columns) of ``R T`` from those of ``R``; ``T`` (3, 3, 5, 1, 1), axes (5, 3, N)."""
    return tuple(T[0, j] * ex + T[1, j] * ey + T[2, j] * ez for j in range(3))  # type: ignore[return-value]


@dataclass
class _Solved:
    """Forward kinematics laid out (rows, 3, N): coordinates second, frames last.

    X (21, 3, N) camera-frame joints; t (3, N); q (4, N) unit quaternions; qnorm (N,);
    axes (5, 4, 3, N) camera-frame unit rotation axes of [abduction, base flexion,
    middle flexion, distal flexion] of each finger (only when asked for).
    """

    X: np.ndarray
    t: np.ndarray
    q: np.ndarray
    qnorm: np.ndarray
    axes: np.ndarray | None


def _quadratic_form() -> np.ndarray:
    """(9, 16) matrix C with ``R(q)[i, j] = C[3 j + i] @ vec(q q^T)`` for unit ``q``.

    Homogeneous form ``R = (w^2 - v.v) I + 2 v v^T + 2 w [v]x``, split symmetrically.
    """
    C = np.zeros((3, 3, 4, 4))
    for a in range(4):
        for b in range(4):
            e = np.zeros(4)
            e[a] += 1.0
            e[b] += 1.0
            ea, eb = np.eye(4)[a], np.eye(4)[b]
            # polarisation: Q(ea + eb) - Q(ea) - Q(eb) = 2 C_ab for a != b
            val = _homogeneous(e) - _homogeneous(ea) - _homogeneous(eb)
            C[:, :, a, b] = _homogeneous(ea) if a == b else 0.5 * val
    return np.ascontiguousarray(C.transpose(1, 0, 2, 3).reshape(9, 16))


def _homogeneous(q: np.ndarray) -> np.ndarray:
    w, v = q[0], q[1:]
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return (w * w - v @ v) * np.eye(3) + 2.0 * np.outer(v, v) + 2.0 * w * K


_QUAD = _quadratic_form()
#: Maps per-finger angles [a, t1, t2, t3] to [a, t1, t1 + t2, t1 + t2 + t3].
_SUM4 = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 1, 1, 0], [0, 1, 1, 1]])


def _cos_sin(angle: np.ndarray, ws: _Scratch | None = None) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin through the half-angle tangent (Weierstrass substitution).

    numpy's float64 ``tan`` is SIMD-vectorised and several times faster than ``cos``
    plus ``sin`` on this machine; ``c = (1 - h^2) / (1 + h^2)``, ``s = 2 h / (1 + h^2)``
    with ``h = tan(angle / 2)`` agree with them to a few ulp for any angle.
    """
    get = ws if ws is not None else (lambda key, shape: np.empty(shape))
    h = get("h", angle.shape)
    h2 = get("h2", angle.shape)
    d = get("d", angle.shape)
    c = get("c", angle.shape)
    np.multiply(angle, 0.5, out=h)
    np.tan(h, out=h)
    np.multiply(h, h, out=h2)
    np.add(h2, 1.0, out=d)
    np.divide(1.0, d, out=d)
    np.subtract(1.0, h2, out=c)
    c *= d
    h *= 2.0
    h *= d
    return c, h


class _Scratch(threading.local):
    """Per-thread reusable work arrays for batches of up to ``_SCRATCH_MAX`` poses.

    Fresh temporaries of a few hundred kB each cost page faults on every call (glibc
    returns freed heap tops to the OS), which doubled the FK time; reusing them avoids
    that. Nothing that leaves this module aliases these arrays.
    """

    def __init__(self) -> None:
        self.bufs: dict[str, np.ndarray] = {}

    def __call__(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        if shape[-1] > _SCRATCH_MAX:
            return np.empty(shape)
        buf = self.bufs.get(key)
        if buf is None or buf.shape != shape:
            buf = np.empty(shape)
            self.bufs[key] = buf
        return buf


_SCRATCH_MAX = 4096
_ws = _Scratch()


def _solve(flat: np.ndarray, shape: HandShape, want_axes: bool = False) -> _Solved:
    """FK of poses (N, 27) directly in the camera frame.

    The rest axes, bases and wrist are rotated by one (21 x 3) @ (3 x 3N) matrix product;
    the finger chains are then evaluated with elementwise operations on (5, 3, N)
    arrays, contiguous over frames, which is several times faster than stacks of 3 x 3
    products. Without joint tilts all flexion axes of a finger coincide, so bone k
    points along ``-(cos(s_k) u + sin(s_k) z)``, with ``s_k`` the summed flexion, ``u``
    the abducted rest direction (-y) and ``z`` the abduction axis. Work arrays (and the
    returned layout arrays) are per-thread scratch: use them before the next call.
    """
    kin = shape._kin
    n = flat.shape[0]
    ws = _ws
    P = ws("P", (27, n))
    np.copyto(P, flat.T)
    qnorm = ws("qnorm", (n,))
    np.einsum("in,in->n", P[3:7], P[3:7], out=qnorm)
    np.sqrt(qnorm, out=qnorm)
    q = ws("q", (4, n))
    np.divide(P[3:7], qnorm, out=q)
    # R_ij of a unit quaternion is a quadratic form in q: one small product gives all 9.
    qq = ws("qq", (4, 4, n))
    np.multiply(q[:, None], q[None], out=qq)
    M = ws("M", (9, n))
    np.matmul(_QUAD, qq.reshape(16, n), out=M)  # M[3 j + i] = R_ij
    rotated = ws("rotated", (21, 3 * n))
    np.matmul(kin.E, M.reshape(3, 3 * n), out=rotated)
    rotated = rotated.reshape(21, 3, n)  # rotated[k, i, n] = (R_n e_k)_i
    t = P[0:3]
    ex0, ey0, ez = rotated[0:5], rotated[5:10], rotated[10:15]
    X = ws("X", (21, 3, n))
    np.add(rotated[20], t, out=X[0])
    pts = X[1:].reshape(5, 4, 3, n)
    base = pts[:, 0]
    np.add(rotated[15:20], t, out=base)
    L = kin.lengths  # (5, 3, 1)
    ang = P[7:].reshape(5, 4, n)
    axes = ws("axes", (5, 4, 3, n)) if want_axes else None
    if not kin.has_tilt:
        # [abduction, s1, s2, s3] with s_k the summed flexion, as one small product.
        summed = ws("summed", (5, 4, n))
        np.matmul(_SUM4, ang, out=summed)
        c, s = _cos_sin(summed, ws)
        ca, sa = c[:, 0:1], s[:, 0:1]
        u = ws("u", (5, 3, n))
        tmp = ws("tmp", (5, 3, n))
        np.multiply(ca, ey0, out=u)
        np.multiply(sa, ex0, out=tmp)
        u -= tmp
        # Reach of point k along u and z: sum_{j <= k} L_j (cos s_j, sin s_j).
        ru = ws("ru", (5, 3, n))
        rz = ws("rz", (5, 3, n))
        np.matmul(kin.reach, c[:, 1:], out=ru)
        np.matmul(kin.reach, s[:, 1:], out=rz)
        for k in range(3):
            p = pts[:, k + 1]
            np.multiply(ru[:, k : k + 1], u, out=p)
            np.subtract(base, p, out=p)
            np.multiply(rz[:, k : k + 1], ez, out=tmp)
            p -= tmp
        if axes is not None:
            axes[:, 0] = ez
            np.multiply(ca, ex0, out=tmp)
            tmp += sa * ey0
            axes[:, 1:] = tmp[:, None]
        return _Solved(X=X, t=t, q=q, qnorm=qnorm, axes=axes)
    c, s = _cos_sin(ang)
    c = c[:, :, None]
    s = s[:, :, None]
    ex = c[:, 0] * ex0 + s[:, 0] * ey0
    ey = c[:, 0] * ey0 - s[:, 0] * ex0
    if axes is not None:
        axes[:, 0] = ez
        axes[:, 1] = ex
    ey, ez = c[:, 1] * ey + s[:, 1] * ez, c[:, 1] * ez - s[:, 1] * ey
    # Bone directions are the frames' -y axes.
    np.subtract(pts[:, 0], L[:, 0:1] * ey, out=pts[:, 1])
    for k in (1, 2):
        ex, ey, ez = _tilt(kin.tilts[k - 1], ex, ey, ez)
        if axes is not None:
            axes[:, k + 1] = ex
        ey, ez = c[:, k + 1] * ey + s[:, k + 1] * ez, c[:, k + 1] * ez - s[:, k + 1] * ey
        np.subtract(pts[:, k], L[:, k : k + 1] * ey, out=pts[:, k + 1])
    return _Solved(X=X, t=t, q=q, qnorm=qnorm, axes=axes)


def _angle_columns(sol: _Solved) -> np.ndarray:
    """d(finger points)/d(angles), (5 fingers, 4 points, 4 angles, 3, N).

    A revolute joint with unit axis ``w`` through ``p_j`` moves a downstream point ``p``
    at ``w x (p - p_j)``; abduction and base flexion pivot at the base, middle flexion
    at p1, distal flexion at p2.
    """
    n = sol.X.shape[-1]
    P = sol.X[1:].reshape(5, 4, 3, n)
    W = sol.axes
    assert W is not None
    D = np.zeros((5, 4, 4, 3, n))
    lever = P[:, 1:] - P[:, 0:1]
    D[:, 1:, 0] = _cross(W[:, None, 0], lever)
    D[:, 1:, 1] = _cross(W[:, None, 1], lever)
    D[:, 2:, 2] = _cross(W[:, None, 2], P[:, 2:] - P[:, 1:2])
    D[:, 3, 3] = _cross(W[:, 3], P[:, 3] - P[:, 2])
    return D


def _rotation_columns(sol: _Solved, raw_quaternion: bool) -> np.ndarray:
    """d X / d(rotation parameters), (21, k, 3, N): k = 4 raw quaternion components or 3.

    A small rotation ``omega`` (camera frame) moves ``X`` by ``omega x r``, ``r = X - t``.
    For the normalised quaternion ``qn = q / |q|``, ``omega = (2 / |q|) M(qn) dq`` with
    ``M = [-v, w I + [v]x]`` (which annihilates ``qn``, so the normalisation's projection
    drops out); column c is then ``(2 / |q|) m_c x r``.
    """
    r = sol.X - sol.t
    n = r.shape[-1]
    if raw_quaternion:
        w, vx, vy, vz = sol.q
        m = np.stack(
            [
                np.stack([-vx, -vy, -vz]),
                np.stack([w, vz, -vy]),
                np.stack([-vz, w, vx]),
                np.stack([vy, -vx, w]),
            ]
        ) * (2.0 / sol.qnorm)  # (4 columns, 3, N)
    else:
        m = np.broadcast_to(np.eye(3)[:, :, None], (3, 3, n))
    return _cross(m[None], r[:, None])


def _joints_out(X: np.ndarray, batch: tuple[int, ...]) -> np.ndarray:
    n = X.shape[-1]
    out = np.empty((n, 21, 3))
    np.copyto(out.reshape(n, 63), X.reshape(63, n).T)
    return out.reshape(batch + (21, 3))


def forward_kinematics(poses: np.ndarray, shape: HandShape | None = None) -> np.ndarray:
    """numpy reference of ``hand_model.forward_kinematics``."""
    shape = _shape_or_default(shape)
    flat, batch = _check_poses(poses)
    return _joints_out(_solve(flat, shape).X, batch)


def _columns(sol: _Solved, raw_quaternion: bool) -> tuple[np.ndarray, np.ndarray]:
    return _rotation_columns(sol, raw_quaternion), _angle_columns(sol)


def _assemble(rot: np.ndarray, D: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Dense Jacobian (N, 21, d, P) from column blocks in the (rows, d, N) layout.

    ``trans`` (21, d, 3, N) or (d, 3) (broadcast) holds the translation columns, ``rot``
    (21, k, d, N) the rotation columns, ``D`` (5, 4, 4, d, N) the finger-angle blocks.
    """
    n = rot.shape[-1]
    d = rot.shape[-2]
    nr = rot.shape[1]
    a0 = 3 + nr
    J = np.zeros((n, 21, d, a0 + N_FINGER_ANGLES))
    if trans.ndim == 2:
        J[..., 0:3] = trans
    else:
        J[..., 0:3] = trans.transpose(3, 0, 1, 2)
    J[..., 3:a0] = rot.transpose(3, 0, 2, 1)
    for f in range(5):
        J[:, 1 + 4 * f : 5 + 4 * f, :, a0 + 4 * f : a0 + 4 + 4 * f] = D[f].transpose(3, 0, 2, 1)
    return J


def _jacobian(poses: np.ndarray, shape: HandShape | None, raw_quaternion: bool) -> tuple[np.ndarray, np.ndarray]:
    shape = _shape_or_default(shape)
    flat, batch = _check_poses(poses)
    sol = _solve(flat, shape, want_axes=True)
    rot, D = _columns(sol, raw_quaternion)
    J = _assemble(rot, D, np.eye(3))
    return _joints_out(sol.X, batch), J.reshape(batch + J.shape[1:])


def forward_kinematics_jacobian(poses: np.ndarray, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of ``hand_model.forward_kinematics_jacobian``."""
    return _jacobian(poses, shape, True)


def forward_kinematics_jacobian_local(poses: np.ndarray, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of ``hand_model.forward_kinematics_jacobian_local``."""
    return _jacobian(poses, shape, False)


def apply_increment(poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """numpy reference of ``hand_model.apply_increment``."""
    poses = np.asarray(poses, dtype=float)
    delta = np.asarray(delta, dtype=float)
    out = np.array(poses, dtype=float)
    out[..., 0:3] += delta[..., 0:3]
    out[..., 3:7] = quat_normalize(quat_multiply(rotvec_to_quat(delta[..., 3:6]), poses[..., 3:7]))
    out[..., 7:] += delta[..., 6:]
    return out


def _project_soa(X: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """u - cx, v - cy and fx / z, each (21, N) scratch arrays, of joints (21, 3, N)."""
    n = X.shape[-1]
    fx_z = _ws("fx_z", (21, n))
    np.divide(camera.fx, X[:, 2], out=fx_z)
    uv = _ws("uv", (2, 21, n))
    u, v = uv[0], uv[1]
    np.multiply(X[:, 0], fx_z, out=u)
    np.multiply(X[:, 1], fx_z, out=v)
    if camera.fy != camera.fx:
        v *= camera.fy / camera.fx
    return u, v, fx_z


def _uv_out(u: np.ndarray, v: np.ndarray, camera: Camera, batch: tuple[int, ...]) -> np.ndarray:
    n = u.shape[-1]
    out = np.empty((n, 21, 2))
    np.add(u.T, camera.cx, out=out[..., 0])
    np.add(v.T, camera.cy, out=out[..., 1])
    return out.reshape(batch + (21, 2))


def project_keypoints(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> np.ndarray:
    """numpy reference of ``hand_model.project_keypoints``."""
    shape = _shape_or_default(shape)
    flat, batch = _check_poses(poses)
    u, v, _ = _project_soa(_solve(flat, shape).X, camera)
    return _uv_out(u, v, camera, batch)


def _project_cols(cols: np.ndarray, u: np.ndarray, v: np.ndarray, iz: np.ndarray, camera: Camera) -> np.ndarray:
    """Map d X columns (..., 3, N) to d(u, v) (..., 2, N); u, v, iz broadcast to (..., N).

    ``du = (fx dx - (u - cx) dz) / z`` and likewise for v.
    """
    out = np.empty(cols.shape[:-2] + (2, cols.shape[-1]))
    out[..., 0, :] = (camera.fx * cols[..., 0, :] - u * cols[..., 2, :]) * iz
    out[..., 1, :] = (camera.fy * cols[..., 1, :] - v * cols[..., 2, :]) * iz
    return out


def _projected(poses: np.ndarray, camera: Camera, shape: HandShape | None, raw_quaternion: bool) -> tuple[np.ndarray, np.ndarray]:
    shape = _shape_or_default(shape)
    flat, batch = _check_poses(poses)
    n = flat.shape[0]
    sol = _solve(flat, shape, want_axes=True)
    rot, D = _columns(sol, raw_quaternion)
    u, v, fx_z = _project_soa(sol.X, camera)
    iz = fx_z / camera.fx
    trans = np.broadcast_to(np.eye(3)[None, :, :, None], (21, 3, 3, n))
    T = _project_cols(trans, u[:, None], v[:, None], iz[:, None], camera)  # (21, 3 cols, 2, N)
    Ruv = _project_cols(rot, u[:, None], v[:, None], iz[:, None], camera)
    uf, vf, izf = (a[1:].reshape(5, 4, 1, n) for a in (u, v, iz))
    Duv = _project_cols(D, uf, vf, izf, camera)
    J = _assemble(Ruv, Duv, T.transpose(0, 2, 1, 3))
    return _uv_out(u, v, camera, batch), J.reshape(batch + J.shape[1:])


def projected_jacobian(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of ``hand_model.projected_jacobian``."""
    return _projected(poses, camera, shape, True)


def projected_jacobian_local(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of ``hand_model.projected_jacobian_local``."""
    return _projected(poses, camera, shape, False)

