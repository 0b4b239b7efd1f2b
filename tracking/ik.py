"""Inverse kinematics: hand shapes and poses from 3D joint sequences (pure numerics).

``calibrate_shape`` measures a subject's hand (bone lengths, palm, finger rest frames)
from the joints of one sequence; ``fit_poses`` fits the 27 pose parameters to every
frame by bounded least squares.

Solver: every frame is its own least-squares problem ``min_x sum_k w_k |FK(x)_k - J_k|^2``
within the joint limits. All frames are solved at once by the batched Levenberg-Marquardt
of ``tracking.levenberg_marquardt`` (batched 26 x 26 normal equations) on the local 26-DoF
increment of ``hand_model.apply_increment``; bounds are kept by projecting each step
onto the limits, with angles at a bound whose gradient points outwards frozen
(an active set), so the result is a bounded local minimum as with
``scipy.optimize.least_squares(method="trf")`` (checked in the tests) at a small
fraction of its per-frame cost. Each frame starts from a closed-form initialisation
(Kabsch alignment of the rigid palm points, then angles read off the bone directions),
which is already within a few millimetres; each frame is then solved once more from
the previous frame's (first-pass) solution (warm start), keeping the better minimum. ``init``
overrides the closed-form start (e.g. the caller's poses).
"""

from __future__ import annotations

import numpy as np

from handreplay.tracking.hand_model import (
    FINGER_BONES,
    FINGER_KEYPOINTS,
    N_INCREMENT,
    N_POSE,
    POSE_LOWER,
    POSE_UPPER,
    HandShape,
    apply_increment,
    canonical_shape,
    default_shape,
    forward_kinematics,
    forward_kinematics_jacobian_local,
    palm_frame,
)
from handreplay.tracking.levenberg_marquardt import Bounds, Damping, levenberg_marquardt, normal_equations
from handreplay.tracking.rotations import matrix_to_quat, matrix_to_rotvec, quat_to_matrix, rotvec_to_matrix

#: Keypoints of the rigid palm: wrist, thumb CMC and the four finger MCPs.
PALM_KEYPOINTS: np.ndarray = np.array([0, 1, 5, 9, 13, 17])

_ANGLE_LO = POSE_LOWER[7:]
_DEFAULT_THUMB_ROTVEC = default_shape().rest_rotvecs[0]
_ANGLE_HI = POSE_UPPER[7:]


def _check_joints(joints: np.ndarray) -> np.ndarray:
    joints = np.asarray(joints, dtype=float)
    if joints.ndim != 3 or joints.shape[1:] != (21, 3):
        raise ValueError(f"joints must have shape (T, 21, 3), got {joints.shape}")
    return joints


#: Shortest bone (m) and smallest palm area (m^2, |index-little MCP x wrist-MCP centroid|) of a
#: valid frame: below them the palm frame and the bone directions are undefined (e.g. a frame
#: of zeros). Real hands have bones of centimetres and palms of about 50 cm^2.
MIN_BONE_LENGTH = 1e-6
MIN_PALM_AREA = 1e-10


def valid_frames(joints: np.ndarray) -> np.ndarray:
    """(T,) True where all 21 joints of a frame are finite and the frame is not degenerate:
    every finger bone at least ``MIN_BONE_LENGTH`` long and the palm spanning at least
    ``MIN_PALM_AREA`` (its frame, ``hand_model.palm_frame``, is defined)."""
    joints = _check_joints(joints)
    finite = np.all(np.isfinite(joints), axis=(1, 2))
    safe = np.where(finite[:, None, None], joints, 0.0)
    bones = np.linalg.norm(safe[:, FINGER_BONES[:, 1]] - safe[:, FINGER_BONES[:, 0]], axis=-1)
    y = safe[:, 0] - safe[:, [5, 9, 13, 17]].mean(axis=1)
    x = safe[:, 5] - safe[:, 17]
    area = np.linalg.norm(np.cross(x, y), axis=-1)
    return finite & np.all(bones >= MIN_BONE_LENGTH, axis=1) & (area >= MIN_PALM_AREA)


