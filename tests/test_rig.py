"""tracking/rig.py: extrinsics, projection into every camera of a rig, and triangulation back."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from handreplay.tracking.camera import Camera
from handreplay.tracking.rig import Rig, RigCamera


def _rig(n: int, seed: int = 0) -> Rig:
    """Camera 0 at the origin and n - 1 cameras of other intrinsics around a point 0.5 m ahead."""
    rng = np.random.default_rng(seed)
    target = np.array([0.02, -0.01, 0.5])
    cameras = [RigCamera(Camera())]
    for _ in range(1, n):
        direction = rng.normal(size=3)
        direction[2] = -abs(direction[2])  # on camera 0's side of the hand
        position = target + 0.5 * direction / np.linalg.norm(direction)
        intrinsics = Camera(fx=rng.uniform(500, 900), fy=rng.uniform(500, 900), cx=rng.uniform(300, 340),
                            cy=rng.uniform(220, 260), width=640, height=480)
        cameras.append(RigCamera.looking_at(intrinsics, position, target))
    return Rig(tuple(cameras))


@pytest.mark.parametrize("n", [2, 4, 8])
def test_joints_projected_into_every_camera_triangulate_back(n: int) -> None:
    rig = _rig(n, seed=n)
    joints = np.array([0.02, -0.01, 0.5]) + np.random.default_rng(1).normal(scale=0.05, size=(30, 21, 3))
    uv = rig.project(joints)
    assert uv.shape == (n, 30, 21, 2)
    np.testing.assert_allclose(rig.triangulate(uv), joints, atol=1e-9)


def test_triangulation_weights_views_and_needs_two() -> None:
    rig = _rig(3)
    point = np.array([[0.0, 0.0, 0.5]])
    uv = rig.project(point)
    wrong = uv.copy()
    wrong[2] += 40.0  # camera 2 far off: with weight 0 it does not count
    np.testing.assert_allclose(rig.triangulate(wrong, weights=np.array([[1.0], [1.0], [0.0]])), point, atol=1e-9)
    assert np.abs(rig.triangulate(wrong) - point).max() > 1e-3
    one = rig.triangulate(uv, weights=np.array([[1.0], [0.0], [0.0]]))
    assert np.isnan(one).all()  # a point seen by one camera has no depth


def test_extrinsics_agree_with_opencv_and_round_trip() -> None:
    camera = _rig(2).cameras[1]
    points = np.random.default_rng(2).normal(scale=0.05, size=(50, 3)) + [0.0, 0.0, 0.5]
    rvec, _ = cv2.Rodrigues(camera.rotation)
    expected, _ = cv2.projectPoints(points, rvec, camera.translation, camera.camera.K, np.zeros(5))
    np.testing.assert_allclose(camera.project(points), expected.reshape(-1, 2), atol=1e-9)
    back = RigCamera.from_extrinsics(camera.camera, camera.rotation, camera.translation)
    np.testing.assert_allclose(back.position, camera.position, atol=1e-12)
    np.testing.assert_allclose(back.rotation, camera.rotation, atol=1e-12)
    # Its optical axis points at the target.
    assert camera.to_camera(np.array([0.02, -0.01, 0.5]))[:2] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_a_rig_of_one_is_the_camera_and_camera_0_is_the_rig_frame() -> None:
    points = np.random.default_rng(3).normal(scale=0.05, size=(7, 3)) + [0.0, 0.0, 0.4]
    rig = Rig.single(Camera())
    np.testing.assert_array_equal(rig.project(points)[0], Camera().project(points))
    with pytest.raises(ValueError, match="camera 0"):
        Rig((_rig(2).cameras[1],))
    with pytest.raises(ValueError, match="unit quaternion"):
        RigCamera(Camera(), orientation=(1.0, 1.0, 0.0, 0.0))
