"""tracking.track_recovery and tracking.supervisor: a wrong 3D pose is found and replaced; a good one is left alone."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.formats.recording_io import read_recording
from handreplay.tracking.finger_anatomy import implausible_fingers
from handreplay.tracking.hand_model import forward_kinematics, project_keypoints
from handreplay.tracking.metrics import wrist_aligned_errors
from handreplay.tracking.registry import make_tracker
from handreplay.tracking.rotations import quat_multiply, rotvec_to_quat
from handreplay.tracking.supervisor import Supervisor
from handreplay.tracking.track_recovery import TrackRecovery, pixel_residual
from handreplay.tracking.tracker import Decision, Estimate, Observation

DEMO = "recordings/demo.mcap"


@pytest.fixture(scope="module")
def demo():
    return read_recording(DEMO)


def _estimate(pose: np.ndarray, rec) -> Estimate:
    joints = forward_kinematics(pose, rec.shape)
    decision = Decision("free", "free", "hold", {"free": 0.0}, {"free": 1.0})
    return Estimate(pose=pose, joints=joints, keypoints=rec.camera.project(joints), model="free",
                    phase=float("nan"), latent=np.zeros(0), decision=decision)


def _flipped(pose: np.ndarray) -> np.ndarray:
    """The hand turned 180 degrees about the camera's x axis through the palm centre: palm the other way."""
    out = pose.copy()
    out[3:7] = quat_multiply(rotvec_to_quat(np.array([np.pi, 0.0, 0.0])), pose[3:7])
    return out


def _observation(rec, t: int, visible: np.ndarray | None = None) -> Observation:
    uv = project_keypoints(rec.poses[t], rec.camera, rec.shape)
    conf = np.ones(21) if visible is None else visible.astype(float)
    return Observation(uv, conf)


def test_pixel_residual_is_the_mean_over_visible_keypoints() -> None:
    obs = Observation(np.zeros((21, 2)), np.r_[np.ones(2), np.zeros(19)])
    predicted = np.zeros((21, 2))
    predicted[0] = [3.0, 4.0]
    predicted[5] = [100.0, 0.0]  # hidden: ignored
    assert pixel_residual(predicted, obs) == pytest.approx(2.5)
    assert np.isnan(pixel_residual(predicted, Observation(np.zeros((21, 2)), np.zeros(21))))


def test_a_start_from_few_keypoints_is_replaced_when_the_whole_hand_shows(demo) -> None:
    palm = np.zeros(21, dtype=bool)
    palm[[0, 5, 9, 13, 17]] = True
    recovery = TrackRecovery(demo.camera)
    recovery.reset(_observation(demo, 100, palm), _estimate(demo.poses[100], demo))
    wrong = _estimate(_flipped(demo.poses[101]), demo)
    obs = _observation(demo, 101)
    result = recovery.check(obs, wrong, None, demo.shape)
    assert result is not None and result.reason == "coverage"
    assert result.cost_after < 0.8 * result.cost_before and result.pixel_error_after < 3.0
    # The fresh fit of one frame (the tracker refines it on the next ones) against the flipped palm.
    fresh = 1000 * wrist_aligned_errors(forward_kinematics(result.pose, demo.shape), demo.joints[101]).mean()
    flipped = 1000 * wrist_aligned_errors(wrong.joints, demo.joints[101]).mean()
    assert fresh < 10.0 and flipped > 10 * fresh
    assert np.array_equal(result.previous_pose, wrong.pose)
    # Once per track: a later frame with the whole hand is not re-tested for coverage.
    recovery._wait = 0
    assert recovery.check(_observation(demo, 102), _estimate(demo.poses[102], demo), None, demo.shape) is None


def test_a_track_that_fits_the_keypoints_stands(demo) -> None:
    palm = np.zeros(21, dtype=bool)
    palm[[0, 5, 9, 13, 17]] = True
    recovery = TrackRecovery(demo.camera)
    recovery.reset(_observation(demo, 200, palm), _estimate(demo.poses[200], demo))
    assert recovery.check(_observation(demo, 201), _estimate(demo.poses[201], demo), None, demo.shape) is None
    assert recovery.attempts == 1  # tested, and kept


