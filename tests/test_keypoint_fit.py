"""The shared keypoint likelihood and the 2D model fit that starts every tracker."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import default_shape, neutral_pose, project_keypoints
from handreplay.tracking.keypoint_fit import fit_keypoints, initial_pose, log_likelihood
from handreplay.tracking.rotations import rotvec_to_quat
from handreplay.tracking.tracker import Observation

CAMERA = Camera()
SHAPE = default_shape()


def _pose(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pose = neutral_pose((0.02, -0.01, 0.45))
    pose[3:7] = rotvec_to_quat(np.array([0.3, 0.2, 0.4]))
    pose[7:] = rng.uniform(0.0, 0.6, 20)
    pose[7::4] = rng.uniform(-0.1, 0.1, 5)  # abductions stay small
    return pose


def _observation(pose: np.ndarray, conf: np.ndarray | None = None) -> Observation:
    uv = project_keypoints(pose, CAMERA, SHAPE)
    return Observation(uv, np.ones(21) if conf is None else conf)


def test_log_likelihood_is_the_confidence_weighted_cauchy_sum() -> None:
    pose = _pose()
    conf = np.linspace(0.0, 1.0, 21)
    obs = _observation(pose, conf)
    pred = obs.keypoints + np.random.default_rng(1).normal(0, 3.0, (21, 2))
    e = np.sum((pred - obs.keypoints) ** 2, axis=1) / 4.0**2
    assert np.isclose(log_likelihood(pred, obs, 4.0), -np.sum(conf * np.log1p(e)))
    # Hidden keypoints (confidence 0) cost nothing wherever the prediction puts them.
    far = pred.copy()
    far[0] += 500.0
    assert np.isclose(log_likelihood(far, obs, 4.0), log_likelihood(pred, obs, 4.0))
    batch = np.stack([pred, far, obs.keypoints])
    assert log_likelihood(batch, obs).shape == (3,) and log_likelihood(obs.keypoints, obs) == 0.0


def test_fit_recovers_a_perturbed_pose_from_exact_keypoints() -> None:
    truth = _pose(2)
    obs = _observation(truth)
    start = truth.copy()
    start[:3] += [0.01, -0.01, 0.02]
    start[7:] += np.random.default_rng(3).normal(0, 0.1, 20)
    fitted, cost = fit_keypoints(start[None], obs, CAMERA, SHAPE, angle_sigma=10.0, n_iter=40)
    px = np.linalg.norm(project_keypoints(fitted[0], CAMERA, SHAPE) - obs.keypoints, axis=1)
    assert px.max() < 0.5 and cost[0] < 0.01


def test_the_angle_prior_holds_hidden_fingers() -> None:
    truth = _pose(4)
    conf = np.ones(21)
    conf[5:9] = 0.0  # index finger hidden
    obs = _observation(truth, conf)
    start = truth.copy()
    start[7 + 4:7 + 8] += 0.3  # index angles off, and unobservable
    fitted, _ = fit_keypoints(start[None], obs, CAMERA, SHAPE, angle_prior=start[7:], angle_sigma=0.05)
    assert np.allclose(fitted[0, 11:15], start[11:15], atol=0.02)


def test_initial_pose_explains_the_first_observation() -> None:
    truth = _pose(5)
    obs = _observation(truth)
    pose, cost = initial_pose(obs, CAMERA, SHAPE)
    px = np.linalg.norm(project_keypoints(pose, CAMERA, SHAPE) - obs.keypoints, axis=1).mean()
    assert px < 2.0 and cost < 2.0
    with pytest.raises(ValueError, match="at least 4"):
        initial_pose(_observation(truth, np.r_[np.ones(3), np.zeros(18)]), CAMERA, SHAPE)


def test_observation_checks_and_hides() -> None:
    kp = np.zeros((21, 3))
    kp[:, 2] = 1.0
    kp[4, :2] = np.nan
    kp[4, 2] = 0.0
    obs = Observation.from_array(kp, hidden=np.r_[True, np.zeros(20, dtype=bool)])
    assert obs.n_visible == 19 and not obs.visible[0] and np.all(np.isfinite(obs.keypoints))
    with pytest.raises(ValueError):
        Observation(np.zeros((20, 2)), np.ones(20))
    with pytest.raises(ValueError):
        Observation(np.full((21, 2), np.nan), np.ones(21))


def test_initial_pose_never_lands_on_the_mirror_image_behind_the_camera() -> None:
    from pathlib import Path

    from handreplay.formats.recording_io import read_recording
    from handreplay.tracking.hand_model import forward_kinematics

    # On this frame the unconstrained fit stepped through the camera centre to (-x, -y, -z),
    # which projects to the same pixels: 1.1 m of 3D error at 1.8 px.
    rec = read_recording(Path(__file__).resolve().parents[1] / "recordings" / "train" / "synth-s02.mcap")
    pose, _ = initial_pose(Observation.from_array(rec.keypoints[0]), rec.camera, rec.shape)
    assert pose[2] > 0.3
    assert np.linalg.norm(forward_kinematics(pose, rec.shape) - rec.joints[0], axis=1).mean() < 0.05


def test_the_fit_stops_at_a_stationary_point_of_its_objective() -> None:
    from scipy.optimize import approx_fprime

    truth = _pose(6)
    conf = np.ones(21)
    conf[5:9] = 0.0
    obs = Observation(project_keypoints(truth, CAMERA, SHAPE) + np.random.default_rng(7).normal(0, 2.0, (21, 2)), conf)
    start = truth.copy()
    start[7:] += 0.05
    prior = truth[7:] + 0.1
    fitted, _ = fit_keypoints(start[None], obs, CAMERA, SHAPE, angle_prior=prior, angle_sigma=0.2, n_iter=60)

    def objective(angles: np.ndarray) -> float:
        pose = fitted[0].copy()
        pose[7:] = angles
        d = project_keypoints(pose, CAMERA, SHAPE) - obs.keypoints
        data = np.sum(conf * np.log1p(np.sum(d * d, axis=1) / 4.0**2))
        return float(data + 0.5 * np.sum((angles - prior) ** 2) / 0.2**2)

    # Angles strictly inside their limits must have a zero gradient (the data and prior terms balance).
    from handreplay.tracking.hand_model import POSE_LOWER, POSE_UPPER

    inside = (fitted[0, 7:] > POSE_LOWER[7:] + 1e-3) & (fitted[0, 7:] < POSE_UPPER[7:] - 1e-3)
    grad = approx_fprime(fitted[0, 7:], objective, 1e-6)
    assert np.abs(grad[inside]).max() < 1e-2 * max(1.0, np.abs(approx_fprime(start[7:], objective, 1e-6)).max())
