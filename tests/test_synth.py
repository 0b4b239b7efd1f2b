"""Synthetic grasp generator: actions, subjects, executions, labels, observations, determinism."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from handreplay.formats.recording import FREE_LABEL
from handreplay.recorder.synth.actions import (
    ACTIONS,
    KEY_PHASES,
    finger_limits,
    get_action,
    style_synergies,
)
from handreplay.recorder.synth.catalogue import ACTION_DESCRIPTIONS, DEFAULT_ACTIONS, PRESET_NAMES
from handreplay.recorder.synth.generator import (
    SynthSettings,
    aligned_phase,
    execution_key_postures,
    generate_sequence,
    make_subject,
    make_subjects,
    max_key_deviation,
    min_jerk,
    noise_bound,
    random_posture,
    time_warp,
)
from handreplay.tracking.alignment import frame_phases, phase_to_time
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    POSE_LOWER,
    POSE_UPPER,
    default_shape,
    forward_kinematics,
    forward_kinematics_local,
    palm_frame,
    project_keypoints,
)
from handreplay.tracking.rotations import quat_to_matrix

SEED = 7
EXECUTIONS = 2


@pytest.fixture(scope="module")
def subject():
    return make_subject(SEED, 3)


@pytest.fixture(scope="module")
def recording(subject):
    return generate_sequence(subject, list(ACTIONS), executions_per_action=EXECUTIONS)


# --- actions ---------------------------------------------------------------------------


def test_the_catalogue_names_every_action_and_preset_in_order():
    # recorder/synth/catalogue.py holds what `recorder synth --help` shows, apart from the tables it describes.
    from handreplay.recorder.synth.presets import PRESETS

    assert tuple(ACTION_DESCRIPTIONS) == tuple(ACTIONS)
    assert all(ACTIONS[name].description == text for name, text in ACTION_DESCRIPTIONS.items())
    assert PRESET_NAMES == (*PRESETS, "samples")


def test_at_least_five_actions_with_three_key_postures_inside_the_limits():
    lower, upper = finger_limits()
    assert len(ACTIONS) >= 5 and set(DEFAULT_ACTIONS) <= set(ACTIONS)
    for action in ACTIONS.values():
        assert action.key_postures.shape == (3, 20)
        assert np.all(action.key_postures >= lower) and np.all(action.key_postures <= upper), action.name
        # Each key posture differs from the next: the action moves between them.
        assert np.all(np.abs(np.diff(action.key_postures, axis=0)).max(axis=1) > np.deg2rad(10.0)), action.name
        assert action.description


def _tip_distance(angles: np.ndarray, a: int, b: int | tuple[int, int]) -> float:
    joints = forward_kinematics_local(angles, default_shape())
    target = joints[b] if isinstance(b, int) else 0.5 * (joints[b[0]] + joints[b[1]])
    return float(np.linalg.norm(joints[a] - target))


@pytest.mark.parametrize(
    "name, contacts",
    [
        ("precision_pinch", [(4, 8)]),  # thumb tip on index tip
        ("tripod", [(4, 8), (4, 12)]),  # thumb tip on index and middle tips
        ("lateral_key", [(4, (6, 7))]),  # thumb tip on the index's middle phalanx
    ],
)
def test_precision_grasps_close_the_thumb_onto_the_right_finger(name, contacts):
    action = get_action(name)
    for a, b in contacts:
        assert _tip_distance(action.end, a, b) < 0.025
        # The preshape (middle key posture) opens the hand wide first.
        assert _tip_distance(action.middle, a, b) > 0.08


@pytest.mark.parametrize("name, ratio", [("power_cylinder", 0.75), ("spherical", 0.9), ("hook", 0.75)])
def test_whole_hand_grasps_curl_all_fingers_at_the_end(name, ratio):
    action = get_action(name)
    joints_mid = forward_kinematics_local(action.middle, default_shape())
    joints_end = forward_kinematics_local(action.end, default_shape())
    for tip, base in ((8, 5), (12, 9), (16, 13), (20, 17)):
        # Fingertips move closer to their own knuckles as the hand closes (less around a ball).
        mid = np.linalg.norm(joints_mid[tip] - joints_mid[base])
        end = np.linalg.norm(joints_end[tip] - joints_end[base])
        assert end < ratio * mid, (name, tip)


def test_unknown_action_names_the_known_ones():
    with pytest.raises(KeyError, match="power_cylinder"):
        get_action("juggle")


# --- timing helpers --------------------------------------------------------------------


def test_time_warp_is_monotone_and_fixes_the_ends():
    t = np.linspace(0.0, 1.0, 401)
    for a1 in np.linspace(-0.49, 0.49, 7):
        for a2 in np.linspace(-0.49, 0.49, 7):
            w = time_warp(t, a1, a2)
            assert w[0] == 0.0 and abs(w[-1] - 1.0) < 1e-12
            assert np.all(np.diff(w) > 0.0)
    assert np.allclose(min_jerk(np.array([0.0, 0.5, 1.0])), [0.0, 0.5, 1.0])


def test_aligned_phase_is_piecewise_linear_through_the_key_frames():
    phase = aligned_phase(21, 8)
    assert phase[0] == 0.0 and phase[8] == 0.5 and phase[-1] == 1.0
    assert np.allclose(np.diff(phase[:9]), 0.5 / 8) and np.allclose(np.diff(phase[8:]), 0.5 / 12)
    # The same warp the priors' training aligns executions with, exactly.
    assert np.array_equal(phase, frame_phases(21, [0, 8, 20], KEY_PHASES))
    for n in (18, 27, 36):
        for middle in range(1, n - 1):
            phase = aligned_phase(n, middle)
            assert np.array_equal(phase, frame_phases(n, [0, middle, n - 1], KEY_PHASES))
            assert np.allclose(phase_to_time(phase, [0, middle, n - 1], KEY_PHASES), np.arange(n), atol=1e-9)


# --- sequences -------------------------------------------------------------------------


def test_labels_phase_and_executions_agree(recording):
    labels = np.array(recording.labels)
    phase = recording.phase
    in_execution = np.zeros(recording.n_frames, dtype=bool)
    previous_end = -1
    assert len(recording.info.executions) == EXECUTIONS * len(ACTIONS)
    for ex in recording.info.executions:
        assert previous_end < ex.start < ex.middle < ex.end, ex
        previous_end = ex.end
        span = slice(ex.start, ex.end + 1)
        assert np.all(labels[span] == ex.action)
        p = phase[span]
        assert p[0] == 0.0 and phase[ex.middle] == 0.5 and p[-1] == 1.0
        # The labelled phase is the inverse of the warp training aligns the execution with.
        assert np.array_equal(p, frame_phases(len(p), (0, ex.middle - ex.start, ex.end - ex.start), KEY_PHASES))
        assert np.all(np.diff(p) > 0.0)
        in_execution[span] = True
    assert np.all(labels[~in_execution] == FREE_LABEL)
    assert np.all(np.isnan(phase[~in_execution])) and np.all(np.isfinite(phase[in_execution]))
    # Free motion before the first and after the last execution.
    assert not in_execution[0] and not in_execution[-1]
    counts = {name: sum(ex.action == name for ex in recording.info.executions) for name in ACTIONS}
    assert set(counts.values()) == {EXECUTIONS}


def test_execution_lengths_and_middle_position_follow_the_settings(recording):
    settings = SynthSettings()
    lo, hi = settings.execution_frames
    lengths = [ex.end - ex.start + 1 for ex in recording.info.executions]
    assert all(lo <= n <= hi for n in lengths) and lo == 18 and hi == 36
    for ex in recording.info.executions:
        fraction = (ex.middle - ex.start) / (ex.end - ex.start)
        assert 0.3 <= fraction <= 0.7


def test_speed_differs_between_subjects_and_lengths_cover_the_range():
    subjects = make_subjects(SEED, 12)
    lengths = []
    means = []
    for s in subjects:
        rec = generate_sequence(s, ["tripod"], executions_per_action=3, shuffle=False)
        n = [ex.end - ex.start + 1 for ex in rec.info.executions]
        lengths += n
        means.append(np.mean(n))
    assert min(lengths) <= 22 and max(lengths) >= 31
    assert max(means) - min(means) >= 5.0


def test_key_postures_match_the_action_within_the_style_spread(recording, subject):
    bound = max_key_deviation(subject.settings)
    deviations = []
    for ex in recording.info.executions:
        action = get_action(ex.action)
        for k, frame in enumerate((ex.start, ex.middle, ex.end)):
            assert recording.phase[frame] == KEY_PHASES[k]
            d = recording.poses[frame, 7:] - action.key_postures[k]
            assert np.all(np.abs(d) <= bound + 1e-12)
            deviations.append(d)
    deviations = np.array(deviations)
    # The style spread is real but small: a few degrees on average.
    assert np.deg2rad(1.0) < np.sqrt(np.mean(deviations**2)) < np.deg2rad(10.0)


def test_fingers_move_monotonically_and_non_uniformly_between_key_postures(recording):
    halfway = []
    for ex in recording.info.executions:
        for first, last in ((ex.start, ex.middle), (ex.middle, ex.end)):
            k0, k1 = recording.poses[first, 7:], recording.poses[last, 7:]
            span = k1 - k0
            progress = (recording.poses[first : last + 1, 7:] - k0) @ span / (span @ span)
            assert np.all(np.diff(progress) >= -1e-9) and abs(progress[-1] - 1.0) < 1e-9
            t = np.linspace(0.0, 1.0, len(progress))
            halfway.append(np.interp(0.5, t, progress))
    # A random time warp per segment: the progress at half time varies between segments.
    assert np.std(halfway) > 0.03


def test_poses_stay_inside_the_joint_limits_and_move_smoothly(recording):
    poses = recording.poses
    assert np.all(poses[:, 7:] >= POSE_LOWER[7:]) and np.all(poses[:, 7:] <= POSE_UPPER[7:])
    assert np.allclose(np.linalg.norm(poses[:, 3:7], axis=1), 1.0)
    steps = np.linalg.norm(np.diff(recording.joints, axis=0), axis=-1).max(axis=1)
    assert steps.max() < 0.05  # metres per frame at 30 fps: no jumps at segment seams
    assert np.abs(np.diff(poses[:, 7:], axis=0)).max() < np.deg2rad(20.0)
    # No velocity jumps where free motion meets an execution (both are at rest there).
    assert np.abs(np.diff(poses[:, 7:], 2, axis=0)).max() < np.deg2rad(8.0)
    assert np.linalg.norm(np.diff(poses[:, :3], 2, axis=0), axis=1).max() < 0.012
    depth = poses[:, 2]
    assert np.all((depth >= 0.35) & (depth <= 0.7))


def test_the_hand_approaches_the_grasp_point_during_each_execution(recording):
    for ex in recording.info.executions:
        path = recording.poses[ex.start : ex.end + 1, :3]
        to_goal = np.linalg.norm(path - path[-1], axis=1)
        assert to_goal[0] >= 0.03
        assert np.all(np.diff(to_goal) <= 1e-12)


def test_joints_are_the_forward_kinematics_of_the_poses(recording, subject):
    assert recording.shape == subject.shape
    assert np.array_equal(recording.joints, forward_kinematics(recording.poses, subject.shape))


def test_pose_translation_and_rotation_are_the_palm_frame_of_the_joints(recording):
    # Subjects' shapes keep the model's palm-frame definition (scaling is per palm axis).
    centre, R = palm_frame(recording.joints)
    assert np.allclose(centre, recording.poses[:, :3], atol=1e-9)
    assert np.allclose(R, quat_to_matrix(recording.poses[:, 3:7]), atol=1e-9)


def test_keypoints_are_noisy_projections_with_confidences(recording, subject):
    kp = recording.keypoints
    assert kp.dtype == np.float32
    conf = kp[..., 2].astype(float)
    visible = conf > 0
    uv = project_keypoints(recording.poses, recording.camera, subject.shape)
    error = np.abs(kp[..., :2].astype(float) - uv)
    bound = noise_bound(conf, subject.settings)[..., None] + 1e-3  # float32 rounding of pixels
    assert np.all(error[visible] <= np.broadcast_to(bound, error.shape)[visible])
    assert 0.5 < np.sqrt(np.mean(error[visible] ** 2)) < 3.0
    inside = (kp[..., 0] >= 0) & (kp[..., 0] < 640) & (kp[..., 1] >= 0) & (kp[..., 1] < 480)
    assert np.array_equal(visible, inside)
    assert visible.mean() > 0.97
    assert conf[visible].min() >= subject.settings.confidence_min and conf.max() <= 1.0
    assert 0.05 < conf[visible].std() and 0.7 < conf[visible].mean() < 0.95


def test_keypoints_outside_the_image_get_confidence_zero(subject):
    # Push the hand toward the image border: some keypoints leave the image.
    settings = replace(SynthSettings(), palm_u=(0.06, 0.09))
    shifted = replace(subject, settings=settings)
    rec = generate_sequence(shifted, ["spherical"], shuffle=False)
    kp = rec.keypoints
    outside = (kp[..., 0] < 0) | (kp[..., 0] >= 640) | (kp[..., 1] < 0) | (kp[..., 1] >= 480)
    assert outside.any()
    assert np.all(kp[..., 2][outside] == 0) and np.all(kp[..., 2][~outside] > 0)


def test_another_camera_keeps_the_hand_in_its_view(subject):
    camera = Camera(fx=1000.0, fy=1000.0, cx=640.0, cy=360.0, width=1280, height=720)
    rec = generate_sequence(subject, ["tripod", "spherical"], camera=camera)
    assert rec.camera == camera
    assert (rec.keypoints[..., 2] > 0).mean() > 0.97
    uv = project_keypoints(rec.poses, camera, subject.shape)
    assert np.abs(rec.keypoints[..., :2] - uv).max() <= noise_bound(0.0, subject.settings) + 1e-3


def test_info_is_complete_and_json_serialisable(recording, subject):
    info = recording.info
    assert info.subject == subject.name == "synth-s03"
    assert info.source == "synthetic" and info.fps == 30.0
    assert info.actions == list(ACTIONS)
    gen = json.loads(json.dumps(info.generator))
    assert gen["seed"] == SEED and gen["subject_index"] == 3
    assert gen["settings"] == json.loads(json.dumps(SynthSettings().to_dict()))
    assert SynthSettings.from_dict(gen["settings"]) == SynthSettings()
    assert np.array_equal(recording.timestamps_ns, np.round(np.arange(recording.n_frames) * 1e9 / 30).astype(np.int64))


# --- subjects and determinism ----------------------------------------------------------


def test_subjects_differ_in_shape_style_and_speed():
    subjects = make_subjects(SEED, 8)
    lengths = np.array([s.shape.hand_length() for s in subjects])
    assert lengths.std() / lengths.mean() > 0.03
    assert np.all((lengths > 0.13) & (lengths < 0.23))
    bones = np.array([s.shape.bone_lengths / s.scale for s in subjects])
    assert bones.std(axis=0).min() > 0.0  # per-bone variation on top of the scale
    styles = np.array([s.key_postures(get_action("tripod")) for s in subjects])
    assert styles.std(axis=0).mean() > np.deg2rad(2.0)
    assert len({round(s.mean_frames, 6) for s in subjects}) == 8


def test_same_seed_same_sequence_other_seed_other_sequence(recording):
    again = generate_sequence(make_subject(SEED, 3), list(ACTIONS), executions_per_action=EXECUTIONS)
    for name in ("keypoints", "poses", "joints", "timestamps_ns"):
        assert np.array_equal(getattr(again, name), getattr(recording, name))
    assert np.array_equal(again.phase, recording.phase, equal_nan=True)
    assert again.labels == recording.labels and again.info == recording.info
    other = generate_sequence(make_subject(SEED + 1, 3), list(ACTIONS), executions_per_action=EXECUTIONS)
    assert other.n_frames != recording.n_frames or not np.array_equal(other.poses, recording.poses)
    assert other.shape != recording.shape


def test_a_subject_does_not_depend_on_how_many_are_drawn_or_the_actions():
    assert make_subjects(SEED, 5)[3].shape == make_subject(SEED, 3).shape
    s = make_subject(SEED, 3)
    tripod = s.key_postures(get_action("tripod"))
    assert np.array_equal(tripod, make_subjects(SEED, 4)[3].key_postures(get_action("tripod")))
    # Different sequences of one subject differ.
    a = generate_sequence(s, ["tripod"], sequence_index=0)
    b = generate_sequence(s, ["tripod"], sequence_index=1)
    assert a.n_frames != b.n_frames or not np.array_equal(a.poses, b.poses)


def test_random_postures_stay_inside_the_limits():
    lower, upper = finger_limits()
    rng = np.random.default_rng(0)
    postures = np.array([random_posture(rng, lower, upper) for _ in range(500)])
    assert np.all(postures >= lower) and np.all(postures <= upper)
    # They cover open and curled hands.
    index_pip = np.rad2deg(postures[:, 6])
    assert index_pip.min() < 10 and index_pip.max() > 75


def test_bad_settings_and_arguments_raise_value_error(subject):
    for bad in (
        replace(SynthSettings(), execution_frames=(30, 20)),
        replace(SynthSettings(), free_frames=(1, 5)),
        replace(SynthSettings(), warp_strength=1.0),
        replace(SynthSettings(), noise_px=-1.0),
    ):
        with pytest.raises(ValueError):
            generate_sequence(replace(subject, settings=bad), ["tripod"])
    with pytest.raises(ValueError):
        generate_sequence(subject, ["tripod"], executions_per_action=0)
    with pytest.raises(ValueError):
        generate_sequence(subject, [])
    with pytest.raises(KeyError):
        generate_sequence(subject, ["juggle"])


# --- posture style: low-rank synergies, contact ------------------------------------------


def _execution_keys(action_name: str, n_subjects: int = 80, seed: int = SEED) -> tuple[np.ndarray, list]:
    """(n_subjects, 3, 20) the key postures of one execution per subject."""
    action = get_action(action_name)
    subjects = make_subjects(seed, n_subjects)
    keys = [execution_key_postures(np.random.default_rng([seed, s.index]), s, action) for s in subjects]
    return np.array(keys), subjects


def _top_share(X: np.ndarray, k: int) -> float:
    ev = np.linalg.eigvalsh(np.cov(X.reshape(len(X), -1), rowvar=False))[::-1]
    return float(ev[:k].sum() / ev.sum())


@pytest.mark.parametrize("name", list(ACTIONS))
def test_style_varies_executions_across_subjects_in_a_few_synergies(name):
    keys, _ = _execution_keys(name)
    X = keys.reshape(len(keys), -1)
    # Four directions hold most of the variance of 60 key-posture angles over 80 subjects
    # (independent offsets per angle would spread it: ~25 % in the top four).
    assert _top_share(X, 4) > 0.85
    assert _top_share(X, 1) < 0.85  # more than one synergy
    # ... and they are the action's synergies: their span holds that variance too.
    D = style_synergies(get_action(name)).reshape(4, -1).T
    Q, _ = np.linalg.qr(D)
    centred = X - X.mean(axis=0)
    assert np.sum((centred @ Q) ** 2) / np.sum(centred**2) > 0.8


def test_a_subjects_executions_share_its_style():
    action = get_action("spherical")
    subjects = make_subjects(SEED, 12)
    keys = np.array([[execution_key_postures(np.random.default_rng([i, s.index]), s, action)[2] for i in range(6)]
                     for s in subjects])
    within = keys.var(axis=1).sum(axis=-1).mean()
    between = keys.mean(axis=1).var(axis=0).sum()
    assert within < 0.3 * between


def test_style_synergies_are_independent_unit_directions():
    for action in ACTIONS.values():
        D = style_synergies(action)
        assert D.shape == (4, 3, 20)
        assert np.allclose(np.abs(D).reshape(4, -1).max(axis=1), 1.0)
        assert np.linalg.matrix_rank(D.reshape(4, -1), tol=1e-6) == 4
        flex = [4 * f + j for f in range(1, 5) for j in (1, 2, 3)]
        assert np.all(D[0][:, flex] > 0)  # curl closes every finger joint
        assert np.all(D[1][:, 4:] == 0)  # opposition moves the thumb only


@pytest.mark.parametrize("name", ["precision_pinch", "tripod", "lateral_key"])
def test_precision_contacts_hold_for_every_subject(name):
    action = get_action(name)
    keys, subjects = _execution_keys(name, n_subjects=40)
    ref = forward_kinematics_local(action.end, default_shape())
    target = list(action.contact)
    d0 = np.linalg.norm(ref[4] - ref[target].mean(axis=0))
    for k, s in zip(keys, subjects):
        joints = forward_kinematics_local(k[2], s.shape)
        d = np.linalg.norm(joints[4] - joints[target].mean(axis=0))
        assert abs(d - s.scale * d0) < 0.002, (s.index, d)
    lower, upper = finger_limits()
    assert np.all(keys >= lower) and np.all(keys <= upper)
