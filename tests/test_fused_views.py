"""Trackers, the outlier gates and the shape estimator fusing every camera of a rig (issue 24 item 3)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from handreplay.formats.recording_io import read_recording
from handreplay.recorder.synth.generator import make_subjects
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    default_shape,
    forward_kinematics,
    forward_kinematics_local,
    project_keypoints,
)
from handreplay.tracking.lm_tracker import LMTracker
from handreplay.tracking.particle_filter import ParticleFilter
from handreplay.tracking.rig import Rig, ring_rig
from handreplay.tracking.shape_fit import ShapeEstimator, bundle_adjust
from handreplay.tracking.shape_model import SHAPE_DIM, ShapeModel
from handreplay.tracking.supervisor import supervise
from handreplay.tracking.tracker import Observation
from handreplay.tracking.views import pose_in_camera

DEMO = "recordings/demo.mcap"
FRAMES = 40


@pytest.fixture(scope="module")
def truth() -> np.ndarray:
    """The demo's first ground-truth poses (rig frame = camera 0's frame)."""
    return read_recording(DEMO).poses[:FRAMES]


def _rig() -> Rig:
    return ring_rig(Camera(), np.array([0.0, 0.0, 0.5]), np.array([80.0]), np.array([20.0]))


def _observations(poses: np.ndarray, rig: Rig, shape, noise_px: float, views: int, seed: int = 0,
                  hidden: dict[int, np.ndarray] | None = None) -> list[Observation]:
    """Each frame's keypoints in the first ``views`` cameras, with Gaussian noise; ``hidden[c]`` (21,) hides in camera c."""
    rngs = [np.random.default_rng([seed, c]) for c in range(views)]  # camera 0's noise whatever the views
    out = []
    for pose in poses:
        per_view = []
        for c, rc in enumerate(rig.cameras[:views]):
            uv = project_keypoints(pose_in_camera(pose, rc), rc.camera, shape) + rngs[c].normal(0.0, noise_px, (21, 2))
            conf = np.ones(21)
            if hidden is not None and c in hidden:
                conf[hidden[c]] = 0.0
            per_view.append(Observation(uv, conf, camera=None if c == 0 else rc))
        out.append(per_view[0].with_views(tuple(per_view[1:])))
    return out


def _track(tracker, observations: list[Observation]) -> np.ndarray:
    estimates = [tracker.start(observations[0])] + [tracker.step(o) for o in observations[1:]]
    return np.array([e.joints for e in estimates])


def _mpjpe(joints: np.ndarray, poses: np.ndarray, shape) -> float:
    return 1000.0 * float(np.linalg.norm(joints - forward_kinematics(poses, shape), axis=-1)[5:].mean())


@pytest.mark.parametrize("make", [
    lambda shape: LMTracker(Camera(), shape),
    lambda shape: ParticleFilter(Camera(), shape, None, np.random.default_rng(0), n_particles=100),
], ids=["lm-free", "pf-free"])
def test_a_second_view_removes_the_depth_error_of_a_wrongly_sized_hand(truth, make) -> None:
    """A tracker whose hand is 10 % too small puts it 10 % too near with one camera (the size is unseen); a
    second camera sees the depth, so the fused estimate is nearer the truth in 3D."""
    shape = default_shape()
    rig = _rig()
    small = shape.scaled(0.9)
    errors = {}
    for views in (1, 2):
        obs = _observations(truth, rig, shape, 0.5, views)
        errors[views] = _mpjpe(_track(make(small), obs), truth, shape)
    assert errors[1] > 20.0  # ~10 % of 0.5 m
    assert errors[2] < 0.5 * errors[1]


def test_lm_with_exact_keypoints_in_two_views_finds_the_true_pose(truth) -> None:
    shape = default_shape()
    obs = _observations(truth[:10], _rig(), shape, 0.0, 2)
    joints = _track(LMTracker(Camera(), shape), obs)
    assert _mpjpe(joints[3:], truth[3:10], shape) < 1.0


