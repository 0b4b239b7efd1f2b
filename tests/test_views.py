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


def test_the_refinement_over_views_matches_its_numpy_reference() -> None:
    from reference import particle_filter_views as ref

    from handreplay.tracking import kernels
    from handreplay.tracking.hand_model import camera_array, default_shape, kernel_array
    from handreplay.tracking.views import extrinsic_arrays

    rng = np.random.default_rng(11)
    shape = default_shape()
    rig = ring_rig(Camera(), np.array([0.02, -0.01, 0.5]), np.array([70.0, -110.0]), np.array([20.0, -20.0]))
    cameras = list(rig.cameras)
    truth = _pose(rng)
    start = apply_increment(truth, 0.05 * rng.standard_normal(26))
    vis = [np.flatnonzero(rng.random(21) < p) for p in (0.9, 0.6, 0.0)]  # the last camera sees nothing
    scale = [np.repeat(rng.uniform(0.2, 1.0, len(v)), 2) for v in vis]
    z = [(c.project(forward_kinematics(truth, shape))[v] + rng.normal(0, 1, (len(v), 2))).ravel()
         for c, v in zip(cameras, vis)]
    P0 = rng.uniform(1.0, 10.0, 26)
    cost, pose, H, g, rr = ref.refine(start, 3, shape, cameras, vis, scale, z, P0)
    kin = shape._kin
    Rs, ts, lefts, Bs = extrinsic_arrays(cameras)
    offsets = np.concatenate([[0], np.cumsum([len(v) for v in vis])]).astype(np.int64)
    x, c, gk, Hk, rk = np.empty((1, 27)), np.empty(1), np.empty((1, 26)), np.empty((1, 26, 26)), np.empty(1)
    from handreplay.tracking.particle_filter import _ANGLE_HI, _ANGLE_LO, _GAUSS_NEWTON

    kernels.particle.views_refine(kernel_array(start[None]), 3, kin.E, kin.L, kin.T, kin.has_tilt,
                               np.array([camera_array(cm.camera) for cm in cameras]), Rs, ts, lefts, Bs,
                               np.ascontiguousarray(np.swapaxes(Bs, 1, 2)), offsets, np.concatenate(vis).astype(np.int64),
                               np.concatenate(scale), np.concatenate(z), P0, _ANGLE_LO, _ANGLE_HI, _GAUSS_NEWTON.initial,
                               _GAUSS_NEWTON.shift, x, c, gk, Hk, rk)
    np.testing.assert_allclose(x[0], pose, atol=1e-9)
    np.testing.assert_allclose(c[0], cost, rtol=1e-9)
    np.testing.assert_allclose(rk[0], rr, rtol=1e-9)
    np.testing.assert_allclose(gk[0], g, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(Hk[0], H, rtol=1e-7, atol=1e-6)
    assert cost < ref.refine_terms(start, start, shape, cameras, vis, scale, z, P0)[0]  # it did descend


def test_pose_from_camera_inverts_pose_in_camera() -> None:
    from handreplay.tracking.views import pose_from_camera

    rng = np.random.default_rng(2)
    cam = _rig_camera()
    poses = np.array([_pose(rng) for _ in range(3)])
    back = pose_from_camera(pose_in_camera(poses, cam), cam)
    np.testing.assert_allclose(forward_kinematics(back), forward_kinematics(poses), atol=1e-12)


def test_a_track_starts_from_the_view_that_sees_the_hand() -> None:
    """Camera 0 sees four keypoints (the hand at its image's edge); camera 1 sees the whole hand: the start is
    camera 1's, brought into the rig frame, where camera 0's own start is far off."""
    from handreplay.tracking.hand_model import default_shape
    from handreplay.tracking.keypoint_fit import initial_pose
    from handreplay.tracking.tracker import Observation
    from handreplay.tracking.views import initial_pose_views, views_cost

    shape = default_shape()
    cam = _rig_camera()
    truth = _pose(np.random.default_rng(4))
    joints = forward_kinematics(truth, shape)
    conf0 = np.zeros(21)
    conf0[[0, 4, 8, 12]] = 1.0
    first = Observation(RigCamera(Camera()).project(joints), conf0)
    obs = first.with_views((Observation(cam.project(joints), np.ones(21), camera=cam),))
    start = initial_pose_views(obs, Camera(), shape)
    alone, _ = initial_pose(first, Camera(), shape)
    error = np.linalg.norm(forward_kinematics(start, shape) - joints, axis=-1).mean()
    assert error < 0.02
    assert views_cost(start, obs, Camera(), shape) < views_cost(alone, obs, Camera(), shape)
