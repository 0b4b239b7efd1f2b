"""A rig-frame hand pose seen from each camera of a rig: the pose in the camera's frame, and the increment map.

Trackers estimate the pose in the rig frame (camera 0's frame, ``tracking.rig``). Camera ``c`` with
extrinsics ``x_c = R x + t`` sees the hand at the pose whose global part is ``(R t_pose + t, q_R q)``
and whose finger angles are the same: the hand model's kernels (projection, local Jacobians) then
work unchanged in that camera, which is how every tracker fuses views (``pose_in_camera``).

The local increment of ``hand_model.apply_increment`` (``t += dt``, ``q = exp(dr) q``, angles +=
d) maps linearly between frames: a rig-frame increment ``(dt, dr, d)`` is the camera-frame
increment ``(R dt, R dr, d)`` (``exp(R dr) q_R = q_R exp(dr)``). A Jacobian with respect to the
camera-frame increment becomes one with respect to the rig-frame increment by multiplying its
translation and rotation columns by ``R`` (``rig_increment_jacobian``); a Gauss-Newton gradient
``g`` and Hessian ``H`` in the camera's increment become ``B^T g`` and ``B^T H B`` with
``B = diag(R, R, I)`` (``rig_increment_terms``).

A camera at the rig's origin (camera 0 of every rig) is passed through untouched, so that a
one-camera tracker computes exactly what it computed before there were rigs. ``initial_pose_views``
starts a track from every view of its first frame.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import POSE_LOWER, POSE_UPPER, HandShape, neutral_pose
from handreplay.tracking.ik import PALM_KEYPOINTS, kabsch
from handreplay.tracking.keypoint_fit import DEFAULT_SIGMA_PX, MIN_START_KEYPOINTS, initial_pose, pose_log_likelihood
from handreplay.tracking.rig import Rig, RigCamera
from handreplay.tracking.rotations import matrix_to_quat
from handreplay.tracking.tracker import Observation


def view_cameras(camera: Camera, observation: Observation) -> list[RigCamera]:
    """The camera of every view of ``observation``: ``camera`` (camera 0's intrinsics, at the rig's origin) first."""
    cameras = [_origin(camera)]
    for c, view in enumerate(observation.views, start=1):
        if view.camera is None:
            raise ValueError(f"view {c} of the observation has no camera")
        cameras.append(view.camera)
    return cameras


@lru_cache(maxsize=64)
def _origin(camera: Camera) -> RigCamera:
    return RigCamera(camera)


@lru_cache(maxsize=256)
def _extrinsics(camera: RigCamera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """R (3, 3), t (3,) rig -> camera, the matrix (4, 4) of q -> q_R q, and ``increment_map`` (26, 26): computed once
    per camera (a tracker asks for them several times a frame)."""
    R, t = camera.rotation, camera.translation
    w, x, y, z = camera.orientation
    a, b, c, d = w, -x, -y, -z  # q_R, the conjugate of the camera's orientation
    left = np.array([[a, -b, -c, -d], [b, a, -d, c], [c, d, a, -b], [d, -c, b, a]])
    B = np.eye(26)
    B[0:3, 0:3] = R
    B[3:6, 3:6] = R
    for array in (R, t, left, B):
        array.setflags(write=False)
    return R, t, left, B


def extrinsic_arrays(cameras: list[RigCamera]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per camera: R (V, 3, 3), t (V, 3), the matrix of q -> q_R q (V, 4, 4) and ``increment_map`` (V, 26, 26), as
    compiled kernels take them (``kernels.particle.views_refine``); the identity for a camera at the origin."""
    parts = [(np.eye(3), np.zeros(3), np.eye(4), np.eye(26)) if c.is_origin else _extrinsics(c) for c in cameras]
    return tuple(np.ascontiguousarray(np.stack(p)) for p in zip(*parts))  # type: ignore[return-value]


def pose_in_camera(poses: np.ndarray, camera: RigCamera) -> np.ndarray:
    """Rig-frame poses (..., 27) as ``camera`` sees them (its frame); the same array for a camera at the origin.

    The quaternion is ``q_R q`` as it comes (unit up to rounding, either sign): what the hand model's kernels read."""
    poses = np.asarray(poses, dtype=float)
    if camera.is_origin:
        return poses
    R, t, left, _ = _extrinsics(camera)
    out = poses.copy()
    out[..., 0:3] = poses[..., 0:3] @ R.T + t
    out[..., 3:7] = poses[..., 3:7] @ left.T
    return out