def test_a_view_that_sees_nothing_changes_nothing(truth) -> None:
    """The stacked data of a view without visible keypoints is empty: the fit is the one-camera fit."""
    shape = default_shape()
    rig = _rig()
    one = _observations(truth[:8], rig, shape, 0.5, 1)
    two = _observations(truth[:8], rig, shape, 0.5, 2, hidden={1: np.ones(21, dtype=bool)})
    for o, t in zip(one, two):
        np.testing.assert_array_equal(o.keypoints, t.keypoints)
    np.testing.assert_allclose(_track(LMTracker(Camera(), shape), two), _track(LMTracker(Camera(), shape), one),
                               atol=1e-9)


def test_a_finger_hidden_in_one_view_is_still_tracked_from_the_other(truth) -> None:
    shape = default_shape()
    rig = _rig()
    index = np.zeros(21, dtype=bool)
    index[5:9] = True
    both = _observations(truth, rig, shape, 0.5, 2, hidden={0: index})
    alone = _observations(truth, rig, shape, 0.5, 1, hidden={0: index})
    seen = _track(LMTracker(Camera(), shape), both)
    unseen = _track(LMTracker(Camera(), shape), alone)
    tips = forward_kinematics(truth, shape)[:, 5:9]
    err_seen = np.linalg.norm(seen[:, 5:9] - tips, axis=-1).mean()
    err_unseen = np.linalg.norm(unseen[:, 5:9] - tips, axis=-1).mean()
    assert err_seen < 0.5 * err_unseen


def test_each_view_has_its_own_outlier_gate(truth) -> None:
    """A keypoint thrown far off in camera 1 only is gated there and not in camera 0."""
    shape = default_shape()
    rig = _rig()
    obs = _observations(truth[:6], rig, shape, 0.5, 2)
    tracker = supervise(LMTracker(Camera(), shape), source="recording", recovery=False, views=2)
    assert tracker.settings()["views"] == 2
    tracker.start(obs[0])
    for o in obs[1:5]:
        tracker.step(o)
    last = obs[5]
    bad = last.views[0].keypoints.copy()
    bad[8] += 150.0
    moved = last.with_views((Observation(bad, last.views[0].confidence, camera=last.views[0].camera),))
    tracker.step(moved)
    gate0, gate1 = tracker.gate, tracker._view_gates[0]
    assert gate0 is not None
    assert gate1.gamma_[8] < 0.01
    assert gate0.gamma_[8] > 0.5


def test_one_camera_runs_keep_their_settings() -> None:
    tracker = supervise(LMTracker(Camera(), default_shape()), source="recording")
    assert "views" not in tracker.settings()


@pytest.fixture(scope="module")
def model() -> ShapeModel:
    return ShapeModel(n_components=5).fit([s.shape for s in make_subjects(7, 24)])


def test_two_views_see_the_hand_size(model) -> None:
    """The size one camera cannot see (tests/test_shape_fit.py) is recovered from two."""
    rec = read_recording(DEMO)
    poses = rec.poses[np.linspace(0, rec.n_frames - 1, 12).astype(int)]
    sd = np.sqrt(model.variances_)
    truth = model.prior_mean() + np.concatenate([[np.log(1.1)], sd * [1.5, -1.0, 0.8, 0.5, -0.7]])
    rig = _rig()
    shape = model.shape(truth)
    keypoints = np.stack([[project_keypoints(pose_in_camera(p, rc), rc.camera, shape) for rc in rig.cameras]
                          for p in poses])
    conf = np.ones(keypoints.shape[:3])
    start = model.prior_mean()  # the prior's size, 10 % too small
    weak = 1e-6 * np.diag(model.prior_precision()[1:])  # the keypoints alone decide the proportions
    result = bundle_adjust(poses, keypoints, conf, list(rig.cameras), model, start, start[1:], weak,
                           estimate_size=True, angle_sigma=50.0, iterations=40, tolerance=1e-14)
    assert result.coordinates[0] == pytest.approx(truth[0], abs=0.005)  # half a percent of the size
    # (the size keeps its prior, which pulls a little: the proportions are near, not exact)
    assert np.allclose(result.coordinates[1:], truth[1:], atol=0.2 * sd.min())
    assert result.pixel_error < 0.05
    one = bundle_adjust(poses, keypoints[:, 0], conf[:, 0], rig.cameras[0].camera, model, start, estimate_size=True,
                        iterations=40, tolerance=1e-12)
    assert one.coordinates[0] == pytest.approx(model.log_size_mean_, abs=1e-3)