def test_a_sudden_rise_of_the_residual_is_tested_after_patience_frames(demo) -> None:
    recovery = TrackRecovery(demo.camera, patience=2, cooldown=0)
    recovery.reset(_observation(demo, 300), _estimate(demo.poses[300], demo))
    rng = np.random.default_rng(0)
    for t in range(301, 311):  # healthy frames: observations 1 px off the estimate
        obs = Observation(project_keypoints(demo.poses[t], demo.camera, demo.shape) + rng.normal(0, 0.7, (21, 2)),
                          np.ones(21))
        assert recovery.check(obs, _estimate(demo.poses[t], demo), None, demo.shape) is None
    assert recovery.attempts == 0
    first = recovery.check(_observation(demo, 311), _estimate(_flipped(demo.poses[311]), demo), None, demo.shape)
    assert first is None and recovery.attempts == 0  # one frame high: not yet
    second = recovery.check(_observation(demo, 312), _estimate(_flipped(demo.poses[312]), demo), None, demo.shape)
    assert second is not None and second.reason == "residual" and recovery.attempts == 1
    joints = forward_kinematics(second.pose, demo.shape)
    assert 1000 * wrist_aligned_errors(joints, demo.joints[312]).mean() < 10.0


def test_an_implausible_finger_is_restarted_from_its_mean_posture(demo) -> None:
    from handreplay.formats.shape_file import load_shape_model

    prior = load_shape_model("recordings/shape_model.npz").finger_prior
    recovery = TrackRecovery(demo.camera, finger_prior=prior, patience=2, cooldown=0)
    t = 40
    recovery.reset(_observation(demo, t), _estimate(demo.poses[t], demo))
    odd = demo.poses[t + 1].copy()
    odd[7 + 12:7 + 16] = np.radians([8.0, -23.0, 110.0, 33.0])  # the ring finger seen on the demo
    assert implausible_fingers(odd[7:])[3] and not implausible_fingers(demo.poses[t + 1, 7:]).any()
    assert recovery.check(_observation(demo, t + 1), _estimate(odd, demo), None, demo.shape) is None  # 1 frame
    result = recovery.check(_observation(demo, t + 1), _estimate(odd, demo), None, demo.shape)
    assert result is not None and result.reason == "implausible"
    ring = slice(13, 17)
    before = np.linalg.norm(_estimate(odd, demo).joints[ring] - demo.joints[t + 1, ring], axis=1).mean()
    after = np.linalg.norm(forward_kinematics(result.pose, demo.shape)[ring] - demo.joints[t + 1, ring], axis=1).mean()
    assert after < 0.3 * before and not implausible_fingers(result.pose[7:]).any()


def test_a_valid_posture_outside_the_grasps_that_fits_the_keypoints_stands(demo) -> None:
    """STB counting (real free motion) shows little fingers at MCP 80, PIP 5, DIP 85 degrees: far beyond every
    grasp the finger prior learnt, but a valid hand, so the anatomical test does not doubt it and nothing is
    tried. The grasp quantile (``implausible="prior"``, the test before issue 21) flags and tests it; the keypoints
    (1 px noise) say it is right: the refit from the mean posture fits them no better, so the track stands
    (a grasp prior alone, with the old 20 % margin, replaced it by a posture 40 degrees off)."""
    from handreplay.formats.shape_file import load_shape_model

    prior = load_shape_model("recordings/shape_model.npz").finger_prior
    t = 40
    pose = demo.poses[t + 1].copy()
    pose[7 + 16:7 + 20] = np.radians([0.0, 80.0, 5.0, 85.0])
    noisy = project_keypoints(pose, demo.camera, demo.shape) + np.random.default_rng(0).normal(0.0, 1.0, (21, 2))
    obs = Observation(noisy, np.ones(21))
    assert prior.implausible(pose[7:])[4] and not implausible_fingers(pose[7:]).any()
    for test, attempts in (("anatomy", 0), ("prior", 1)):
        recovery = TrackRecovery(demo.camera, finger_prior=prior, patience=2, cooldown=0, implausible=test)
        recovery.reset(obs, _estimate(demo.poses[t], demo))
        assert recovery.check(obs, _estimate(pose, demo), None, demo.shape) is None
        assert recovery.check(obs, _estimate(pose, demo), None, demo.shape) is None and recovery.attempts == attempts


