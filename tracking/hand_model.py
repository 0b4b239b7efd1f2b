"""The 27-parameter (26-DoF) kinematic hand model: forward kinematics, Jacobians, projection.

Pose layout (27,): ``[tx, ty, tz, qw, qx, qy, qz, 20 finger angles]``. ``t`` is the palm
centre in the camera frame (metres); ``q`` rotates hand-local to camera coordinates and
is normalised inside every function here. Finger ``f`` (thumb, index, middle, ring,
little) angle ``k`` is at index ``7 + 4 f + k`` with ``k`` = abduction, flexion of the
base joint (thumb CMC, finger MCP), flexion of the middle joint (thumb MCP, finger PIP),
flexion of the distal joint (thumb IP, finger DIP). Zero angles give the flat open hand.

Hand-local (palm) frame of a right hand at identity rotation: fingers point along -y,
the palm faces -z, the thumb lies on the +x side (a right hand held up, palm towards
the camera). Its origin, the *palm centre*, is the midpoint between the wrist and the
centroid of the four finger MCPs; its y axis points from the MCP centroid to the wrist,
its x axis along the little-to-index MCP direction made orthogonal to y, and
``z = x cross y`` (see ``palm_frame``). ``default_shape`` and ``tracking.ik.calibrate_shape``
build shapes that satisfy this definition.

Kinematic chain of one finger (all five share it; the thumb differs only in its rest
orientation): the base joint sits at ``bases[f]`` in the palm frame; the finger frame
at rest is ``A = exp(rest_rotvecs[f])``, whose -y axis is the bone direction at rest,
whose x axis is the flexion axis and whose z axis is the abduction axis. Then

    R0 = A Rz(abduction) Rx(flex_base)           bone 0 direction -R0 e_y, length L0
    R1 = R0 T1 Rx(flex_middle)                  bone 1 direction -R1 e_y, length L1
    R2 = R1 T2 Rx(flex_distal)                  bone 2 direction -R2 e_y, length L2

with ``T1, T2 = exp(joint_tilts[f])`` fixed per subject (identity by default).
Positive flexion turns -y towards -z, i.e. curls towards the palm; positive abduction
turns the finger towards +x of its frame (towards the thumb for the four fingers).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from numpy.typing import ArrayLike

from handreplay.tracking.camera import Camera
from handreplay.tracking.rotations import (
    matrix_to_rotvec,
    quat_multiply,
    quat_normalize,
    rot_y,
    rot_z,
    rotvec_to_matrix,
    rotvec_to_quat,
)

N_POSE = 27
N_FINGER_ANGLES = 20
N_KEYPOINTS = 21
N_INCREMENT = 26
FINGER_NAMES: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
_THUMB_JOINTS = ("cmc_abduction", "cmc_flexion", "mcp_flexion", "ip_flexion")
_FINGER_JOINTS = ("mcp_abduction", "mcp_flexion", "pip_flexion", "dip_flexion")
POSE_NAMES: tuple[str, ...] = ("tx", "ty", "tz", "qw", "qx", "qy", "qz") + tuple(
    f"{name}_{joint}"
    for name in FINGER_NAMES
    for joint in (_THUMB_JOINTS if name == "thumb" else _FINGER_JOINTS)
)

#: Keypoint index of each finger's base joint (thumb CMC, finger MCPs) and its chain.
FINGER_KEYPOINTS: np.ndarray = np.arange(1, 21).reshape(5, 4)
#: Parent keypoint of each of the 21 keypoints (-1 for the wrist); bones are (parent, child).
PARENTS: np.ndarray = np.array([-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19])
#: The 15 finger bones (parent, child) whose lengths are ``HandShape.bone_lengths``.
FINGER_BONES: np.ndarray = np.array([(FINGER_KEYPOINTS[f, k], FINGER_KEYPOINTS[f, k + 1]) for f in range(5) for k in range(3)])


def _limits() -> tuple[np.ndarray, np.ndarray]:
    """Joint limits in degrees, converted to radians.

    Active ranges of motion after the AAOS norms and Hume et al. (1990, J Hand Surg 15A):
    MCP flexion 0..90 with 20-45 of hyperextension, PIP 0..100-110, DIP 0..80-90 with about
    10 of hyperextension, finger MCP abduction about +-20 (little finger abduction away
    from the ring finger up to about 40), thumb MCP 0..55, thumb IP
    -20..80, thumb CMC about 45 of abduction and flexion. Each range is widened by 10-20
    degrees because the rest orientation of a calibrated shape moves the zero of every
    joint by a few degrees and fitted real data (MANO) reach slightly past the norms.
    """
    thumb = [(-50.0, 50.0), (-40.0, 70.0), (-30.0, 80.0), (-30.0, 95.0)]
    finger = [(-30.0, 30.0), (-45.0, 100.0), (-15.0, 120.0), (-30.0, 100.0)]
    # The little finger abducts further away from the ring finger (abductor digiti minimi).
    little = [(-45.0, 30.0)] + finger[1:]
    lo = [-np.inf] * 7
    hi = [np.inf] * 7
    for ranges in (thumb, finger, finger, finger, little):
        for a, b in ranges:
            lo.append(np.deg2rad(a))
            hi.append(np.deg2rad(b))
    return np.array(lo), np.array(hi)


POSE_LOWER, POSE_UPPER = _limits()
POSE_LOWER.flags.writeable = False
POSE_UPPER.flags.writeable = False

_FIELDS: dict[str, tuple[int, ...]] = {
    "wrist": (3,),
    "bases": (5, 3),
    "rest_rotvecs": (5, 3),
    "bone_lengths": (5, 3),
    "joint_tilts": (5, 2, 3),
}


@dataclass(frozen=True)
class _Kinematics:
    """Constants derived from a shape once.

    ``E`` (21, 3) stacks the rest x axes (rows 0-4), y axes (5-9), z axes (10-14) of the
    five finger frames, the five base positions (15-19) and the wrist (20), so that one
    matrix product rotates all of them into the camera frame.
    """

    E: np.ndarray
    reach: np.ndarray  # (5, 3, 3) lower-triangular bone lengths: reach_k = sum_{j<=k} L_j
    tilts: np.ndarray  # (2, 3, 3, 5, 1, 1) T1, T2, shaped to broadcast over (5, 3, N)
    lengths: np.ndarray  # (5, 3 segments, 1)
    has_tilt: bool
    L: np.ndarray  # (5, 3) bone lengths, for the compiled kernels
    T: np.ndarray  # (2, 5, 3, 3) tilt rotations T1, T2 per finger, for the compiled kernels


@dataclass(frozen=True, eq=False)
class HandShape:
    """Per-subject hand geometry (metres, palm frame of the module docstring).

    wrist: (3,) wrist position. bases: (5, 3) positions of the thumb CMC and the four
    finger MCPs. rest_rotvecs: (5, 3) rotation vectors of each finger's rest frame
    (the flat hand). bone_lengths: (5, 3) lengths of each finger's three segments
    (thumb CMC-MCP, MCP-IP, IP-tip; finger MCP-PIP, PIP-DIP, DIP-tip).
    joint_tilts: (5, 2, 3) rotation vectors of fixed rotations before the middle and
    distal flexion joints (zero: all flexion axes of a finger parallel).
    """

    wrist: np.ndarray
    bases: np.ndarray
    rest_rotvecs: np.ndarray
    bone_lengths: np.ndarray
    joint_tilts: np.ndarray = field(default_factory=lambda: np.zeros((5, 2, 3)))
    _kin: _Kinematics = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name, shape in _FIELDS.items():
            value = np.array(getattr(self, name), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"HandShape.{name} must have shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"HandShape.{name} must be finite")
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        if np.any(self.bone_lengths <= 0.0):
            raise ValueError("HandShape.bone_lengths must be positive")
        A = rotvec_to_matrix(self.rest_rotvecs)  # (5, 3, 3), columns are the axes
        T = rotvec_to_matrix(np.swapaxes(self.joint_tilts, 0, 1))  # (2, 5, 3, 3)
        E = np.concatenate([A[:, :, 0], A[:, :, 1], A[:, :, 2], self.bases, self.wrist[None]], axis=0)
        kin = _Kinematics(
            E=np.ascontiguousarray(E),
            reach=np.tril(np.broadcast_to(self.bone_lengths[:, None, :], (5, 3, 3))).copy(),
            tilts=np.ascontiguousarray(T.transpose(0, 2, 3, 1)[..., None, None]),
            lengths=np.ascontiguousarray(self.bone_lengths[:, :, None]),
            has_tilt=bool(np.any(self.joint_tilts != 0.0)),
            L=np.array(self.bone_lengths, order="C"),
            T=np.ascontiguousarray(T),
        )
        object.__setattr__(self, "_kin", kin)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, HandShape):
            return NotImplemented
        return all(np.array_equal(getattr(self, k), getattr(other, k)) for k in _FIELDS)

    __hash__ = None  # type: ignore[assignment]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """All fields as float64 arrays (copies), keyed by field name."""
        return {name: np.array(getattr(self, name), dtype=np.float64) for name in _FIELDS}

    @classmethod
    def from_arrays(cls, d: Mapping[str, np.ndarray]) -> "HandShape":
        """Inverse of ``to_arrays``; ``joint_tilts`` may be absent (zero). ValueError on bad keys/shapes."""
        keys = set(d)
        required = set(_FIELDS) - {"joint_tilts"}
        if not required <= keys or not keys <= set(_FIELDS):
            raise ValueError(f"HandShape arrays need keys {sorted(_FIELDS)}, got {sorted(keys)}")
        return cls(**{k: np.asarray(v, dtype=np.float64) for k, v in d.items()})

    def scaled(self, factor: float) -> "HandShape":
        """The same hand scaled about the palm centre by ``factor`` (> 0); angles unchanged."""
        factor = float(factor)
        if not factor > 0.0:
            raise ValueError(f"scale factor must be positive, got {factor}")
        return HandShape(
            wrist=self.wrist * factor,
            bases=self.bases * factor,
            rest_rotvecs=self.rest_rotvecs,
            bone_lengths=self.bone_lengths * factor,
            joint_tilts=self.joint_tilts,
        )

    def hand_length(self) -> float:
        """Wrist to middle fingertip in the flat hand (metres)."""
        return float(np.linalg.norm(forward_kinematics_local(np.zeros(20), self)[12] - self.wrist))


def _default_rest_rotvecs() -> np.ndarray:
    # Fingers straight and parallel to the palm's long axis (the zero of abduction that
    # tracking.ik.calibrate_shape also uses); the thumb points 45 deg towards +x and is
    # pronated 50 deg about its own axis so that its flexion curls across the palm
    # towards the little finger.
    R = np.broadcast_to(np.eye(3), (5, 3, 3)).copy()
    R[0] = rot_z(np.deg2rad(45.0)) @ rot_y(np.deg2rad(50.0))
    return matrix_to_rotvec(R)


def default_shape() -> HandShape:
    """A default adult right hand, hand length (wrist to middle tip) about 18.6 cm.

    Bone lengths are joint-centre distances of an average adult hand (phalanx lengths
    after Alexander & Viktor 2010 / Buryanov & Kotiuk 2010 plus fingertip soft tissue
    for the distal segment), close to the MANO mean hand; the palm is an approximate
    average MANO palm. Positions are placed so that the palm centre is the origin.
    """
    wrist = np.array([0.0, 0.0, 0.0])
    mcp = np.array(
        [
            [0.026, -0.086, 0.0],  # index
            [0.004, -0.089, 0.0],  # middle
            [-0.016, -0.084, 0.0],  # ring
            [-0.034, -0.075, 0.0],  # little
        ]
    )
    cmc = np.array([0.024, -0.022, -0.008])
    lengths = np.array(
        [
            [0.040, 0.032, 0.030],
            [0.040, 0.024, 0.022],
            [0.045, 0.028, 0.024],
            [0.041, 0.027, 0.024],
            [0.032, 0.020, 0.021],
        ]
    )
    return canonical_shape(wrist, np.vstack([cmc, mcp]), rotvec_to_matrix(_default_rest_rotvecs()), lengths)


def canonical_shape(
    wrist: np.ndarray,
    bases: np.ndarray,
    rest_frames: np.ndarray,
    bone_lengths: np.ndarray,
    joint_tilts: np.ndarray | None = None,
) -> HandShape:
    """A shape from palm points and rest frames (3 x 3 rotations) given in any frame.

    Points and frames are moved into the palm frame of ``palm_frame`` (origin at the
    palm centre), so that the pose translation is that documented point.
    """
    pts = np.zeros((21, 3))
    pts[0] = wrist
    pts[FINGER_KEYPOINTS[:, 0]] = bases
    centre, R = palm_frame(pts)
    return HandShape(
        wrist=(np.asarray(wrist) - centre) @ R,
        bases=(np.asarray(bases) - centre) @ R,
        rest_rotvecs=matrix_to_rotvec(R.T @ np.asarray(rest_frames)),
        bone_lengths=bone_lengths,
        joint_tilts=np.zeros((5, 2, 3)) if joint_tilts is None else joint_tilts,
    )


_DEFAULT: HandShape | None = None


def _shape_or_default(shape: HandShape | None) -> HandShape:
    global _DEFAULT
    if shape is not None:
        return shape
    if _DEFAULT is None:
        _DEFAULT = default_shape()
    return _DEFAULT


def clip_to_limits(poses: np.ndarray) -> np.ndarray:
    """Poses (..., 27) with finger angles clipped to ``[POSE_LOWER, POSE_UPPER]`` (a new array)."""
    poses = np.asarray(poses, dtype=float)
    if poses.shape[-1:] != (N_POSE,):
        raise ValueError(f"poses must have shape (..., {N_POSE}), got {poses.shape}")
    return np.clip(poses, POSE_LOWER, POSE_UPPER)


def neutral_pose(translation: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.5)) -> np.ndarray:
    """The flat open hand at identity rotation, palm centre at ``translation`` (27,)."""
    pose = np.zeros(N_POSE)
    pose[:3] = translation
    pose[3] = 1.0
    return pose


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


def _cos_sin(angle: np.ndarray, ws: "_Scratch | None" = None) -> tuple[np.ndarray, np.ndarray]:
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


def _check_poses(poses: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
    poses = np.asarray(poses, dtype=float)
    if poses.shape[-1:] != (N_POSE,):
        raise ValueError(f"poses must have shape (..., {N_POSE}), got {poses.shape}")
    return poses.reshape(-1, N_POSE), poses.shape[:-1]


def forward_kinematics_numpy(poses: np.ndarray, shape: HandShape | None = None) -> np.ndarray:
    """numpy reference of ``forward_kinematics``."""
    shape = _shape_or_default(shape)
    flat, batch = _check_poses(poses)
    return _joints_out(_solve(flat, shape).X, batch)


def forward_kinematics_local(angles: np.ndarray, shape: HandShape | None = None) -> np.ndarray:
    """Joints (..., 21, 3) in the palm frame for finger angles (..., 20)."""
    angles = np.asarray(angles, dtype=float)
    if angles.shape[-1:] != (N_FINGER_ANGLES,):
        raise ValueError(f"angles must have shape (..., {N_FINGER_ANGLES}), got {angles.shape}")
    batch = angles.shape[:-1]
    flat = np.zeros((int(np.prod(batch, dtype=int)), N_POSE))
    flat[:, 3] = 1.0
    flat[:, 7:] = angles.reshape(-1, N_FINGER_ANGLES)
    return forward_kinematics(flat, shape).reshape(batch + (21, 3))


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


def forward_kinematics_jacobian_numpy(poses: np.ndarray, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of ``forward_kinematics_jacobian``."""
    return _jacobian(poses, shape, True)


