"""tracking.shape_fit: bundle adjustment recovers a known shape from projections, up to the size of one camera."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.formats.recording_io import read_recording
from handreplay.recorder.synth.generator import make_subjects
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import N_INCREMENT, project_keypoints, projected_jacobian_local
from handreplay.tracking.shape_fit import ShapeEstimator, _information, _shape_columns, bundle_adjust
from handreplay.tracking.shape_model import ShapeModel
from handreplay.tracking.tracker import Observation

DEMO = "recordings/demo.mcap"


@pytest.fixture(scope="module")
def model() -> ShapeModel:
    return ShapeModel(n_components=5).fit([s.shape for s in make_subjects(7, 24)])


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    """Twelve varied articulations of the demo's ground truth (open hand, grasps, free motion)."""
    rec = read_recording(DEMO)
    return rec.poses[np.linspace(0, rec.n_frames - 1, 12).astype(int)]


def _truth(model: ShapeModel) -> np.ndarray:
    sd = np.sqrt(model.variances_)
    return model.prior_mean() + np.concatenate([[np.log(1.1)], sd * [1.5, -1.0, 0.8, 0.5, -0.7]])


def test_keypoints_do_not_see_the_hand_size(model, poses) -> None:
    camera = Camera()
    c = _truth(model)
    k = 1.23
    bigger = c.copy()
    bigger[0] += np.log(k)
    far = poses.copy()
    far[:, :3] *= k
    assert np.allclose(project_keypoints(far, camera, model.shape(bigger)), project_keypoints(poses, camera, model.shape(c)),
                       atol=1e-9)


def test_bundle_adjustment_recovers_the_proportions_and_the_poses_up_to_scale(model, poses) -> None:
    camera = Camera()
    truth = _truth(model)
    keypoints = project_keypoints(poses, camera, model.shape(truth))
    conf = np.ones((len(poses), 21))
    start = model.prior_mean()  # the mean proportions and the prior's size, 10 % too small
    ratio = np.exp(start[0] - truth[0])
    rng = np.random.default_rng(0)
    x0 = poses.copy()
    x0[:, :3] *= ratio  # where a tracker with the smaller hand would put it
    x0[:, 7:] += rng.normal(0.0, 0.05, size=(len(poses), 20))
    # Nearly no prior on the shape, and a loose one on the angles: the keypoints alone decide.
    weak = 1e-6 * np.diag(model.prior_precision()[1:])
    result = bundle_adjust(x0, keypoints, conf, camera, model, start, start[1:], weak, angle_sigma=50.0,
                           iterations=40, tolerance=1e-14)
    assert result.coordinates[0] == start[0]  # the size stays where it was given
    sd = np.sqrt(model.variances_)
    assert np.allclose(result.coordinates[1:], truth[1:], atol=1e-3 * sd.min())
    assert result.pixel_error < 1e-3
    assert np.allclose(result.poses[:, :3], poses[:, :3] * ratio, atol=1e-6)  # depth carries the size
    assert np.allclose(result.poses[:, 7:], poses[:, 7:], atol=1e-3)
    assert result.cost < 1e-6 * result.start_cost


def test_an_estimated_size_stays_at_its_prior_because_the_keypoints_cannot_move_it(model, poses) -> None:
    camera = Camera()
    truth = _truth(model)
    keypoints = project_keypoints(poses, camera, model.shape(truth))
    conf = np.ones((len(poses), 21))
    x0 = poses.copy()
    result = bundle_adjust(x0, keypoints, conf, camera, model, truth, truth[1:], None, estimate_size=True,
                           iterations=40, tolerance=1e-12)
    assert result.coordinates[0] == pytest.approx(model.log_size_mean_, abs=1e-4)
    ratio = np.exp(result.coordinates[0] - truth[0])
    assert np.allclose(result.poses[:, :3], poses[:, :3] * ratio, atol=1e-4)
    assert result.pixel_error < 0.01