def test_the_grasp_test_steps_aside_while_the_grasps_do_not_explain_the_hand(demo) -> None:
    """A thumb extended backwards (CMC flexion -30 degrees) is a valid hand but no grasp: on a grasp sequence
    it is how a track goes wrong (the demo's thumbs at -16 to -33 where the truth was +15 to +22), on counting
    it is the truth. The grasp quantile tests it while the last frames were grasps, not after frames that the
    grasps did not explain (a little finger at MCP 80, PIP 5, DIP 85: STB counting's)."""
    from handreplay.formats.shape_file import load_shape_model

    prior = load_shape_model("recordings/shape_model.npz").finger_prior
    t = 40
    thumb = demo.poses[t + 12].copy()
    thumb[7:11] = np.radians([5.0, -30.0, 5.0, 5.0])
    counting = demo.poses[t].copy()
    counting[7 + 16:7 + 20] = np.radians([0.0, 80.0, 5.0, 85.0])
    assert prior.implausible(thumb[7:])[0] and not implausible_fingers(thumb[7:]).any()
    assert prior.implausible(counting[7:])[4] and not implausible_fingers(counting[7:]).any()
    assert not prior.implausible(demo.poses[t:t + 12, 7:]).any()
    def seen(pose: np.ndarray) -> Observation:  # the keypoints of the track's own pose: it fits them exactly
        return Observation(project_keypoints(pose, demo.camera, demo.shape), np.ones(21))

    for little, attempts in ((None, 1), (counting[7 + 16:7 + 20], 0)):
        recovery = TrackRecovery(demo.camera, finger_prior=prior, patience=2, cooldown=0)
        recovery.reset(seen(demo.poses[t]), _estimate(demo.poses[t], demo))
        for i in range(t + 1, t + 12):
            pose = demo.poses[i].copy()
            if little is not None:
                pose[7 + 16:7 + 20] = little
            assert recovery.check(seen(pose), _estimate(pose, demo), None, demo.shape) is None
        for _ in range(2):
            recovery.check(seen(thumb), _estimate(thumb, demo), None, demo.shape)
        assert recovery.attempts == attempts


def test_settings_are_checked() -> None:
    from handreplay.tracking.camera import Camera

    with pytest.raises(ValueError):
        TrackRecovery(Camera(), residual_factor=1.0)
    with pytest.raises(ValueError):
        TrackRecovery(Camera(), margin=1.0)
    with pytest.raises(ValueError):
        TrackRecovery(Camera(), posture_margin=1.0)
    with pytest.raises(ValueError):
        TrackRecovery(Camera(), implausible="gaussian")
    with pytest.raises(ValueError):
        TrackRecovery(Camera(), aside_share=1.5)


# -- the supervisor with real trackers

def _run(sup, rec, frames):
    out = []
    for i in frames:
        obs = Observation.from_array(rec.keypoints[i])
        out.append(sup.start(obs) if i == frames[0] else sup.step(obs))
    return out


def test_a_supervisor_without_estimator_or_recovery_changes_nothing(demo) -> None:
    frames = list(range(40))
    bare = make_tracker("lm-free", demo.camera, demo.shape, None, np.random.default_rng(0))
    plain = _run(bare, demo, frames)
    sup = Supervisor(make_tracker("lm-free", demo.camera, demo.shape, None, np.random.default_rng(0)),
                     source="recording")
    wrapped = _run(sup, demo, frames)
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(plain, wrapped, strict=True))
    assert wrapped[0].shape_change is not None and wrapped[0].shape_change.source == "recording"
    assert all(e.shape_change is None and e.recovery is None for e in wrapped[1:])
    assert sup.settings()["shape"] == {"source": "recording"} and sup.settings()["recovery"] is None


@pytest.mark.parametrize("tracker", ["lm-free", "pf-free"])
def test_the_supervisor_recovers_a_track_thrown_onto_the_flipped_palm(demo, tracker) -> None:
    sup = Supervisor(make_tracker(tracker, demo.camera, demo.shape, None, np.random.default_rng(1), n_particles=200),
                     source="recording", recovery=TrackRecovery(demo.camera))
    estimates = _run(sup, demo, list(range(100, 130)))
    # The track is thrown onto the palm-flipped pose (as a start from a few keypoints would leave it).
    sup.tracker.relocate(_flipped(estimates[-1].pose))
    later = [sup.step(Observation.from_array(demo.keypoints[t])) for t in range(130, 150)]
    recovered = [i for i, e in enumerate(later) if e.recovery is not None]
    assert recovered and recovered[0] <= 5
    wa = [1000 * wrist_aligned_errors(e.joints, demo.joints[130 + i])[1:].mean() for i, e in enumerate(later)]
    assert max(wa[recovered[0]:]) < 20.0 and max(wa[:recovered[0]]) > 30.0