def test_a_run_fuses_every_camera_and_cameras_1_is_the_one_camera_run(tmp_path) -> None:
    """``RunSpec.cameras``: 1 on a two-camera recording tracks as the one-camera recording is tracked (same
    run file but for the recording's digest); 2 fuses both views, a finger hidden in camera 1 alone."""
    from handreplay.formats.run_file import read_run
    from handreplay.recorder.cli import main as recorder_main
    from handreplay.replay.pipeline import RunSpec, run

    one, two = tmp_path / "one.mcap", tmp_path / "two.mcap"
    common = ["synth", "--actions", "tripod", "--free-frames", "5,8", "--seed", "4"]
    assert recorder_main([*common, "--out", str(one)]) == 0
    assert recorder_main([*common, "--cameras", "2", "--out", str(two)]) == 0

    def tracked(path, cameras, occlusion="none"):
        out = tmp_path / f"{path.stem}-{cameras}-{occlusion[:4]}.mcap"
        summary = run(RunSpec(recording=path, tracker="lm-free", cameras=cameras, occlusion=occlusion, out=out,
                              rerun="none", foxglove=False, timings=False, force=True))
        return summary.to_dict(timings=False), read_run(out)

    s1, r1 = tracked(one, None)
    s21, r21 = tracked(two, 1)
    s22, r22 = tracked(two, 2)
    assert s21 == s1
    np.testing.assert_array_equal(r21.poses, r1.poses)
    assert "views" not in r21.lineage["settings"] and r22.lineage["settings"]["views"] == 2
    assert s22["mean_error_mm"] < 0.5 * s1["mean_error_mm"]
    s2h, _ = tracked(two, 2, "cam1:finger=index@0-1000")
    assert s2h["mean_error_mm"] < 0.5 * s1["mean_error_mm"]
    with pytest.raises(Exception, match="--cameras 3"):
        tracked(two, 3)


def test_a_camera_0_recovery_is_kept_only_where_it_explains_every_view_better(truth) -> None:
    from handreplay.tracking.tracker import Recovery

    shape = default_shape()
    obs = _observations(truth[:1], _rig(), shape, 0.5, 2)[0]
    tracker = supervise(LMTracker(Camera(), shape), source="recording", recovery=False, views=2)
    estimate = tracker.start(obs)
    flipped = truth[0].copy()
    flipped[3:7] = [0.0, 0.0, 1.0, 0.0]  # the palm turned about the vertical: camera 1 sees it wrong

    def recovery(pose: np.ndarray) -> Recovery:
        return Recovery(reason="residual", pose=pose, previous_pose=estimate.pose, cost_before=1.0, cost_after=0.0,
                        pixel_error_before=1.0, pixel_error_after=0.0, hypotheses=1)

    assert tracker._checked_in_every_view(recovery(flipped), estimate, obs) is None
    bad = dataclasses.replace(estimate, pose=flipped)
    kept = tracker._checked_in_every_view(recovery(truth[0]), bad, obs)
    assert kept is not None and np.array_equal(kept.pose, truth[0])


