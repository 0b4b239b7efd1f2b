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
one-camera tracker computes exactly what it computed before there were rigs.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.rig import RigCamera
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


__all__ = ["extrinsic_arrays", "increment_map", "pose_in_camera", "rig_increment_jacobian", "rig_increment_terms", "view_cameras"]