def forward_kinematics_jacobian_local_numpy(poses: np.ndarray, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of ``forward_kinematics_jacobian_local``."""
    return _jacobian(poses, shape, False)


def apply_increment_numpy(poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """numpy reference of ``apply_increment``."""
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


def project_keypoints_numpy(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> np.ndarray:
    """numpy reference of ``project_keypoints``."""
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


def projected_jacobian_numpy(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of ``projected_jacobian``."""
    return _projected(poses, camera, shape, True)


def projected_jacobian_local_numpy(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of ``projected_jacobian_local``."""
    return _projected(poses, camera, shape, False)


# --------------------------------------------------------------------------- compiled API
#
# The functions every caller uses run the compiled kernels of ``tracking.kernels``; the
# ``*_numpy`` functions above are their references (tests compare the two). numba is
# imported on the first call, so that importing this module (every recording does) stays
# light.

_KERNELS = None


def compiled():
    """The module ``tracking.kernels``, imported (with numba) on the first call."""
    global _KERNELS
    if _KERNELS is None:
        from handreplay.tracking import kernels

        _KERNELS = kernels
    return _KERNELS


def kernel_array(a: ArrayLike) -> np.ndarray:
    """``a`` (an array or anything ``np.array`` takes) as a writable C-contiguous float64 array, a copy
    only where it is not one: every kernel then sees one array type and numba compiles (and caches) one
    version of it. The check is one type test and one flags lookup: the filters pass some twenty arrays
    a frame."""
    if type(a) is np.ndarray and a.dtype == np.float64:
        flags = a.flags
        if flags.c_contiguous and flags.writeable:
            return a
    return np.array(a, dtype=np.float64, order="C")


def _flat(poses: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
    flat, batch = _check_poses(poses)
    return kernel_array(flat), batch


def camera_array(camera: Camera) -> np.ndarray:
    """(fx, fy, cx, cy) as the kernels take a camera."""
    return np.array([camera.fx, camera.fy, camera.cx, camera.cy], dtype=np.float64)


def forward_kinematics(poses: np.ndarray, shape: HandShape | None = None) -> np.ndarray:
    """Camera-frame joints (..., 21, 3), metres, of poses (..., 27); the quaternion is normalised."""
    kin = _shape_or_default(shape)._kin
    flat, batch = _flat(poses)
    out = np.empty((flat.shape[0], N_KEYPOINTS, 3))
    compiled().forward_kinematics(flat, kin.E, kin.L, kin.T, kin.has_tilt, out)
    return out.reshape(batch + (N_KEYPOINTS, 3))


def project_keypoints(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> np.ndarray:
    """Pixel coordinates (..., 21, 2) of the joints of poses (..., 27) through ``camera``."""
    kin = _shape_or_default(shape)._kin
    flat, batch = _flat(poses)
    out = np.empty((flat.shape[0], N_KEYPOINTS, 2))
    compiled().project(flat, kin.E, kin.L, kin.T, kin.has_tilt, camera_array(camera), out)
    return out.reshape(batch + (N_KEYPOINTS, 2))


_NO_CAMERA = np.array([1.0, 1.0, 0.0, 0.0])


def _jacobian_kernel(poses: np.ndarray, shape: HandShape | None, camera: Camera | None,
                     raw_quaternion: bool) -> tuple[np.ndarray, np.ndarray]:
    kin = _shape_or_default(shape)._kin
    flat, batch = _flat(poses)
    d = 3 if camera is None else 2
    n_par = N_POSE if raw_quaternion else N_INCREMENT
    X = np.empty((flat.shape[0], N_KEYPOINTS, d))
    J = np.zeros((flat.shape[0], N_KEYPOINTS, d, n_par))
    cam = _NO_CAMERA if camera is None else camera_array(camera)
    compiled().jacobian(flat, kin.E, kin.L, kin.T, kin.has_tilt, cam, raw_quaternion, camera is not None, X, J)
    return X.reshape(batch + X.shape[1:]), J.reshape(batch + J.shape[1:])


def forward_kinematics_jacobian(poses: np.ndarray, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Joints (N, 21, 3) and d joints / d pose (N, 21, 3, 27) of poses (N, 27).

    Quaternion columns differentiate the FK of the *normalised* quaternion with respect
    to the raw components (so ``J[..., 3:7] @ q == 0``).
    """
    return _jacobian_kernel(poses, shape, None, True)


def forward_kinematics_jacobian_local(poses: np.ndarray, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Joints (N, 21, 3) and their Jacobian (N, 21, 3, 26) w.r.t. the local increment.

    Increment ``delta`` (26,) = [dt (3), rotation vector dr (3) in the camera frame,
    20 angle steps]: see ``apply_increment``. ``dX/ddr = -[X - t]x``.
    """
    return _jacobian_kernel(poses, shape, None, False)


def projected_jacobian(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 21, 2) and d pixels / d pose (N, 21, 2, 27) of poses (N, 27)."""
    return _jacobian_kernel(poses, shape, camera, True)


def projected_jacobian_local(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 21, 2) and their Jacobian (N, 21, 2, 26) w.r.t. the local increment.

    A single pose (27,) gives (21, 2) pixels and a (21, 2, 26) Jacobian.
    """
    return _jacobian_kernel(poses, shape, camera, False)


def apply_increment(poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Poses (..., 27) moved by increments (..., 26): ``t += dt``, ``q = exp(dr) * q``, angles += d.

    The result's quaternion is unit with ``qw >= 0``; angles are not clipped. Poses and
    increments broadcast against each other.
    """
    poses = np.asarray(poses, dtype=float)
    delta = np.asarray(delta, dtype=float)
    if poses.shape[-1:] != (N_POSE,) or delta.shape[-1:] != (N_INCREMENT,):
        raise ValueError(f"apply_increment needs poses (..., {N_POSE}) and increments (..., {N_INCREMENT}), "
                         f"got {poses.shape} and {delta.shape}")
    batch = np.broadcast_shapes(poses.shape[:-1], delta.shape[:-1])
    p = kernel_array(np.broadcast_to(poses, batch + (N_POSE,)).reshape(-1, N_POSE))
    d = kernel_array(np.broadcast_to(delta, batch + (N_INCREMENT,)).reshape(-1, N_INCREMENT))
    out = np.empty((p.shape[0], N_POSE))
    compiled().apply_increment(p, d, out)
    return out.reshape(batch + (N_POSE,))


def palm_frame(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Palm centre (..., 3) and rotation (..., 3, 3) (palm -> joints' frame) of joints (..., 21, 3).

    Centre: midpoint of the wrist and the centroid of the four finger MCPs. Columns:
    x along index-minus-little MCP made orthogonal to y, y from the MCP centroid to the
    wrist, z = x cross y. This is the model's hand-local frame for a right hand.
    """
    joints = np.asarray(joints, dtype=float)
    wrist = joints[..., 0, :]
    mcp = joints[..., [5, 9, 13, 17], :]
    mcp_c = mcp.mean(axis=-2)
    centre = 0.5 * (wrist + mcp_c)
    y = wrist - mcp_c
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    x = joints[..., 5, :] - joints[..., 17, :]
    x = x - np.sum(x * y, axis=-1, keepdims=True) * y
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return centre, np.stack([x, y, z], axis=-1)


def keep_heap_memory(top_pad_bytes: int = 64 << 20) -> bool:
    """Ask glibc to keep freed heap memory (``mallopt(M_TOP_PAD)``); True if applied.

    Forward kinematics and projection reuse per-thread work arrays, but the Jacobians
    and every caller's own numpy code allocate temporaries of hundreds of kB. By
    default glibc returns freed memory at the top of the heap to the OS at once, so
    each such call pays page faults for fresh pages: before the work arrays, this more
    than doubled FK + projection of 1000 poses here (1.3-2 ms against 0.5-0.8 ms).
    This is a process-wide setting, so the library never applies it by itself:
    command-line entry points and benchmarks call it. Returns False where glibc's
    ``mallopt`` is not available.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_top_pad = -2
    return bool(mallopt(m_top_pad, int(top_pad_bytes)))
