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

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from handreplay.tracking import kernels
from handreplay.tracking.camera import Camera
from handreplay.tracking.rotations import matrix_to_rotvec, rot_y, rot_z, rotvec_to_matrix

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
    matrix product rotates all of them into the camera frame. ``reach``, ``tilts`` and
    ``lengths`` are the layout of the numpy references (``tests/reference/hand_model.py``),
    kept here with the rest (a run's digest covers every field of a shape).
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
    def from_arrays(cls, d: Mapping[str, np.ndarray]) -> HandShape:
        """Inverse of ``to_arrays``; ``joint_tilts`` may be absent (zero). ValueError on bad keys/shapes."""
        keys = set(d)
        required = set(_FIELDS) - {"joint_tilts"}
        if not required <= keys or not keys <= set(_FIELDS):
            raise ValueError(f"HandShape arrays need keys {sorted(_FIELDS)}, got {sorted(keys)}")
        return cls(**{k: np.asarray(v, dtype=np.float64) for k, v in d.items()})

    def scaled(self, factor: float) -> HandShape:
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


def _check_poses(poses: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
    poses = np.asarray(poses, dtype=float)
    if poses.shape[-1:] != (N_POSE,):
        raise ValueError(f"poses must have shape (..., {N_POSE}), got {poses.shape}")
    return poses.reshape(-1, N_POSE), poses.shape[:-1]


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


# --------------------------------------------------------------------------- compiled API
#
# The functions every caller uses run the compiled kernels of ``tracking.kernels.hand``; their
# numpy references are in ``tests/reference/hand_model.py`` (tests compare the two). The kernel
# module, and numba, are imported on the first call (``tracking.kernels``), so that importing
# this module (every recording does) stays light.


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
    kernels.hand.forward_kinematics(flat, kin.E, kin.L, kin.T, kin.has_tilt, out)
    return out.reshape(batch + (N_KEYPOINTS, 3))


def project_keypoints(poses: np.ndarray, camera: Camera, shape: HandShape | None = None) -> np.ndarray:
    """Pixel coordinates (..., 21, 2) of the joints of poses (..., 27) through ``camera``."""
    kin = _shape_or_default(shape)._kin
    flat, batch = _flat(poses)
    out = np.empty((flat.shape[0], N_KEYPOINTS, 2))
    kernels.hand.project(flat, kin.E, kin.L, kin.T, kin.has_tilt, camera_array(camera), out)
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
    kernels.hand.jacobian(flat, kin.E, kin.L, kin.T, kin.has_tilt, cam, raw_quaternion, camera is not None, X, J)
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
    if poses.shape == (N_POSE,) and delta.shape == (N_INCREMENT,):
        # One pose, one increment: lm's free fit asks for this a dozen times a frame, and the broadcast
        # below costs ten times the kernel (15 us against 1.5).
        out = np.empty((1, N_POSE))
        kernels.hand.apply_increment(kernel_array(poses)[None], kernel_array(delta)[None], out)
        return out[0]
    if poses.shape[-1:] != (N_POSE,) or delta.shape[-1:] != (N_INCREMENT,):
        raise ValueError(f"apply_increment needs poses (..., {N_POSE}) and increments (..., {N_INCREMENT}), "
                         f"got {poses.shape} and {delta.shape}")
    batch = np.broadcast_shapes(poses.shape[:-1], delta.shape[:-1])
    p = kernel_array(np.broadcast_to(poses, batch + (N_POSE,)).reshape(-1, N_POSE))
    d = kernel_array(np.broadcast_to(delta, batch + (N_INCREMENT,)).reshape(-1, N_INCREMENT))
    out = np.empty((p.shape[0], N_POSE))
    kernels.hand.apply_increment(p, d, out)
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
