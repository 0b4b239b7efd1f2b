"""tracking.views: a rig-frame pose seen from another camera, and the increment map between the frames."""

from __future__ import annotations

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    apply_increment,
    forward_kinematics,
    neutral_pose,
    project_keypoints,
    projected_jacobian_local,
)
from handreplay.tracking.rig import RigCamera, ring_rig
from handreplay.tracking.views import pose_in_camera, rig_increment_jacobian, rig_increment_terms


def _rig_camera() -> RigCamera:
    return ring_rig(Camera(), np.array([0.02, -0.01, 0.5]), np.array([70.0]), np.array([20.0])).cameras[1]


def _pose(rng: np.random.Generator) -> np.ndarray:
    pose = neutral_pose((0.02, -0.01, 0.5))
    return apply_increment(pose, 0.2 * rng.standard_normal(26))


def test_pose_in_camera_projects_as_the_rig_camera() -> None:
    rng = np.random.default_rng(3)
    cam = _rig_camera()
    poses = np.array([_pose(rng) for _ in range(4)])
    expected = cam.project(forward_kinematics(poses))
    got = project_keypoints(pose_in_camera(poses, cam), cam.camera)
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_origin_camera_passes_the_pose_through() -> None:
    pose = _pose(np.random.default_rng(0))
    assert pose_in_camera(pose, RigCamera(Camera())) is pose


def test_rig_increment_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(5)
    cam = _rig_camera()
    pose = _pose(rng)
    _, J = projected_jacobian_local(pose_in_camera(pose, cam)[None], cam.camera)
    J = rig_increment_jacobian(J[0].reshape(42, 26), cam)
    h = 1e-6
    numeric = np.empty((42, 26))
    for i in range(26):
        d = np.zeros(26)
        d[i] = h
        plus = cam.project(forward_kinematics(apply_increment(pose, d)))
        minus = cam.project(forward_kinematics(apply_increment(pose, -d)))
        numeric[:, i] = ((plus - minus) / (2 * h)).ravel()
    np.testing.assert_allclose(J, numeric, rtol=1e-4, atol=1e-3)


def test_rig_increment_terms_are_the_rig_jacobians_normal_equations() -> None:
    rng = np.random.default_rng(7)
    cam = _rig_camera()
    pose = _pose(rng)
    _, Jc = projected_jacobian_local(pose_in_camera(pose, cam)[None], cam.camera)
    Jc = Jc[0].reshape(42, 26)
    r = rng.standard_normal(42)
    Jr = rig_increment_jacobian(Jc.copy(), cam)
    g, H = rig_increment_terms((Jc.T @ r)[None], (Jc.T @ Jc)[None], cam)
    np.testing.assert_allclose(g[0], Jr.T @ r, atol=1e-9)
    np.testing.assert_allclose(H[0], Jr.T @ Jr, atol=1e-6)