def wrist_from_palm_centre(joints: np.ndarray) -> np.ndarray:
    """Joints with joint 0, given as a palm centre (as in STB), replaced by the implied wrist.

    With this model's palm centre ``c = (wrist + mean MCP) / 2`` the wrist is
    ``2 c - mean MCP``: the palm centre of the data becomes the model's palm centre.
    The implied wrist is a construction, not a measurement: exclude joint 0 from fit
    residuals (``weights``) when reporting errors.
    """
    joints = np.array(_check_joints(joints))
    mcp = joints[:, [5, 9, 13, 17]].mean(axis=1)
    joints[:, 0] = 2.0 * joints[:, 0] - mcp
    return joints


def kabsch(model: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations R (N, 3, 3) and translations t (N, 3) minimising sum |R m + t - o|^2.

    ``model`` (M, 3), ``observed`` (N, M, 3); proper rotations only (det +1).
    """
    model = np.asarray(model, dtype=float)
    observed = np.asarray(observed, dtype=float)
    mc = model.mean(axis=0)
    oc = observed.mean(axis=1)
    H = np.einsum("mi,nmj->nij", model - mc, observed - oc[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros_like(H)
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    t = oc - np.einsum("nij,j->ni", R, mc)
    return R, t


def _finger_frames(shape: HandShape) -> np.ndarray:
    return rotvec_to_matrix(shape.rest_rotvecs)  # (5, 3, 3), columns = axes


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def _angles_from_bones(bones: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Finger angles (N, 5, 4) read off bone vectors (N, 5, 3, 3) in the palm frame.

    In a finger's rest frame the model's k-th bone points along
    ``-(cos s_k (cos a e_y - sin a e_x) + sin s_k e_z)`` (s_k: summed flexion,
    a: abduction); the first bone gives a and s_1, later bones their flexion in the
    plane of ``u = cos a e_y - sin a e_x`` and ``e_z``. Exact without joint tilts.
    """
    w = -np.einsum("fij,nfki->nfkj", frames, bones)  # -bones in finger frames
    m1 = w[:, :, 0]
    a = np.arctan2(-m1[..., 0], m1[..., 1])
    # A base flexion past 90 degrees reads as (a + pi, pi - s1): take the branch whose
    # abduction is smaller in magnitude, which is the one inside the limits.
    a_alt = _wrap(a + np.pi)
    a = np.where(np.abs(a_alt) < np.abs(a), a_alt, a)
    s = np.empty(w.shape[:3])
    ca, sa = np.cos(a), np.sin(a)
    for k in range(3):
        along = w[:, :, k, 1] * ca - w[:, :, k, 0] * sa
        s[:, :, k] = np.arctan2(w[:, :, k, 2], along)
    out = np.empty(w.shape[:2] + (4,))
    out[..., 0] = a
    out[..., 1] = s[..., 0]
    out[..., 2] = _wrap(s[..., 1] - s[..., 0])
    out[..., 3] = _wrap(s[..., 2] - s[..., 1])
    return out


def _bones(points: np.ndarray) -> np.ndarray:
    """Bone vectors (N, 5, 3, 3) of each finger from points (N, 21, 3)."""
    chain = points[:, FINGER_KEYPOINTS]  # (N, 5, 4, 3)
    return np.diff(chain, axis=2)


def initial_poses(joints: np.ndarray, shape: HandShape) -> np.ndarray:
    """Closed-form poses (T, 27): Kabsch on the palm points, then analytic finger angles.

    Frames that are not ``valid_frames`` (non-finite or degenerate joints) give NaN rows.
    """
    joints = _check_joints(joints)
    ok = valid_frames(joints)
    out = np.full((joints.shape[0], N_POSE), np.nan)
    if not ok.any():
        return out
    obs = joints[ok]
    model = np.vstack([shape.wrist, shape.bases])
    R, t = kabsch(model, obs[:, PALM_KEYPOINTS])
    local = np.einsum("nji,nkj->nki", R, obs - t[:, None])  # R^T (o - t)
    angles = _angles_from_bones(_bones(local), _finger_frames(shape)).reshape(-1, 20)
    poses = np.empty((obs.shape[0], N_POSE))
    poses[:, 0:3] = t
    poses[:, 3:7] = matrix_to_quat(R)
    poses[:, 7:] = np.clip(angles, _ANGLE_LO, _ANGLE_HI)
    out[ok] = poses
    return out


def _cost(poses: np.ndarray, target: np.ndarray, w: np.ndarray, shape: HandShape) -> tuple[np.ndarray, np.ndarray]:
    r = forward_kinematics(poses, shape) - target
    return 0.5 * np.einsum("nki,nki,nk->n", r, r, w), r


#: Damping of the joint fit: mu / 3 after a success, 8 mu after a failure; above 1e10 no step helps.
_DAMPING = Damping(initial=1e-4, decrease=1.0 / 3.0, increase=8.0, minimum=1e-9, maximum=1e10)
_ANGLE_BOUNDS = Bounds(index=np.arange(6, N_INCREMENT), value=lambda x: x[:, 7:], lower=_ANGLE_LO, upper=_ANGLE_HI)


def _lm(
    poses: np.ndarray,
    target: np.ndarray,
    w: np.ndarray,
    shape: HandShape,
    max_iterations: int,
    ftol: float,
) -> np.ndarray:
    """Bounded Levenberg-Marquardt for a batch of independent frames (see module docstring)."""

    def cost(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return _cost(x, target[rows], w[rows], shape)[0]

    def model(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X, J = forward_kinematics_jacobian_local(x, shape)
        return normal_equations(J, X - target[rows], w[rows])

    def step(x: np.ndarray, delta: np.ndarray, rows: np.ndarray) -> np.ndarray:
        xn = apply_increment(x, delta)
        xn[:, 7:] = np.clip(xn[:, 7:], _ANGLE_LO, _ANGLE_HI)
        return xn

    return levenberg_marquardt(poses, cost, model, step, damping=_DAMPING, max_iterations=max_iterations, ftol=ftol,
                               min_cost=1e-20, bounds=_ANGLE_BOUNDS).x


def fit_poses(
    joints: np.ndarray,
    shape: HandShape | None = None,
    init: np.ndarray | None = None,
    *,
    weights: np.ndarray | None = None,
    max_iterations: int = 50,
    ftol: float = 1e-10,
    warm_start: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Fit poses (T, 27) to 3D joints (T, 21, 3) (metres, right hand); returns (poses, residual).

    ``residual`` (T,) is the mean Euclidean distance (m) between fitted and given joints
    of a frame, over joints with non-zero weight. ``weights`` (21,) or (T, 21) weight
    each joint's squared error (default 1; 0 excludes a joint, e.g. STB's palm centre).
    ``init`` (27,) or (T, 27) replaces the closed-form start. With ``warm_start`` every
    frame is solved a second time from the previous valid frame's first-pass solution
    (so that all frames still run as one batch) and keeps the better of the two minima:
    this rescues the rare frame whose closed-form start lies in another basin (e.g.
    abduction of a finger flexed near 90 degrees) and doubles the fitting time. Quaternion signs are continuous along the sequence
    (``q_t . q_{t-1} >= 0`` between valid frames). Frames that are not ``valid_frames`` get
    NaN poses and residuals. Finger angles stay within the joint limits.
    """
    joints = _check_joints(joints)
    shape = default_shape() if shape is None else shape
    T = joints.shape[0]
    w = np.ones((T, 21)) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), (T, 21)).copy()
    if np.any(w < 0.0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite and non-negative")
    ok = valid_frames(joints)
    poses = np.full((T, N_POSE), np.nan)
    residual = np.full(T, np.nan)
    if not ok.any():
        return poses, residual
    if init is None:
        start = initial_poses(joints[ok], shape)
    else:
        start = np.broadcast_to(np.asarray(init, dtype=float), (T, N_POSE))[ok].copy()
        if not np.all(np.isfinite(start)):
            raise ValueError("init must be finite on frames with valid joints")
        start[:, 7:] = np.clip(start[:, 7:], _ANGLE_LO, _ANGLE_HI)
    target, wk = joints[ok], w[ok]
    fitted = _lm(start, target, wk, shape, max_iterations, ftol)
    if warm_start and fitted.shape[0] > 1:
        second = _lm(fitted[:-1], target[1:], wk[1:], shape, max_iterations, ftol)
        c1, _ = _cost(fitted[1:], target[1:], wk[1:], shape)
        c2, _ = _cost(second, target[1:], wk[1:], shape)
        take = np.flatnonzero(c2 < c1) + 1
        fitted[take] = second[take - 1]
    _continuous_quaternions(fitted)
    poses[ok] = fitted
    residual[ok] = joint_residual(fitted, joints[ok], shape, w[ok])
    return poses, residual


def _continuous_quaternions(poses: np.ndarray) -> None:
    """Flip quaternion signs in place so that consecutive frames lie in one hemisphere.

    ``q`` and ``-q`` are the same rotation; filters and smoothers over a sequence need
    the sign that keeps ``q_t . q_{t-1} >= 0``. The first frame keeps ``qw >= 0``.
    """
    q = poses[:, 3:7]
    if q.shape[0] < 2:
        return
    dots = np.einsum("ni,ni->n", q[1:], q[:-1])
    sign = np.cumprod(np.where(dots < 0.0, -1.0, 1.0))
    q[1:] *= sign[:, None]


def joint_residual(poses: np.ndarray, joints: np.ndarray, shape: HandShape | None = None,
                   weights: np.ndarray | None = None) -> np.ndarray:
    """Mean Euclidean joint distance (m) per frame, over joints with non-zero weight."""
    d = np.linalg.norm(forward_kinematics(poses, shape) - np.asarray(joints, dtype=float), axis=-1)
    if weights is None:
        return d.mean(axis=-1)
    m = np.broadcast_to(np.asarray(weights) > 0.0, d.shape)
    return np.where(m, d, 0.0).sum(axis=-1) / np.maximum(m.sum(axis=-1), 1)


def _polar(M: np.ndarray) -> np.ndarray:
    """Nearest rotations to matrices M (..., 3, 3) (orthogonal Procrustes, det +1)."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def _finger_model_bones(angles: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Bones (N, 5, 3, 3) in each finger's rest frame for angles (N, 5, 4), no tilts."""
    a = angles[..., 0]
    s = np.cumsum(angles[..., 1:], axis=-1)
    ca, sa = np.cos(a)[..., None], np.sin(a)[..., None]
    cs, ss = np.cos(s), np.sin(s)
    out = np.empty(angles.shape[:2] + (3, 3))
    out[..., 0] = sa * cs
    out[..., 1] = -ca * cs
    out[..., 2] = -ss
    return out * lengths[None, :, :, None]


def _prior_frames() -> np.ndarray:
    """Anatomical rest frames in the palm frame, the calibration's prior.

    Fingers: straight and parallel to the palm's long axis (-y), flexion axis along x,
    i.e. the flat hand with the fingers together; the thumb: the default shape's thumb
    frame. On 25 DexYCB sequences of subjects 01-07 this zero put at most 3 % of any
    finger's fitted abductions at a limit, against up to 14 % with the wrist-to-MCP
    direction as zero.
    """
    frames = np.broadcast_to(np.eye(3), (5, 3, 3)).copy()
    frames[0] = rotvec_to_matrix(_DEFAULT_THUMB_ROTVEC)
    return frames


def calibrate_shape(
    joints: np.ndarray,
    *,
    iterations: int = 20,
    refine_iterations: int = 2,
    prior_weight: float = 0.1,
) -> HandShape:
    """A subject's HandShape from the joints (T, 21, 3) of one sequence (right hand, metres).

    Frames that are not ``valid_frames`` are ignored. Bone lengths are per-bone medians; the
    palm (wrist, CMC, MCPs) is the mean of its points in each frame's palm frame. Each
    finger's rest frame minimises the squared bone-vector error over all frames plus
    ``prior_weight`` (relative to the sum of squared bone lengths over all frames) times
    a pull towards the anatomical rest frame of ``_prior_frames``. The prior decides
    what the data cannot: the zero of abduction, and the flexion axis when a finger
    barely abducts in the sequence. With 1e-3 the thumb's frame drifted until a third
    of its CMC abductions sat at the limit (25 sequences of DexYCB subjects 01-07); 0.1
    left none there at the same residual. The frames are found by alternating
    closed-form angle estimates with an orthogonal Procrustes fit (``iterations``), then
    alternating full pose fits with the Procrustes step (``refine_iterations``).
    """
    joints = _check_joints(joints)
    obs = joints[valid_frames(joints)]
    if obs.shape[0] == 0:
        raise ValueError("calibrate_shape needs at least one valid frame (finite, non-degenerate joints)")
    bones = obs[:, FINGER_BONES[:, 1]] - obs[:, FINGER_BONES[:, 0]]
    lengths = np.median(np.linalg.norm(bones, axis=-1), axis=0).reshape(5, 3)
    centre, R = palm_frame(obs)
    local = np.einsum("nji,nkj->nki", R, obs - centre[:, None])
    palm = local[:, PALM_KEYPOINTS].mean(axis=0)
    shape = canonical_shape(palm[0], palm[1:], _prior_frames(), lengths)
    wrist, bases = shape.wrist, shape.bases
    prior = _prior_frames()
    scale = prior_weight * obs.shape[0] * np.sum(lengths**2, axis=1)
    # Every frame in the frame of the mean palm (Kabsch), as initial_poses does.
    Rk, tk = kabsch(np.vstack([wrist, bases]), obs[:, PALM_KEYPOINTS])
    observed = _bones(np.einsum("nji,nkj->nki", Rk, obs - tk[:, None]))
    frames = prior
    for _ in range(iterations):
        # Clipped: the frames must also put the sequence's poses inside the joint limits.
        angles = np.clip(_angles_from_bones(observed, frames), _ANGLE_LO.reshape(5, 4), _ANGLE_HI.reshape(5, 4))
        frames = _procrustes_frames(observed, _finger_model_bones(angles, lengths), prior, scale)
    shape = HandShape(wrist=wrist, bases=bases, rest_rotvecs=matrix_to_rotvec(frames), bone_lengths=lengths)
    for _ in range(refine_iterations):
        # Approximate poses suffice here: the frames move little between rounds.
        poses, _ = fit_poses(obs, shape, max_iterations=10, ftol=1e-6, warm_start=False)
        Rp = quat_to_matrix(poses[:, 3:7])
        observed = _bones(np.einsum("nji,nkj->nki", Rp, obs - poses[:, None, 0:3]))
        model = _finger_model_bones(poses[:, 7:].reshape(-1, 5, 4), lengths)
        frames = _procrustes_frames(observed, model, prior, scale)
        shape = HandShape(wrist=wrist, bases=bases, rest_rotvecs=matrix_to_rotvec(frames), bone_lengths=lengths)
    return shape


def _procrustes_frames(observed: np.ndarray, model: np.ndarray, prior: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """argmin_A sum |A m - o|^2 + scale |A - prior|_F^2 per finger: polar(sum o m^T + scale prior)."""
    C = np.einsum("nfki,nfkj->fij", observed, model) + scale[:, None, None] * prior
    return _polar(C)
