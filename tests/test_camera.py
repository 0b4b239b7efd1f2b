"""Tests for tracking.camera: agreement with cv2.projectPoints, Jacobian, intrinsics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from handreplay.tracking.camera import Camera, default_camera


def _points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.3, 0.3, size=(n, 3))
    p[:, 2] = rng.uniform(0.3, 1.5, size=n)
    return p


def test_project_matches_opencv() -> None:
    cam = Camera(fx=600.0, fy=580.0, cx=310.5, cy=250.25, width=640, height=480)
    p = _points(100)
    uv_cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, np.zeros(5))
    np.testing.assert_allclose(cam.project(p), uv_cv[:, 0, :], atol=1e-9)


def test_project_keeps_batch_shape() -> None:
    p = _points(12).reshape(3, 4, 3)
    uv = default_camera().project(p)
    assert uv.shape == (3, 4, 2)
    np.testing.assert_allclose(uv.reshape(12, 2), default_camera().project(p.reshape(12, 3)))


def test_project_jacobian_matches_finite_differences() -> None:
    cam = default_camera()
    p = _points(20, seed=1)
    J = cam.project_jacobian(p)
    eps = 1e-7
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        fd = (cam.project(p + d) - cam.project(p - d)) / (2 * eps)
        np.testing.assert_allclose(J[..., i], fd, rtol=1e-6, atol=1e-5)


def test_from_k_round_trip_and_errors() -> None:
    cam = Camera(fx=500.0, fy=510.0, cx=300.0, cy=200.0, width=800, height=600)
    assert Camera.from_K(cam.K, 800, 600) == cam
    with pytest.raises(ValueError):
        Camera.from_K(np.eye(2))


def test_default_camera_values() -> None:
    cam = default_camera()
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (615.0, 615.0, 320.0, 240.0, 640, 480)


def test_to_dict_round_trips() -> None:
    camera = Camera(600.5, 601.0, 319.5, 241.25, 800, 600)
    assert camera.to_dict() == {"fx": 600.5, "fy": 601.0, "cx": 319.5, "cy": 241.25, "width": 800, "height": 600}
    assert Camera(**camera.to_dict()) == camera