def test_each_views_gate_weighs_outliers_over_its_own_image(truth) -> None:
    """The outlier density 1 / A is over the camera's own image: a 1280 x 960 camera 1 beside a VGA camera 0."""
    shape = default_shape()
    rig = _rig()
    obs = _observations(truth[:3], rig, shape, 0.5, 2)
    big = dataclasses.replace(rig.cameras[1], camera=dataclasses.replace(Camera(), width=1280, height=960))
    obs = [o.with_views((Observation(o.views[0].keypoints, o.views[0].confidence, camera=big),)) for o in obs]
    tracker = supervise(LMTracker(Camera(), shape), source="recording", recovery=False, views=2)
    tracker.start(obs[0])
    for o in obs[1:]:
        tracker.step(o)
    assert tracker.gate is not None and tracker.gate.area == 640.0 * 480.0
    assert tracker._view_gates[0].area == 1280.0 * 960.0


def test_several_views_fit_a_hand_off_the_learnt_span_and_one_view_keeps_to_it(truth) -> None:
    """A residual model (``ShapeModel(residual=True)``): with two views its estimate of a hand the training
    subjects do not span comes nearer the truth than the learnt components can; with one view the estimator
    uses the learnt components alone, exactly as the plain model does."""
    subjects = make_subjects(9, 24)
    shapes, names = [s.shape for s in subjects[:8]], [f"s{i}" for i in range(8)]
    plain = ShapeModel(n_components=4).fit(shapes, names)
    full = ShapeModel(n_components=4, residual=True).fit(shapes, names)
    outsider = subjects[8].shape  # not a training subject
    poses = truth[::2]
    rig = _rig()

    def estimate(model: ShapeModel, views: int) -> ShapeEstimator:
        estimator = ShapeEstimator(model, rig.cameras[0].camera)
        for pose, observation in zip(poses, _observations(poses, rig, outsider, 0.5, views, seed=3)):
            estimator.observe(pose, observation)
        return estimator

    def error_mm(shape) -> float:
        local = forward_kinematics_local(poses[:, 7:], shape) - forward_kinematics_local(poses[:, 7:], outsider)
        return 1000.0 * float(np.linalg.norm(local, axis=-1).mean())

    two_plain, two_full = estimate(plain, 2), estimate(full, 2)
    assert two_full.coordinates_.shape == (1 + SHAPE_DIM,) and two_plain.coordinates_.shape == (5,)
    assert two_full.windows_ > 4  # the several-view schedule: an adjustment every views_window keyframes
    assert error_mm(two_full.shape) < 0.8 * error_mm(two_plain.shape)  # measured 1.08 mm against 1.64
    one_plain, one_full = estimate(plain, 1), estimate(full, 1)
    assert one_full.coordinates_.shape == (5,)
    assert np.array_equal(one_full.coordinates_, one_plain.coordinates_)


def test_frames_of_several_cameras_after_one_camera_widen_the_estimate_without_losing_it(truth) -> None:
    """One-camera frames estimate in the learnt components; when frames of several cameras follow, the estimate
    carries over into the completed model's coordinates (residual ones at 0) and the shape is the same."""
    subjects = make_subjects(9, 24)
    full = ShapeModel(n_components=4, residual=True).fit([s.shape for s in subjects[:8]], [f"s{i}" for i in range(8)])
    rig = _rig()
    estimator = ShapeEstimator(full, rig.cameras[0].camera)
    poses = truth[:8]
    for pose, observation in zip(poses[:5], _observations(poses[:5], rig, subjects[8].shape, 0.5, 1)):
        estimator.observe(pose, observation)
    assert estimator.windows_ == 1 and estimator.coordinates_.shape == (5,)
    before, shape = estimator.coordinates_.copy(), estimator.shape
    estimator.observe(poses[5], _observations(poses[5:6], rig, subjects[8].shape, 0.5, 2)[0])
    assert estimator.coordinates_.shape == (1 + SHAPE_DIM,)
    assert np.array_equal(estimator.coordinates_[:5], before) and not estimator.coordinates_[5:].any()
    assert estimator.information_.shape == (SHAPE_DIM, SHAPE_DIM)
    np.testing.assert_allclose(full.shape(estimator.coordinates_).bone_lengths, shape.bone_lengths, atol=1e-12)
