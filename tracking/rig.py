"""Several calibrated cameras in one rig frame: extrinsics, projection into every view, triangulation.

The rig frame is camera 0's camera frame (OpenCV axes, metres): a one-camera recording is a rig of
one camera at the identity, and everything a recording states in "the camera frame" (ground-truth
poses and joints, a tracker's estimate) is in the rig frame. Camera ``c`` sits in the rig with the
pose ``(position, orientation)``: a point ``x_c`` of its own frame is ``R(orientation) x_c +
position`` in the rig, which is what a ``foxglove.FrameTransform`` from the rig frame (parent) to
the camera's frame (child) holds. Its extrinsics, rig -> camera, are the inverse:
``x_c = R^T (x - position)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.rotations import matrix_to_quat, quat_to_matrix

IDENTITY_ORIENTATION = (1.0, 0.0, 0.0, 0.0)
ORIGIN = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RigCamera:
    """A pinhole camera and its pose in the rig frame (``orientation`` a unit quaternion w, x, y, z).

    The pose is stored as given (tuples of floats), so that a recording's ``/tf`` round-trips it
    exactly; ``rotation`` and ``translation`` are the extrinsics derived from it.
    """

    camera: Camera
    position: tuple[float, float, float] = ORIGIN
    orientation: tuple[float, float, float, float] = IDENTITY_ORIENTATION

    def __post_init__(self) -> None:
        position = tuple(float(v) for v in self.position)
        orientation = tuple(float(v) for v in self.orientation)
        if len(position) != 3 or not np.all(np.isfinite(position)):
            raise ValueError(f"camera position must be 3 finite values, got {self.position}")
        if len(orientation) != 4 or not np.all(np.isfinite(orientation)):
            raise ValueError(f"camera orientation must be 4 finite values, got {self.orientation}")
        if abs(float(np.linalg.norm(orientation)) - 1.0) > 1e-6:
            raise ValueError(f"camera orientation {orientation} is not a unit quaternion")
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "orientation", orientation)

    @classmethod
    def from_extrinsics(cls, camera: Camera, rotation: np.ndarray, translation: np.ndarray) -> RigCamera:
        """The camera whose extrinsics are ``x_c = rotation @ x + translation`` (OpenCV's R, t)."""
        R = np.asarray(rotation, dtype=float)
        t = np.asarray(translation, dtype=float)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"rotation must be 3 x 3 and translation (3,), got {R.shape} and {t.shape}")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("rotation is not a rotation matrix")
        q = matrix_to_quat(R.T)
        return cls(camera, tuple(-(R.T @ t)), tuple(q / np.linalg.norm(q)))

    @classmethod
    def looking_at(cls, camera: Camera, position: np.ndarray, target: np.ndarray,
                   down: tuple[float, float, float] = (0.0, 1.0, 0.0)) -> RigCamera:
        """A camera at ``position`` whose optical axis (z) points at ``target``, image y along ``down``."""
        position = np.asarray(position, dtype=float)
        z = np.asarray(target, dtype=float) - position
        z /= np.linalg.norm(z)
        x = np.cross(np.asarray(down, dtype=float), z)
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("the viewing direction is parallel to 'down'")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        q = matrix_to_quat(np.stack([x, y, z], axis=1))  # columns: the camera's axes in the rig
        return cls(camera, tuple(position), tuple(q / np.linalg.norm(q)))

    @property
    def is_origin(self) -> bool:
        """Whether the camera's frame is the rig frame (camera 0 of every rig)."""
        return self.position == ORIGIN and self.orientation == IDENTITY_ORIENTATION

    @property
    def rotation(self) -> np.ndarray:
        """Extrinsic rotation rig -> camera (3, 3): ``x_c = rotation @ x + translation``."""
        return quat_to_matrix(np.array(self.orientation)).T

    @property
    def translation(self) -> np.ndarray:
        """Extrinsic translation (3,) rig -> camera."""
        return -(self.rotation @ np.array(self.position))

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) rig-frame points in this camera's frame."""
        points = np.asarray(points, dtype=float)
        if self.is_origin:
            return points
        return (points - np.array(self.position)) @ quat_to_matrix(np.array(self.orientation))

    def project(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) rig-frame points to (..., 2) pixels of this camera."""
        return self.camera.project(self.to_camera(points))

    def projection_matrix(self) -> np.ndarray:
        """The 3 x 4 matrix ``K [R | t]`` (homogeneous rig point -> homogeneous pixel)."""
        return self.camera.K @ np.hstack([self.rotation, self.translation[:, None]])


@dataclass(frozen=True)
class Rig:
    """The cameras of a recording, camera 0 at the rig frame's origin."""

    cameras: tuple[RigCamera, ...]

    def __post_init__(self) -> None:
        cameras = tuple(self.cameras)
        if not cameras:
            raise ValueError("a rig needs at least one camera")
        if not cameras[0].is_origin:
            raise ValueError("camera 0 of a rig must be at the rig frame's origin (its frame is the rig frame)")
        object.__setattr__(self, "cameras", cameras)

    @classmethod
    def single(cls, camera: Camera) -> Rig:
        """The rig of a one-camera recording."""
        return cls((RigCamera(camera),))

    def __len__(self) -> int:
        return len(self.cameras)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) rig-frame points to (n_cameras, ..., 2) pixels, one image per camera."""
        return np.stack([c.project(points) for c in self.cameras])

    def triangulate(self, uv: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        """Rig-frame points (..., 3) from their pixels in every camera (n_cameras, ..., 2), by linear least squares.

        The direct linear transform: each camera with weight > 0 adds two rows ``u P_3 - P_1``,
        ``v P_3 - P_2`` (scaled by its weight, e.g. a keypoint's confidence); the point is the right
        singular vector of the smallest singular value. Points seen by fewer than two cameras come
        back NaN.
        """
        uv = np.asarray(uv, dtype=float)
        n = len(self.cameras)
        if uv.shape[0] != n or uv.shape[-1] != 2:
            raise ValueError(f"uv must be ({n}, ..., 2), got {uv.shape}")
        batch = uv.shape[1:-1]
        w = np.ones((n, *batch)) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), (n, *batch))
        P = np.stack([c.projection_matrix() for c in self.cameras])  # (n, 3, 4)
        flat_uv = uv.reshape(n, -1, 2)
        flat_w = np.where(np.isfinite(flat_uv).all(axis=-1), w.reshape(n, -1), 0.0)
        flat_uv = np.where(flat_w[..., None] > 0, flat_uv, 0.0)
        # rows (points, 2n, 4)
        rows_u = flat_uv[..., 0, None] * P[:, None, 2, :] - P[:, None, 0, :]
        rows_v = flat_uv[..., 1, None] * P[:, None, 2, :] - P[:, None, 1, :]
        A = np.concatenate([rows_u, rows_v], axis=0)  # (2n, points, 4)
        # Rows of unit length first, so that a far camera's large entries do not outweigh a near one;
        # then each camera's weight.
        A = A / np.maximum(np.linalg.norm(A, axis=-1, keepdims=True), 1e-300)
        A = (A * np.concatenate([flat_w, flat_w])[..., None]).transpose(1, 0, 2)
        _, _, vt = np.linalg.svd(A)
        X = vt[:, -1, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            points = X[:, :3] / X[:, 3:]
        seen = (flat_w > 0).sum(axis=0) >= 2
        points[~seen] = np.nan
        return points.reshape(*batch, 3)


def ring_rig(camera: Camera, centre: np.ndarray, azimuths_deg: np.ndarray, elevations_deg: np.ndarray) -> Rig:
    """Camera 0 (``camera``) at the origin and one more camera per azimuth, all looking at ``centre``.

    Camera ``c`` (1, 2, ...) has camera 0's intrinsics and sits at camera 0's distance from ``centre``:
    camera 0's position seen from ``centre`` raised by ``elevations_deg[c-1]`` (positive: up, toward
    -y) about the x axis, then turned by ``azimuths_deg[c-1]`` about the vertical (y, image down)
    through ``centre``; each camera's image "down" is in the plane of its axis and y (no roll).
    """
    from handreplay.tracking.rotations import rot_x, rot_y

    centre = np.asarray(centre, dtype=float)
    azimuths, elevations = np.deg2rad(np.asarray(azimuths_deg, float)), np.deg2rad(np.asarray(elevations_deg, float))
    if azimuths.shape != elevations.shape or azimuths.ndim != 1:
        raise ValueError("one elevation per azimuth is needed")
    cameras = [RigCamera(camera)]
    for azimuth, elevation in zip(azimuths, elevations):
        offset = rot_y(azimuth) @ rot_x(-elevation) @ -centre  # camera 0 sits at -centre from the centre
        cameras.append(RigCamera.looking_at(camera, centre + offset, centre))
    return Rig(tuple(cameras))