def test_relocating_the_lm_tracker_moves_its_next_start(demo) -> None:
    tracker = make_tracker("lm-free", demo.camera, demo.shape, None, np.random.default_rng(0))
    _run(tracker, demo, list(range(0, 10)))
    tracker.relocate(demo.poses[400])
    estimate = tracker.step(Observation.from_array(demo.keypoints[401]))
    assert 1000 * wrist_aligned_errors(estimate.joints, demo.joints[401])[1:].mean() < 10.0


def test_relocating_the_particle_filter_moves_its_cloud_rigidly(demo) -> None:
    pf = make_tracker("pf-free", demo.camera, demo.shape, None, np.random.default_rng(0), n_particles=100)
    last = _run(pf, demo, list(range(0, 10)))[-1]
    before = pf._x.copy()
    target = _flipped(last.pose)
    target[:3] += [0.02, -0.01, 0.05]
    pf.relocate(target)
    after = pf._x
    # Distances between particles' palm centres, and their rotations relative to each other, are kept.
    d0 = np.linalg.norm(before[:, None, :3] - before[None, :, :3], axis=-1)
    d1 = np.linalg.norm(after[:, None, :3] - after[None, :, :3], axis=-1)
    assert np.allclose(d0, d1, atol=1e-12)
    q0 = np.abs(np.einsum("ni,mi->nm", before[:, 3:7], before[:, 3:7]))
    q1 = np.abs(np.einsum("ni,mi->nm", after[:, 3:7], after[:, 3:7]))
    assert np.allclose(q0, q1, atol=1e-9)
    assert np.allclose(pf._estimate_pose, target)


@pytest.mark.parametrize("supervise", ["fit", "estimate"])
def test_the_gate_and_recovery_judge_lms_free_fit_which_stays_lm_frees(demo, supervise) -> None:
    """lm's track is its free fit (its estimate is that fit under the learnt prior): judged by the fit, the gate and
    the recovery see what lm-free's see, so the fit stays lm-free's bit for bit under confident outliers; judged by
    the estimate (``supervise="estimate"``, the default) the prior's estimate moves the gate's decisions."""
    from handreplay.formats.priors_file import load_priors
    from handreplay.tracking.corruption import corrupt, parse_corruption
    from handreplay.tracking.outliers import KeypointGate

    priors = load_priors("recordings/priors.npz")
    frames = range(100, 160)
    kp = demo.keypoints[100:160]
    dirty = corrupt(parse_corruption("outliers=0.1:30-80"), kp[..., :2], kp[..., 2], np.random.default_rng(3))
    observed = np.concatenate([dirty.keypoints, dirty.confidence[..., None]], axis=2)
    area = float(demo.camera.width * demo.camera.height)

    def supervised(name: str, **overrides) -> list[Estimate]:
        models = priors.models() if name == "lm" else None
        tracker = make_tracker(name, demo.camera, demo.shape, models, np.random.default_rng(0),
                               pose_prior=priors.pose_prior() if models else None, **overrides)
        sup = Supervisor(tracker, source="recording", recovery=TrackRecovery(demo.camera), gate=KeypointGate(area))
        obs = [Observation.from_array(observed[i]) for i in range(len(frames))]
        return [sup.start(obs[0])] + [sup.step(o) for o in obs[1:]]

    free = supervised("lm-free")
    lm = supervised("lm", supervise=supervise)
    # (a recovery replaces a frame's estimate, not the fit that frame's step made: those frames are left out)
    kept = [a.recovery is None and b.recovery is None for a, b in zip(free, lm, strict=True)]
    same = [np.array_equal(a.pose, b.fits["free"].pose) for a, b, k in zip(free, lm, kept) if k]
    assert all(same) == (supervise == "fit")
    if supervise == "fit":
        assert [e.recovery is None for e in free] == [e.recovery is None for e in lm]
    # the estimate is the fit under the prior: it differs from the fit it filters
    assert not all(np.array_equal(e.pose, e.fits["free"].pose) for e in lm)
