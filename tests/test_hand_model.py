"""Tests for tracking.hand_model: FK against a plain reference, Jacobians, invariants."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from support import random_poses as _random_poses

from handreplay.tracking import hand_model as hm
from handreplay.tracking.camera import Camera, default_camera
from handreplay.tracking.rotations import quat_multiply, quat_to_matrix, rot_x, rot_z, rotvec_to_matrix, rotvec_to_quat


def _tilted_shape(seed: int = 1) -> hm.HandShape:
    d = hm.default_shape().to_arrays()
    d["joint_tilts"] = np.random.default_rng(seed).normal(scale=0.2, size=(5, 2, 3))
    return hm.HandShape.from_arrays(d)


def _reference_fk(pose: np.ndarray, shape: hm.HandShape) -> np.ndarray:
    """The chain of the module docstring, one pose, with plain 3 x 3 matrices."""
    out = np.empty((21, 3))
    out[0] = shape.wrist
    for f in range(5):
        a, t1, t2, t3 = pose[7 + 4 * f : 11 + 4 * f]
        T1, T2 = rotvec_to_matrix(shape.joint_tilts[f])
        R = rotvec_to_matrix(shape.rest_rotvecs[f]) @ rot_z(a) @ rot_x(t1)
        p = shape.bases[f].copy()
        out[1 + 4 * f] = p
        for k, (T, th) in enumerate([(None, None), (T1, t2), (T2, t3)]):
            if T is not None:
                R = R @ T @ rot_x(th)
            p = p - shape.bone_lengths[f, k] * R[:, 1]
            out[2 + 4 * f + k] = p
    return out @ quat_to_matrix(pose[3:7]).T + pose[0:3]


@pytest.mark.parametrize("tilted", [False, True])
def test_fk_matches_reference_chain(tilted: bool) -> None:
    shape = _tilted_shape() if tilted else hm.default_shape()
    poses = _random_poses(20, seed=2)
    X = hm.forward_kinematics(poses, shape)
    for pose, x in zip(poses, X):
        np.testing.assert_allclose(x, _reference_fk(pose, shape), atol=1e-13)


def test_fk_batch_shapes() -> None:
    poses = _random_poses(12, seed=3)
    X = hm.forward_kinematics(poses)
    assert X.shape == (12, 21, 3)
    np.testing.assert_allclose(hm.forward_kinematics(poses.reshape(3, 4, 27)), X.reshape(3, 4, 21, 3), atol=1e-15)
    np.testing.assert_allclose(hm.forward_kinematics(poses[5]), X[5], atol=1e-15)
    with pytest.raises(ValueError):
        hm.forward_kinematics(np.zeros((3, 26)))


def test_fk_normalises_quaternion() -> None:
    poses = _random_poses(10, seed=4, unit=True)
    scaled = poses.copy()
    scaled[:, 3:7] *= 2.5
    np.testing.assert_allclose(hm.forward_kinematics(scaled), hm.forward_kinematics(poses), atol=1e-14)


def _fd(fn, poses: np.ndarray, eps: float, dim: int, step) -> np.ndarray:
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = eps
        cols.append((fn(step(poses, d)) - fn(step(poses, -d))) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("tilted", [False, True])
def test_fk_jacobian_matches_finite_differences(tilted: bool) -> None:
    shape = _tilted_shape() if tilted else hm.default_shape()
    poses = _random_poses(6, seed=5)
    X, J = hm.forward_kinematics_jacobian(poses, shape)
    np.testing.assert_array_equal(X, hm.forward_kinematics(poses, shape))
    fd = _fd(lambda p: hm.forward_kinematics(p, shape), poses, 1e-6, 27, lambda p, d: p + d)
    np.testing.assert_allclose(J, fd, atol=1e-9)
    # Derivative along q itself vanishes: FK depends on q / |q| only.
    np.testing.assert_allclose(np.einsum("nkic,nc->nki", J[..., 3:7], poses[:, 3:7]), 0.0, atol=1e-13)


def test_local_increment_jacobian_matches_finite_differences() -> None:
    shape = _tilted_shape(seed=7)
    poses = _random_poses(6, seed=6, unit=True)
    X, J = hm.forward_kinematics_jacobian_local(poses, shape)
    assert J.shape == (6, 21, 3, 26)
    fd = _fd(lambda p: hm.forward_kinematics(p, shape), poses, 1e-6, 26, hm.apply_increment)
    np.testing.assert_allclose(J, fd, atol=1e-9)


def test_apply_increment_rotates_in_camera_frame() -> None:
    pose = _random_poses(1, seed=8, unit=True)[0]
    dr = np.array([0.1, -0.2, 0.3])
    delta = np.zeros(26)
    delta[3:6] = dr
    out = hm.apply_increment(pose, delta)
    np.testing.assert_allclose(quat_to_matrix(out[3:7]), rotvec_to_matrix(dr) @ quat_to_matrix(pose[3:7]), atol=1e-12)
    np.testing.assert_array_equal(out[7:], pose[7:])


@pytest.mark.parametrize("local", [False, True])
def test_projected_jacobian_matches_finite_differences(local: bool) -> None:
    cam = Camera(fx=600.0, fy=620.0, cx=300.0, cy=250.0)
    shape = _tilted_shape(seed=9)
    poses = _random_poses(5, seed=10, unit=True)
    if local:
        uv, J = hm.projected_jacobian_local(poses, cam, shape)
        fd = _fd(lambda p: hm.project_keypoints(p, cam, shape), poses, 1e-7, 26, hm.apply_increment)
    else:
        uv, J = hm.projected_jacobian(poses, cam, shape)
        fd = _fd(lambda p: hm.project_keypoints(p, cam, shape), poses, 1e-7, 27, lambda p, d: p + d)
    np.testing.assert_allclose(uv, hm.project_keypoints(poses, cam, shape), atol=1e-9)
    # Pixel derivatives reach ~1e4 px/rad; FD error at eps=1e-7 is ~1e-5 px.
    np.testing.assert_allclose(J, fd, atol=2e-4)


def test_projection_matches_opencv() -> None:
    cam = default_camera()
    shape = hm.default_shape()
    for pose in _random_poses(5, seed=11, unit=True):
        local = hm.forward_kinematics_local(pose[7:], shape)
        rvec, _ = cv2.Rodrigues(quat_to_matrix(pose[3:7]))
        uv_cv, _ = cv2.projectPoints(local, rvec, pose[0:3], cam.K, np.zeros(5))
        np.testing.assert_allclose(hm.project_keypoints(pose, cam, shape), uv_cv[:, 0], atol=1e-8)


def test_bone_lengths_preserved_for_any_pose() -> None:
    shape = _tilted_shape(seed=12)
    rng = np.random.default_rng(13)
    poses = _random_poses(50, seed=14)
    poses[:, 7:] = rng.uniform(-4.0, 4.0, (50, 20))  # far outside the limits too
    X = hm.forward_kinematics(poses, shape)
    bones = hm.FINGER_BONES
    lengths = np.linalg.norm(X[:, bones[:, 1]] - X[:, bones[:, 0]], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(shape.bone_lengths.reshape(15), lengths.shape), atol=1e-13)
    # The palm (wrist and bases) is rigid.
    local = hm.forward_kinematics_local(poses[:, 7:], shape)
    np.testing.assert_allclose(local[:, [0, 1, 5, 9, 13, 17]], np.broadcast_to(np.vstack([shape.wrist, shape.bases]), (50, 6, 3)), atol=1e-15)


def test_global_pose_is_a_rigid_transform() -> None:
    shape = hm.default_shape()
    poses = _random_poses(10, seed=15, unit=True)
    rng = np.random.default_rng(16)
    g = rotvec_to_quat(rng.normal(size=3))
    shift = rng.normal(size=3)
    moved = poses.copy()
    moved[:, 3:7] = quat_multiply(g, poses[:, 3:7])
    moved[:, 0:3] = poses[:, 0:3] @ quat_to_matrix(g).T + shift
    expected = hm.forward_kinematics(poses, shape) @ quat_to_matrix(g).T + shift
    np.testing.assert_allclose(hm.forward_kinematics(moved, shape), expected, atol=1e-13)


def test_clip_to_limits() -> None:
    rng = np.random.default_rng(17)
    poses = rng.normal(scale=3.0, size=(40, 27))
    clipped = hm.clip_to_limits(poses)
    assert np.all(clipped >= hm.POSE_LOWER) and np.all(clipped <= hm.POSE_UPPER)
    np.testing.assert_array_equal(clipped[:, :7], poses[:, :7])
    inside = (poses >= hm.POSE_LOWER) & (poses <= hm.POSE_UPPER)
    np.testing.assert_array_equal(clipped[inside], poses[inside])
    assert np.all(np.isinf(hm.POSE_LOWER[:7])) and np.all(hm.POSE_LOWER[7:] < 0.0) and np.all(hm.POSE_UPPER[7:] > 0.0)
    with pytest.raises(ValueError):
        hm.clip_to_limits(np.zeros(5))


def test_rest_pose_geometry() -> None:
    shape = hm.default_shape()
    X = hm.forward_kinematics_local(np.zeros(20), shape)
    assert 0.18 <= shape.hand_length() <= 0.19
    # Palm centre (the pose translation) is the documented point of the palm frame.
    centre, R = hm.palm_frame(X)
    np.testing.assert_allclose(centre, 0.0, atol=1e-15)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    # Fingers point along -y and lie in the palm plane; each finger is straight.
    for f in range(1, 5):
        chain = X[hm.FINGER_KEYPOINTS[f]]
        assert np.all(np.diff(chain[:, 1]) < 0.0)
        np.testing.assert_allclose(chain[:, 2], 0.0, atol=1e-15)
        d = np.diff(chain, axis=0)
        np.testing.assert_allclose(np.cross(d[0], d[1:]), 0.0, atol=1e-15)
    # Index towards +x of little, thumb on the +x side of the index finger.
    assert X[5, 0] > X[9, 0] > X[13, 0] > X[17, 0]
    assert X[4, 0] > X[8, 0]
    # Wrist on +y (below the fingers in the image at identity).
    assert X[0, 1] > X[5:, 1].max()


def test_flexion_curls_towards_the_palm() -> None:
    shape = hm.default_shape()
    for f in range(5):
        for k in (1, 2, 3):
            angles = np.zeros(20)
            angles[4 * f + k] = 0.5
            X = hm.forward_kinematics_local(angles, shape)
            tip, rest = X[4 + 4 * f], hm.forward_kinematics_local(np.zeros(20), shape)[4 + 4 * f]
            # The palm faces -z of the rest finger frame: fingertips move towards it.
            normal = -rotvec_to_matrix(shape.rest_rotvecs[f])[:, 2]
            assert np.dot(tip - rest, normal) > 0.0
    # Positive abduction turns the four fingers towards the thumb (+x).
    angles = np.zeros(20)
    angles[[4, 8, 12, 16]] = 0.2
    moved = hm.forward_kinematics_local(angles, shape)
    rest = hm.forward_kinematics_local(np.zeros(20), shape)
    assert np.all(moved[[8, 12, 16, 20], 0] > rest[[8, 12, 16, 20], 0])


def _handedness(X: np.ndarray) -> np.ndarray:
    """Sign of det[across the palm, along the palm, palm-side bone]: +1 for one chirality."""
    across = X[..., 5, :] - X[..., 17, :]
    along = X[..., 9, :] - X[..., 0, :]
    curled = X[..., 7, :] - X[..., 6, :]
    return np.sign(np.einsum("...i,...i->...", np.cross(across, along), curled))


def test_handedness_is_pose_invariant_and_flips_under_mirroring() -> None:
    poses = _random_poses(30, seed=18, unit=True)
    poses[:, 7 + 4 + 1 : 7 + 4 + 3] = [0.3, 1.2]  # index: MCP and PIP flexed
    X = hm.forward_kinematics(poses)
    signs = _handedness(X)
    assert np.all(signs == signs[0])
    # Right hand at identity: palm faces -z, so across x along = +x x -y = -z = palm side.
    assert signs[0] == 1.0
    mirrored = X * np.array([-1.0, 1.0, 1.0])
    assert np.all(_handedness(mirrored) == -signs[0])


def test_shape_arrays_round_trip_and_validation() -> None:
    shape = _tilted_shape(seed=19)
    arrays = shape.to_arrays()
    assert set(arrays) == {"wrist", "bases", "rest_rotvecs", "bone_lengths", "joint_tilts"}
    assert all(a.dtype == np.float64 for a in arrays.values())
    back = hm.HandShape.from_arrays(arrays)
    assert back == shape
    poses = _random_poses(3, seed=20)
    np.testing.assert_array_equal(hm.forward_kinematics(poses, back), hm.forward_kinematics(poses, shape))
    arrays["bases"] = arrays["bases"][:4]
    with pytest.raises(ValueError):
        hm.HandShape.from_arrays(arrays)
    with pytest.raises(ValueError):
        hm.HandShape.from_arrays({"wrist": np.zeros(3)})
    bad = shape.to_arrays()
    bad["bone_lengths"][0, 0] = -0.01
    with pytest.raises(ValueError):
        hm.HandShape.from_arrays(bad)
    no_tilts = shape.to_arrays()
    del no_tilts["joint_tilts"]
    np.testing.assert_array_equal(hm.HandShape.from_arrays(no_tilts).joint_tilts, 0.0)


def test_scaled_shape_scales_about_the_palm_centre() -> None:
    shape = hm.default_shape()
    poses = _random_poses(5, seed=21, unit=True)
    t = poses[:, None, 0:3]
    X = hm.forward_kinematics(poses, shape)
    Xs = hm.forward_kinematics(poses, shape.scaled(1.1))
    np.testing.assert_allclose(Xs - t, 1.1 * (X - t), atol=1e-14)
    assert shape.scaled(1.1).hand_length() == pytest.approx(1.1 * shape.hand_length())
    with pytest.raises(ValueError):
        shape.scaled(0.0)


def test_palm_frame_recovers_global_pose() -> None:
    poses = _random_poses(10, seed=22, unit=True)
    centre, R = hm.palm_frame(hm.forward_kinematics(poses))
    np.testing.assert_allclose(centre, poses[:, 0:3], atol=1e-13)
    np.testing.assert_allclose(R, quat_to_matrix(poses[:, 3:7]), atol=1e-12)


def test_names_and_constants() -> None:
    assert len(hm.POSE_NAMES) == hm.N_POSE == 27 and len(set(hm.POSE_NAMES)) == 27
    assert hm.POSE_NAMES[7 + 4 * 1 + 2] == "index_pip_flexion"
    assert hm.POSE_NAMES[7] == "thumb_cmc_abduction"
    assert hm.FINGER_NAMES == ("thumb", "index", "middle", "ring", "little")
    assert hm.N_KEYPOINTS == 21 and hm.N_FINGER_ANGLES == 20
    assert list(hm.PARENTS[hm.FINGER_BONES[:, 1]]) == list(hm.FINGER_BONES[:, 0])
    np.testing.assert_array_equal(hm.neutral_pose((1.0, 2.0, 3.0))[:7], [1, 2, 3, 1, 0, 0, 0])


def test_results_do_not_alias_work_arrays() -> None:
    cam = default_camera()
    a, b = _random_poses(50, seed=23), _random_poses(50, seed=24)
    Xa, uva = hm.forward_kinematics(a), hm.project_keypoints(a, cam)
    Ja = hm.forward_kinematics_jacobian(a)[1]
    keep = Xa.copy(), uva.copy(), Ja.copy()
    hm.forward_kinematics(b), hm.project_keypoints(b, cam), hm.projected_jacobian(b, cam)
    for before, after in zip(keep, (Xa, uva, Ja)):
        np.testing.assert_array_equal(before, after)


def test_threads_get_identical_results() -> None:
    from concurrent.futures import ThreadPoolExecutor

    batches = [_random_poses(200, seed=s) for s in range(8)]
    serial = [hm.project_keypoints(p, default_camera()) for p in batches]
    with ThreadPoolExecutor(4) as pool:
        threaded = list(pool.map(lambda p: hm.project_keypoints(p, default_camera()), batches))
    for x, y in zip(serial, threaded):
        assert x.tobytes() == y.tobytes()


def test_large_batches_bypass_work_arrays() -> None:
    poses = _random_poses(5000, seed=25)
    X = hm.forward_kinematics(poses)
    np.testing.assert_allclose(X[::997], hm.forward_kinematics(poses[::997]), atol=1e-15)