def pose_from_camera(poses: np.ndarray, camera: RigCamera) -> np.ndarray:
    """The inverse of ``pose_in_camera``: poses (..., 27) in ``camera``'s frame as rig-frame poses."""
    poses = np.asarray(poses, dtype=float)
    if camera.is_origin:
        return poses
    R, t, left, _ = _extrinsics(camera)
    out = poses.copy()
    out[..., 0:3] = (poses[..., 0:3] - t) @ R
    out[..., 3:7] = poses[..., 3:7] @ left  # left is orthogonal: its inverse is its transpose
    return out


def rig_increment_jacobian(J: np.ndarray, camera: RigCamera) -> np.ndarray:
    """A Jacobian (..., 26) w.r.t. the camera-frame local increment as one w.r.t. the rig-frame increment (in place)."""
    if camera.is_origin:
        return J
    R = _extrinsics(camera)[0]
    J[..., 0:3] = J[..., 0:3] @ R
    J[..., 3:6] = J[..., 3:6] @ R
    return J


def increment_map(camera: RigCamera) -> np.ndarray:
    """B (26, 26): camera-frame increment = B rig-frame increment (``diag(R, R, I)``); read-only."""
    return _extrinsics(camera)[3]


def rig_increment_terms(g: np.ndarray, H: np.ndarray, camera: RigCamera) -> tuple[np.ndarray, np.ndarray]:
    """Gradients (m, 26) and Hessians (m, 26, 26) in the camera's increment as ``(B^T g, B^T H B)`` in the rig's."""
    B = increment_map(camera)
    return g @ B, B.T @ H @ B




def initial_pose_views(observation: Observation, camera: Camera, shape: HandShape,
                       sigma_px: float = DEFAULT_SIGMA_PX) -> np.ndarray:
    """A first pose (27,) explaining every view of the first frame: ``keypoint_fit.initial_pose`` in each camera that
    shows enough keypoints (brought into the rig frame), or the palm of the keypoints triangulated from the views,
    whichever explains all views best (the summed robust keypoint cost).

    Camera 0 may see the hand barely (4 keypoints at the edge of the image, DexYCB's first frames) or cannot
    tell a palm from its mirror image: a start 170 mm off that the lost-track recovery caught a frame later.
    The triangulated palm (``ik.kabsch`` on the wrist and the finger bases seen by two views, the fingers at
    mid-range) has the depth and the side the views agree on.
    """
    cameras = view_cameras(camera, observation)
    views = observation.all_views
    candidates = []
    for rc, view in zip(cameras, views):
        if view.n_visible >= MIN_START_KEYPOINTS:
            own = view if rc.is_origin else Observation(view.keypoints, view.confidence)
            candidates.append(pose_from_camera(initial_pose(own, rc.camera, shape, sigma_px=sigma_px)[0], rc))
    points = Rig(tuple(cameras)).triangulate(np.stack([view.keypoints for view in views]),
                                             np.stack([view.confidence for view in views]))
    seen = np.flatnonzero(np.isfinite(points[PALM_KEYPOINTS]).all(axis=1))
    if seen.size >= 3:
        model = np.vstack([shape.wrist, shape.bases])[seen]
        R, t = kabsch(model, points[PALM_KEYPOINTS][seen][None])
        palm = neutral_pose(t[0])
        palm[3:7] = matrix_to_quat(R[0])
        palm[7:] = 0.5 * (POSE_LOWER[7:] + POSE_UPPER[7:]).clip(-0.3, 0.3)
        candidates.append(palm)
    if not candidates:
        raise ValueError(f"the first observation shows fewer than {MIN_START_KEYPOINTS} keypoints in every view")

    return min(candidates, key=lambda pose: views_cost(pose, observation, camera, shape, sigma_px)).copy()


def views_cost(pose: np.ndarray, observation: Observation, camera: Camera, shape: HandShape,
               sigma_px: float = DEFAULT_SIGMA_PX) -> float:
    """The robust keypoint cost (``keypoint_fit.log_likelihood``, negated) of a rig-frame pose (27,), summed over views."""
    return -float(sum(pose_log_likelihood(pose_in_camera(pose[None], rc), view, rc.camera, shape, sigma_px)[0]
                      for rc, view in zip(view_cameras(camera, observation), observation.all_views)))


__all__ = ["extrinsic_arrays", "increment_map", "initial_pose_views", "pose_from_camera", "pose_in_camera",
           "rig_increment_jacobian", "rig_increment_terms", "view_cameras", "views_cost"]