def test_the_information_is_the_schur_complement_of_the_whole_hessian(model, poses) -> None:
    camera = Camera()
    c = _truth(model)
    x = poses[:3]
    rng = np.random.default_rng(1)
    z = project_keypoints(x, camera, model.shape(c)) + rng.normal(0.0, 2.0, size=(3, 21, 2))
    conf = rng.uniform(0.3, 1.0, size=(3, 21))
    sigma, w_theta = 4.0, 4.0
    Js = _shape_columns(x, camera, model, c, False)
    info = _information(x, z, conf, camera, model.shape(c), Js, sigma, w_theta)
    # The same from one dense Hessian of all 3 x 26 pose variables and the k proportions.
    uv, Jp = projected_jacobian_local(x, camera, model.shape(c))
    e = np.sum((uv - z) ** 2, axis=-1) / sigma**2
    ww = np.repeat(2.0 * conf / (1.0 + e) / sigma**2, 2, axis=1).ravel()
    k = Js.shape[-1]
    J = np.zeros((3 * 42, 3 * N_INCREMENT + k))
    for f in range(3):
        J[42 * f:42 * (f + 1), N_INCREMENT * f:N_INCREMENT * (f + 1)] = Jp[f].reshape(42, N_INCREMENT)
        J[42 * f:42 * (f + 1), 3 * N_INCREMENT:] = Js[f]
    H = J.T @ (ww[:, None] * J)
    for f in range(3):
        idx = N_INCREMENT * f + np.arange(6, N_INCREMENT)
        H[idx, idx] += w_theta
    H[np.diag_indices(3 * N_INCREMENT)] += 1e-9
    dense = np.linalg.inv(np.linalg.inv(H)[3 * N_INCREMENT:, 3 * N_INCREMENT:])
    assert np.allclose(info, dense, rtol=1e-6, atol=1e-6 * np.abs(dense).max())


def test_bundle_adjustment_refuses_mismatched_windows(model, poses) -> None:
    with pytest.raises(ValueError, match="must match"):
        bundle_adjust(poses, np.zeros((3, 21, 2)), np.ones((3, 21)), Camera(), model, model.prior_mean())


def _observations(model: ShapeModel, poses: np.ndarray, c: np.ndarray) -> list[Observation]:
    uv = project_keypoints(poses, Camera(), model.shape(c))
    return [Observation(u, np.ones(21)) for u in uv]


def test_the_estimator_adjusts_on_its_schedule_over_a_reservoir_that_covers_the_track(model) -> None:
    rec = read_recording(DEMO)
    poses = rec.poses[:200]
    truth = _truth(model)
    observations = _observations(model, poses, truth)
    estimator = ShapeEstimator(model, Camera(), first_frames=5, window=4, stride=3, max_keyframes=12,
                               size=float(np.exp(truth[0])), max_windows=None)
    assert estimator.shape.hand_length() == pytest.approx(np.exp(truth[0]))
    hidden = Observation(observations[0].keypoints, np.r_[np.ones(10), np.zeros(11)])
    assert estimator.observe(poses[0], hidden) is None  # 10 keypoints: not used
    updates = {}
    for t, (pose, obs) in enumerate(zip(poses, observations, strict=True)):
        # What a tracker with the current shape would report: here the true pose.
        update = estimator.observe(pose, obs)
        if update is not None:
            updates[t] = update
    # The first 5 frames; then every 4 keyframes of every 3rd frame; past 12 keyframes the reservoir
    # keeps every other one and the stride doubles (6, then 12 frames between keyframes).
    assert sorted(updates) == [4, 16, 28, 52, 82, 130]
    assert [u.frames for u in updates.values()] == [5, 9, 6, 10, 7, 11]
    assert all(np.all(u.posterior_std_ratio < 1.0) for u in updates.values())
    sd = np.sqrt(model.variances_)
    prior_error = np.linalg.norm((model.prior_mean()[1:] - truth[1:]) / sd)
    errors = [np.linalg.norm((u.coordinates[1:] - truth[1:]) / sd) for u in updates.values()]
    assert errors[0] < prior_error and max(errors[1:]) < 0.15 * prior_error
    assert not updates[130].size_observed
    estimator.reset()
    assert estimator.windows_ == 0 and np.array_equal(estimator.coordinates_[1:], np.zeros(5))


def test_discard_drops_the_keyframes_of_a_lost_track(model) -> None:
    rec = read_recording(DEMO)
    observations = _observations(model, rec.poses[:12], _truth(model))
    estimator = ShapeEstimator(model, Camera(), first_frames=20)
    for pose, obs in zip(rec.poses[:12], observations, strict=True):
        assert estimator.observe(pose, obs) is None
    assert len(estimator._keys) == 12
    estimator.discard()
    assert estimator._keys == [] and estimator._new == 0


def test_keypoints_no_hand_explains_carry_no_information(model) -> None:
    # Random pixels: the scale estimated from the window's residuals is hundreds of pixels, so the
    # window weighs next to nothing against the prior (and the estimate hardly moves).
    rec = read_recording(DEMO)
    poses = rec.poses[:5]
    rng = np.random.default_rng(5)
    junk = [Observation(rng.uniform(0, 640, size=(21, 2)), np.ones(21)) for _ in poses]
    estimator = ShapeEstimator(model, Camera(), first_frames=5)
    updates = [estimator.observe(p, o) for p, o in zip(poses, junk, strict=True)]
    sd = np.sqrt(model.variances_)
    for update in filter(None, updates):
        assert np.all(update.posterior_std_ratio > 0.99)
        assert np.all(np.abs(update.coordinates[1:] - model.prior_mean()[1:]) < 0.1 * sd)
