"""Tests for tracking.rotations: round trips, agreement with OpenCV, derivatives."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from handreplay.tracking import rotations as rot


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quat_to_matrix_is_a_rotation() -> None:
    R = rot.quat_to_matrix(_random_quats(50))
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_quat_to_matrix_normalises() -> None:
    q = _random_quats(10, seed=1)
    np.testing.assert_allclose(rot.quat_to_matrix(3.7 * q), rot.quat_to_matrix(q), atol=1e-12)


def test_quat_matrix_round_trip_up_to_sign() -> None:
    q = rot.quat_normalize(_random_quats(200, seed=2))
    q2 = rot.matrix_to_quat(rot.quat_to_matrix(q))
    np.testing.assert_allclose(q2, q, atol=1e-12)
    assert np.all(q2[:, 0] >= 0.0)


def test_matrix_to_quat_handles_half_turns() -> None:
    # 180 degree rotations have w = 0: the branch selection must still be exact.
    for axis in np.eye(3):
        R = rot.rotvec_to_matrix(np.pi * axis)
        np.testing.assert_allclose(rot.quat_to_matrix(rot.matrix_to_quat(R)), R, atol=1e-12)


def test_rotvec_round_trips() -> None:
    rng = np.random.default_rng(3)
    axis = rng.normal(size=(100, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, np.pi - 1e-3, size=100)
    r = axis * angle[:, None]
    np.testing.assert_allclose(rot.quat_to_rotvec(rot.rotvec_to_quat(r)), r, atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_rotvec(rot.rotvec_to_matrix(r)), r, atol=1e-10)


def test_rotvec_matches_opencv_rodrigues() -> None:
    rng = np.random.default_rng(4)
    for r in rng.normal(size=(20, 3)):
        R_cv, _ = cv2.Rodrigues(r)
        np.testing.assert_allclose(rot.rotvec_to_matrix(r), R_cv, atol=1e-12)


def test_rotvec_and_quaternion_agree() -> None:
    r = np.random.default_rng(5).normal(size=(30, 3))
    np.testing.assert_allclose(rot.quat_to_matrix(rot.rotvec_to_quat(r)), rot.rotvec_to_matrix(r), atol=1e-12)


def test_small_angle_branches_are_accurate() -> None:
    r = np.array([[1e-8, -2e-8, 3e-9], [0.0, 0.0, 0.0]])
    R = rot.rotvec_to_matrix(r)
    np.testing.assert_allclose(R, np.eye(3) + rot.skew(r) + 0.5 * rot.skew(r) @ rot.skew(r), atol=1e-15)
    np.testing.assert_allclose(rot.quat_to_rotvec(rot.rotvec_to_quat(r)), r, atol=1e-20)


def test_quat_multiply_composes_rotations() -> None:
    a, b = _random_quats(20, seed=6), _random_quats(20, seed=7)
    np.testing.assert_allclose(
        rot.quat_to_matrix(rot.quat_multiply(a, b)), rot.quat_to_matrix(a) @ rot.quat_to_matrix(b), atol=1e-12
    )
    ident = rot.quat_multiply(a, rot.quat_conjugate(a))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (20, 1)), atol=1e-12)


def test_skew_is_cross_product() -> None:
    rng = np.random.default_rng(8)
    v, u = rng.normal(size=(2, 10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", rot.skew(v), u), np.cross(v, u), atol=1e-14)


@pytest.mark.parametrize("fn,axis", [(rot.rot_x, 0), (rot.rot_y, 1), (rot.rot_z, 2)])
def test_axis_rotations(fn, axis) -> None:
    angles = np.linspace(-3.0, 3.0, 7)
    np.testing.assert_allclose(fn(angles), rot.rotvec_to_matrix(angles[:, None] * np.eye(3)[axis]), atol=1e-12)


def test_quat_point_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(9)
    q = rng.normal(size=(5, 4)) * 1.7  # deliberately not unit
    p = rng.normal(size=(5, 3))
    J = rot.quat_point_jacobian(q, p)
    eps = 1e-6
    for c in range(4):
        d = np.zeros(4)
        d[c] = eps
        fd = (np.einsum("nij,nj->ni", rot.quat_to_matrix(q + d), p) - np.einsum("nij,nj->ni", rot.quat_to_matrix(q - d), p)) / (2 * eps)
        np.testing.assert_allclose(J[..., c], fd, atol=1e-8)
