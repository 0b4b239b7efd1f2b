"""Pinhole camera in the OpenCV convention (x right, y down, z forward, metres, pixels).

Projection agrees with ``cv2.projectPoints`` with zero distortion (tested).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

DEFAULT_WIDTH = 640
DEFAULT_HEIGHT = 480


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics: focal lengths ``fx, fy`` and principal point ``cx, cy`` in pixels."""

    fx: float = 615.0
    fy: float = 615.0
    cx: float = 320.0
    cy: float = 240.0
    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT

    @property
    def K(self) -> np.ndarray:
        """3 x 3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, float | int]:
        """The intrinsics by name (for JSON metadata and summaries)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> Camera:
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3 x 3, got {K.shape}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project (..., 3) camera-frame points to (..., 2) pixels: u = fx x / z + cx."""
        points = np.asarray(points, dtype=float)
        inv_z = 1.0 / points[..., 2]
        uv = np.empty(points.shape[:-1] + (2,))
        uv[..., 0] = self.fx * points[..., 0] * inv_z + self.cx
        uv[..., 1] = self.fy * points[..., 1] * inv_z + self.cy
        return uv

    def project_jacobian(self, points: np.ndarray) -> np.ndarray:
        """d(u, v)/d(x, y, z) of ``project``, shape (..., 2, 3)."""
        points = np.asarray(points, dtype=float)
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        inv_z = 1.0 / z
        J = np.zeros(points.shape[:-1] + (2, 3))
        J[..., 0, 0] = self.fx * inv_z
        J[..., 0, 2] = -self.fx * x * inv_z**2
        J[..., 1, 1] = self.fy * inv_z
        J[..., 1, 2] = -self.fy * y * inv_z**2
        return J


def default_camera() -> Camera:
    """The default camera of docs/DESIGN.md: fx = fy = 615, cx = 320, cy = 240 at 640 x 480."""
    return Camera()
