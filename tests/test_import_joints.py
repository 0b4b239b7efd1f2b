"""`recorder import joints` (DexYCB-layout archives) and the key-posture rule."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import grasp_poses, make_archive, one_line_error, right_and_left

from handreplay.common.errors import InputError
from handreplay.formats.recording_io import read_recording
from handreplay.recorder.cli import main
from handreplay.recorder.importers import keyposture, shared
from handreplay.recorder.importers.joints import load_archive, select
from handreplay.tracking.alignment import frame_phases, phase_to_time
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import default_shape, forward_kinematics, neutral_pose

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("HANDREPLAY_DATA", ROOT.parent / "shared" / "data"))
DEXYCB = DATA / "dexycb-grasps"


def _run(*argv: object) -> int:
    return main([str(a) for a in argv])


# ----------------------------------------------------------------------------- key postures


def test_key_postures_of_a_synthetic_grasp() -> None:
    T, stop, hold, widest = 40, 20, 4, 10
    joints = forward_kinematics(grasp_poses(T, stop, hold, widest), default_shape())
    key = keyposture.find_key_postures(joints, np.arange(T) / 30.0)
    assert key.rule == "valley" and key.start == 0
    assert stop <= key.end <= stop + hold + 3  # closure: the hand stopped, the lift begins
    assert abs(key.middle - widest) <= 1
    phase = keyposture.grasp_phase(T, key)
    assert phase[key.start] == 0 and phase[key.middle] == 0.5 and phase[key.end] == 1
    assert np.all(np.diff(phase) >= 0) and np.all(phase[key.end :] == 1)


def test_key_postures_fall_back_without_a_stop_and_handle_gaps() -> None:
    T = 30
    poses = np.tile(neutral_pose((0.0, 0.0, 0.6)), (T, 1))
    poses[:, 0] = np.linspace(-0.1, 0.1, T)  # constant speed: no valley
    joints = forward_kinematics(poses, default_shape())
    key = keyposture.find_key_postures(joints, np.arange(T) / 30.0)
    assert key.rule == "fallback" and 0 <= key.middle <= key.end < T
    # Dropped frames: times with a gap give the same speed, so no valley appears at the gap.
    keep = np.r_[0:10, 14:T]
    key_gap = keyposture.find_key_postures(joints[keep], keep / 30.0)
    assert key_gap.rule == "fallback"
    np.testing.assert_allclose(keyposture.hand_speed(joints[keep], keep / 30.0), 0.2 / (T - 1) * 30, rtol=1e-6)


def test_moving_average_and_degenerate_phase() -> None:
    np.testing.assert_allclose(keyposture.moving_average(np.array([0.0, 3.0, 6.0, 0.0]), 3), [1.5, 3.0, 3.0, 3.0])
    # Middle on the start: training's warp puts phases 0..0.5 on frame 0, so the label runs 0.5 -> 1.
    phase = keyposture.grasp_phase(5, keyposture.KeyPostures(0, 0, 4, "valley"))
    np.testing.assert_array_equal(phase, [0.5, 0.625, 0.75, 0.875, 1.0])
    # Middle on the end: 0 -> 0.5 over the segment, then the later key phase 1 on the end frame.
    phase = keyposture.grasp_phase(7, keyposture.KeyPostures(0, 4, 4, "valley"))
    np.testing.assert_array_equal(phase, [0, 0.125, 0.25, 0.375, 1.0, 1.0, 1.0])
    rng = np.random.default_rng(5)
    for _ in range(200):
        s, m, e = np.sort(rng.integers(0, 12, 3))
        m = rng.choice([s, e, m])  # coincident key postures often
        T = int(e) + int(rng.integers(1, 4))
        phase = keyposture.grasp_phase(T, keyposture.KeyPostures(int(s), int(m), int(e), "valley"))
        assert np.all(np.isnan(phase[:s]))
        np.testing.assert_array_equal(phase[s:], frame_phases(T, (s, m, e))[s:])
        np.testing.assert_allclose(phase_to_time(phase[s : e + 1], (s, m, e)), np.arange(s, e + 1), atol=1e-9)


# ----------------------------------------------------------------------------- simulation


def test_simulated_keypoints_noise_confidence_and_image_bounds() -> None:
    joints = forward_kinematics(grasp_poses(40), default_shape())
    camera = Camera()
    exact = shared.simulate_keypoints(joints, camera, 0.0, np.random.default_rng(0))
    np.testing.assert_allclose(exact[..., :2], camera.project(joints), atol=1e-3)
    inside = (exact[..., 0] < 640) & (exact[..., 0] >= 0) & (exact[..., 1] >= 0) & (exact[..., 1] < 480)
    np.testing.assert_array_equal(exact[..., 2], inside.astype(np.float32))
    noisy = shared.simulate_keypoints(joints, Camera(width=4000, height=4000, cx=2000, cy=2000), 2.0,
                                      shared.sequence_rng(7, 3))
    err = noisy[..., :2] - Camera(width=4000, height=4000, cx=2000, cy=2000).project(joints)
    assert np.std(err) == pytest.approx(2.0, rel=0.1)
    np.testing.assert_allclose(noisy[..., 2], np.exp(-np.sum(err**2, -1) / 32.0), atol=2e-4)
    again = shared.simulate_keypoints(joints, Camera(width=4000, height=4000, cx=2000, cy=2000), 2.0,
                                      shared.sequence_rng(7, 3))
    np.testing.assert_array_equal(noisy, again)
    behind = joints.copy()
    behind[..., 2] *= -1
    assert np.all(shared.simulate_keypoints(behind, camera, 0.0, np.random.default_rng(0))[..., 2] == 0)


def test_handedness_tells_mirrored_hands_apart() -> None:
    right, left = right_and_left()
    assert np.all(shared.handedness(right[4:]) == 1) and np.all(shared.handedness(left[4:]) == -1)


# ----------------------------------------------------------------------------- the importer


def test_import_fits_mirrors_drops_and_labels(tmp_path: Path, capsys) -> None:
    right, left = right_and_left(24)
    valid = np.ones(24, bool)
    valid[[0, 1, 10]] = False
    left_bad = left.copy()
    left_bad[10] = np.nan  # invalid frames may hold anything
    archive = make_archive(tmp_path / "a", [
        {"joints": right, "subject": "subject-01", "side": "right", "object": "002_can"},
        {"joints": left_bad, "valid": valid, "subject": "subject-02", "side": "left", "object": "025_mug"},
    ])
    out = tmp_path / "out"
    assert _run("import", "joints", archive, "--out", out, "--summary-json", tmp_path / "s.json") == 0
    printed = capsys.readouterr().out
    assert "subject-01" in printed and "subject-02" in printed and "wrote 2 recordings (45 frames)" in printed
    a = read_recording(out / "subject-01_002_can_0000.mcap")
    b = read_recording(out / "subject-02_025_mug_0001.mcap")
    # Ground-truth joints are the data's; the left hand mirrored back into the right hand.
    np.testing.assert_allclose(a.joints, right.astype(np.float32), atol=1e-7)
    np.testing.assert_allclose(b.joints, right[valid].astype(np.float32), atol=1e-7)
    assert b.info.extra["mirrored"] == "true" and b.info.extra["side"] == "left"
    np.testing.assert_array_equal(b.timestamps_ns, np.round((np.nonzero(valid)[0] - 2) * 1e9 / 30))
    # Poses are fits: the model at the poses reproduces the joints; the residual says by how much.
    for rec in (a, b):
        model = forward_kinematics(rec.poses, rec.shape)
        res = np.linalg.norm(model - rec.joints, axis=-1).mean(axis=1)
        np.testing.assert_allclose(rec.fit_residual, res, atol=1e-6)
        assert rec.fit_residual.mean() < 0.002  # the data came from the model
        np.testing.assert_allclose(rec.keypoints[..., :2], rec.camera.project(rec.joints), atol=1e-3)
        (ex,) = rec.info.executions
        assert rec.labels == [ex.action] * rec.n_frames and rec.info.actions == [ex.action]
        assert rec.phase[ex.end] == 1 and np.all(np.diff(rec.phase) >= 0)
        np.testing.assert_array_equal(rec.phase, frame_phases(rec.n_frames, (ex.start, ex.middle, ex.end)))
        assert rec.info.source == "dexycb" and rec.info.fps == 30
    assert a.info.executions[0].action == "002_can" and a.info.subject == "subject-01"
    assert 11 <= a.info.executions[0].end <= 17


def test_output_is_deterministic_for_any_jobs(tmp_path: Path) -> None:
    right, left = right_and_left(16)
    archive = make_archive(tmp_path / "a", [
        {"joints": right, "subject": "s1", "side": "right", "object": "o1"},
        {"joints": left, "subject": "s2", "side": "left", "object": "o2"},
    ])
    assert _run("import", "joints", archive, "--out", tmp_path / "one", "--noise-px", 1.5, "--seed", 3) == 0
    assert _run("import", "joints", archive, "--out", tmp_path / "two", "--noise-px", 1.5, "--seed", 3,
                "--jobs", 2) == 0
    names = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert names == ["s1_o1_0000.mcap", "s2_o2_0001.mcap"]
    for name in names:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
    # A sequence's noise depends on (seed, seq) only, not on the other sequences imported.
    assert _run("import", "joints", archive, "--out", tmp_path / "three", "--noise-px", 1.5, "--seed", 3,
                "--subject", "s2") == 0
    assert (tmp_path / "three" / names[1]).read_bytes() == (tmp_path / "one" / names[1]).read_bytes()


@pytest.mark.slow
def test_parallel_import_ends_quietly(tmp_path: Path) -> None:
    """The worker processes of ``--jobs 2`` end on their own. The pool's exit used to terminate them,
    and each idle one then printed a SIGTERM traceback (``shared.signals`` is inherited through fork)
    in about half the runs: two runs make a miss unlikely. As the console script, because a forked
    worker's stderr escapes pytest's capture. Off a terminal the import prints progress lines."""
    right, left = right_and_left(16)
    archive = make_archive(tmp_path / "a", [
        {"joints": hand, "subject": f"s{i}", "side": side, "object": f"o{i}"}
        for i, (hand, side) in enumerate([(right, "right"), (left, "left"), (right, "right"), (left, "left")])
    ])
    for attempt in range(2):
        done = subprocess.run([sys.executable, "-m", "handreplay.recorder.cli", "import", "joints", str(archive),
                               "--out", str(tmp_path / f"out{attempt}"), "--jobs", "2"],
                              capture_output=True, text=True, timeout=120,
                              env={**os.environ, "HANDREPLAY_PROGRESS_S": "0"})
        assert done.returncode == 0, done.stderr
        assert "Traceback" not in done.stderr, done.stderr
        assert "import joints: 1/4 seqs (25%)" in done.stderr and "import joints: 4/4 seqs in" in done.stderr


def test_filters_and_label_column(tmp_path: Path) -> None:
    right, left = right_and_left(8)
    archive = make_archive(tmp_path / "a", [
        {"joints": right, "subject": "subject-01", "side": "right", "object": "002_can"},
        {"joints": left, "subject": "subject-03", "side": "left", "object": "025_mug"},
        {"joints": right, "subject": "subject-03", "side": "right", "object": "002_can"},
    ])
    loaded = load_archive(archive)
    assert select(loaded, subjects=["3"]) == [1, 2]
    assert select(loaded, subjects=["subject-01", "3"], objects=["can"]) == [0, 2]
    assert select(loaded, sides=["left"]) == [1]
    assert select(loaded, limit=2) == [0, 1]
    out = tmp_path / "out"
    assert _run("import", "joints", archive / "grasps.npz", "--out", out, "--object", "mug",
                "--label-column", "source_id") == 0
    (only,) = out.iterdir()
    assert read_recording(only).info.executions[0].action == "take_1"


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.pop("valid"), "lacks array(s) valid"),
        (lambda d: d.update(joints=d["joints"][:, :20]), "shape (N, 21, 3)"),
        (lambda d: d.update(valid=d["valid"][:-1]), "valid must have shape"),
        (lambda d: d.update(seq_frames=d["seq_frames"] + 5), "outside the"),
        (lambda d: d.update(seq_first_frame=d["seq_first_frame"].astype(float)), "integer array"),
    ],
)
def test_malformed_npz_exits_2(tmp_path: Path, capsys, change, message: str) -> None:
    right, _ = right_and_left(8)
    archive = make_archive(tmp_path / "a", [{"joints": right, "subject": "s", "side": "right", "object": "o"}])
    with np.load(archive / "grasps.npz") as data:
        arrays = {k: data[k] for k in data.files}
    change(arrays)
    np.savez(archive / "grasps.npz", **arrays)
    assert _run("import", "joints", archive, "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "grasps.npz" in err and message in err
    assert not (tmp_path / "out").exists()


def test_bad_content_exits_2_before_writing(tmp_path: Path, capsys) -> None:
    right, _ = right_and_left(8)
    nan = right.copy()
    nan[3, 5, 1] = np.nan
    valid = np.zeros(8, bool)
    archive = make_archive(tmp_path / "a", [
        {"joints": right, "subject": "s", "side": "right", "object": "o"},
        {"joints": nan, "subject": "s", "side": "right", "object": "o"},
        {"joints": right, "valid": valid, "subject": "t", "side": "right", "object": "o"},
    ])
    out = tmp_path / "out"
    assert _run("import", "joints", archive, "--out", out) == 2
    assert "sequence 1 has NaN" in capsys.readouterr().err and not out.exists()
    assert _run("import", "joints", archive, "--out", out, "--subject", "t") == 2
    assert "sequence 2 has no valid frames" in capsys.readouterr().err and not out.exists()
    assert _run("import", "joints", archive, "--out", out, "--subject", "t", "--skip-empty") == 2
    assert "no sequences to import" in capsys.readouterr().err
    assert _run("import", "joints", archive, "--out", out, "--subject", "nobody") == 2
    assert "no sequence has subject 'nobody' (available: s, t)" in capsys.readouterr().err
    assert _run("import", "joints", archive, "--out", out, "--label-column", "colour") == 2
    assert "label column 'colour'" in capsys.readouterr().err
    assert _run("import", "joints", tmp_path / "missing", "--out", out) == 2
    assert "no such file" in capsys.readouterr().err
    assert _run("import", "joints", archive, "--out", out, "--fx", -3) == 2
    assert "focal lengths must be positive" in capsys.readouterr().err
    (archive / "index.csv").unlink()
    assert _run("import", "joints", archive, "--out", out) == 2
    assert "index.csv not found" in capsys.readouterr().err


@pytest.mark.parametrize("drop, message", [(("side",), "lacks column(s) side"), (("seq",), "lacks column(s) seq")])
def test_missing_index_columns_exit_2(tmp_path: Path, capsys, drop: tuple[str, ...], message: str) -> None:
    right, _ = right_and_left(8)
    archive = make_archive(tmp_path / "a", [{"joints": right, "subject": "s", "side": "right", "object": "o"}],
                           drop_columns=drop)
    assert _run("import", "joints", archive, "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "index.csv" in err and message in err


def test_existing_outputs_are_refused_then_forced(tmp_path: Path, capsys) -> None:
    right, _ = right_and_left(8)
    archive = make_archive(tmp_path / "a", [{"joints": right, "subject": "s", "side": "right", "object": "o"}])
    out = tmp_path / "out"
    (out).mkdir()
    (out / "s_o_0000.mcap").write_bytes(b"old")
    assert _run("import", "joints", archive, "--out", out) == 2
    err = capsys.readouterr().err
    assert "s_o_0000.mcap: output exists already (use --force to overwrite); 1 of the 1 output(s) exist" in err
    assert (out / "s_o_0000.mcap").read_bytes() == b"old"
    assert _run("import", "joints", archive, "--out", out, "--force") == 0
    assert read_recording(out / "s_o_0000.mcap").n_frames == 8


# ----------------------------------------------------------------------------- real data


@pytest.mark.realdata
@pytest.mark.skipif(not (DEXYCB / "index.csv").is_file(), reason="real data absent")
def test_real_dexycb_sequences_import(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert _run("import", "joints", DEXYCB, "--out", out, "--subject", "1", "--object", "mug", "--limit", "2",
                "--noise-px", "1") == 0
    recs = [read_recording(p) for p in sorted(out.glob("*.mcap"))]
    assert len(recs) == 2
    for rec in recs:
        assert rec.info.subject == "subject-01" and rec.info.actions == ["025_mug"]
        assert rec.fit_residual.mean() < 0.008
        (ex,) = rec.info.executions
        assert 0 == ex.start < ex.middle < ex.end < rec.n_frames - 10  # the lift follows the closure
        assert np.mean(rec.keypoints[..., 2] > 0) > 0.5


# ----------------------------------------------------------------------------- bad options and degenerate data


def _one_sequence(tmp_path: Path, T: int = 8, **extra: object) -> Path:
    right, _ = right_and_left(T)
    return make_archive(tmp_path / "a", [{"joints": right, "subject": "s", "side": "right", "object": "o", **extra}])


@pytest.mark.parametrize(
    "option, message",
    [
        (("--seed", "-1"), "--seed must be a non-negative integer, got -1"),
        (("--noise-px", "1e300"), "--noise-px must be a finite number of pixels in 0..100"),
        (("--noise-px", "nan"), "--noise-px"),
        (("--noise-px", "-0.5"), "--noise-px"),
        (("--fps", "inf"), "--fps must be a finite frame rate"),
        (("--fps", "1e-300"), "--fps must be a finite frame rate"),
        (("--fps", "0"), "--fps must be a finite frame rate"),
    ],
)
def test_bad_simulation_options_exit_2_before_any_output(tmp_path: Path, capsys, option, message: str) -> None:
    archive = _one_sequence(tmp_path)
    out = tmp_path / "out"
    assert _run("import", "joints", archive, "--out", out, *option) == 2
    assert message in one_line_error(capsys)
    assert not out.exists()


def test_frame_timestamps_validate_fps_and_keep_gaps() -> None:
    np.testing.assert_array_equal(shared.frame_timestamps(3, 25.0), [0, 40_000_000, 80_000_000])
    np.testing.assert_array_equal(shared.frame_timestamps(np.array([0, 2, 5]), 10.0), [0, 200_000_000, 500_000_000])
    assert shared.frame_timestamps(4, 30.0).dtype == np.int64
    for fps in (float("inf"), float("nan"), 0.0, -30.0, 1e-300, 1e5):
        with pytest.raises(InputError, match="--fps"):
            shared.frame_timestamps(3, fps)
    # At the lowest fps, timestamps still fit int64 for millions of frames; beyond that they do not.
    with pytest.raises(InputError, match="int64"):
        shared.frame_timestamps(np.array([0, 10**7]), shared.MIN_FPS)


def test_all_zero_valid_frame_is_refused_naming_the_sequence(tmp_path: Path, capsys) -> None:
    right, _ = right_and_left(8)
    zeroed = right.copy()
    zeroed[4] = 0.0
    archive = make_archive(tmp_path / "a", [
        {"joints": right, "subject": "s", "side": "right", "object": "o"},
        {"joints": zeroed, "subject": "t", "side": "right", "object": "o"},
    ])
    out = tmp_path / "out"
    assert _run("import", "joints", archive, "--out", out) == 2
    err = one_line_error(capsys)
    assert "grasps.npz" in err and "sequence 1 frame 4" in err and "degenerate" in err
    assert not out.exists()
    # Marked invalid, the same frame is simply dropped.
    valid = np.ones(8, bool)
    valid[4] = False
    archive = make_archive(tmp_path / "b", [{"joints": zeroed, "valid": valid, "subject": "t", "side": "right",
                                             "object": "o"}])
    assert _run("import", "joints", archive, "--out", out) == 0
    assert read_recording(out / "t_o_0000.mcap").n_frames == 7


def test_sequences_with_fewer_than_three_valid_frames_fail_or_are_skipped(tmp_path: Path, capsys) -> None:
    right, _ = right_and_left(8)
    two = np.zeros(8, bool)
    two[[3, 5]] = True
    archive = make_archive(tmp_path / "a", [
        {"joints": right, "subject": "s", "side": "right", "object": "o"},
        {"joints": right, "valid": two, "subject": "t", "side": "right", "object": "o"},
    ])
    out = tmp_path / "out"
    assert _run("import", "joints", archive, "--out", out) == 2
    err = one_line_error(capsys)
    assert "sequence 1 has only 2 valid frame(s), fewer than 3" in err and "--skip-empty" in err
    assert not out.exists()
    assert _run("import", "joints", archive, "--out", out, "--skip-empty") == 0
    assert sorted(p.name for p in out.iterdir()) == ["s_o_0000.mcap"]


def test_non_npz_input_says_so(tmp_path: Path, capsys) -> None:
    archive = _one_sequence(tmp_path)
    fake = tmp_path / "fake.npz"
    fake.write_text("seq,subject\n0,s\n")
    assert _run("import", "joints", fake, "--index", archive / "index.csv", "--out", tmp_path / "out") == 2
    err = one_line_error(capsys)
    assert "fake.npz: not an .npz file" in err and "pickled" not in err
    assert not (tmp_path / "out").exists()


def test_summary_json_path_is_checked_before_importing(tmp_path: Path, capsys) -> None:
    archive = _one_sequence(tmp_path)
    out = tmp_path / "out"
    assert _run("import", "joints", archive, "--out", out, "--summary-json", tmp_path) == 2
    assert "is a directory" in one_line_error(capsys) and not out.exists()
    assert _run("import", "joints", archive, "--out", out, "--summary-json", tmp_path / "no" / "s.json") == 2
    assert "does not exist" in one_line_error(capsys) and not out.exists()
    old = tmp_path / "s.json"
    old.write_text("old")
    assert _run("import", "joints", archive, "--out", out, "--summary-json", old) == 2
    assert "output exists already (use --force to overwrite)" in one_line_error(capsys) and not out.exists()
    assert _run("import", "joints", archive, "--out", out, "--summary-json", old, "--force") == 0
    rows = json.loads(old.read_text())["subjects"]
    assert [r["subject"] for r in rows] == ["s", "all"] and rows[1]["frames"] == 8
    # A summary inside the output folder that the import creates is fine.
    assert _run("import", "joints", archive, "--out", tmp_path / "new", "--summary-json",
                tmp_path / "new" / "s.json") == 0
    assert (tmp_path / "new" / "s.json").is_file() and (tmp_path / "new" / "s_o_0000.mcap").is_file()


def test_sequence_whose_key_postures_span_one_frame_fails_or_is_skipped(tmp_path: Path, capsys) -> None:
    right, _ = right_and_left(24)
    short = np.zeros(24, bool)
    short[:4] = True  # the approach only: the fallback rule puts the closure on the first frame
    archive = make_archive(tmp_path / "a", [
        {"joints": right, "subject": "s", "side": "right", "object": "o"},
        {"joints": right, "valid": short, "subject": "t", "side": "right", "object": "o"},
    ])
    assert keyposture.find_key_postures(right[:4], np.arange(4) / 30.0).end == 0
    out = tmp_path / "out"
    assert _run("import", "joints", archive, "--out", out) == 2
    assert "sequence 1: its key postures give a one-frame execution" in one_line_error(capsys)
    assert not out.exists()
    assert _run("import", "joints", archive, "--out", out, "--skip-empty") == 0
    (only,) = out.iterdir()
    ex = read_recording(only).info.executions[0]
    assert ex.end > ex.start


# ----------------------------------------------------------------------------- several cameras (step 6)


def test_cameras_n_projects_the_joints_into_the_documented_rig(tmp_path: Path, capsys) -> None:
    right, left = right_and_left(20)
    archive = make_archive(tmp_path / "a", [
        {"joints": right, "subject": "subject-01", "side": "right", "object": "002_can"},
        {"joints": left, "subject": "subject-02", "side": "left", "object": "025_mug"},
    ])
    one, four = tmp_path / "one", tmp_path / "four"
    assert _run("import", "joints", archive, "--out", one, "--noise-px", "1") == 0
    assert _run("import", "joints", archive, "--out", four, "--noise-px", "1", "--cameras", "4") == 0
    for name in ("subject-01_002_can_0000.mcap", "subject-02_025_mug_0001.mcap"):
        mono, rec = read_recording(one / name), read_recording(four / name)
        assert rec.n_cameras == 4 and rec.info.generator["cameras"] == 4
        np.testing.assert_array_equal(rec.keypoints, mono.keypoints)  # camera 0 is the one-camera import
        centre = np.median(rec.joints.reshape(-1, 3), axis=0)
        for c, view in enumerate(rec.views, start=1):
            position = np.array(view.camera.position)
            # On the ring: camera 0's distance from the hand, the documented azimuth and elevation.
            assert np.linalg.norm(position - centre) == pytest.approx(np.linalg.norm(centre), rel=1e-9)
            assert view.camera.camera == rec.camera
            assert (view.keypoints[..., 2] > 0).mean() > 0.9
            np.testing.assert_array_equal(view.timestamps_ns, rec.timestamps_ns)
            seen = view.keypoints[..., 2] > 0.5  # small noise: near the exact projection
            err = np.linalg.norm(view.keypoints[..., :2] - view.camera.project(rec.joints), axis=-1)[seen]
            assert np.median(err) < 2.0
        down = [np.array(v.camera.position)[1] - centre[1] for v in rec.views]
        assert down[0] < 0 < down[1] and down[2] < 0  # +20 degrees (up, y down) for odd cameras, -20 for even
        # A 3D joint projected into every camera of the rig triangulates back.
        np.testing.assert_allclose(rec.rig.triangulate(rec.rig.project(rec.joints)), rec.joints, atol=1e-9)
    assert _run("import", "joints", archive, "--out", tmp_path / "x", "--cameras", "0") == 2
    assert "--cameras must be 1 .. 64" in one_line_error(capsys)


@pytest.mark.realdata
@pytest.mark.skipif(not (DEXYCB / "index.csv").is_file(), reason="real data absent")
def test_real_dexycb_sequence_in_a_four_camera_rig(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert _run("import", "joints", DEXYCB, "--out", out, "--subject", "8", "--object", "mug", "--limit", "1",
                "--noise-px", "1", "--cameras", "4") == 0
    (path,) = sorted(out.glob("*.mcap"))
    rec = read_recording(path)
    assert rec.n_cameras == 4
    observed = np.stack([rec.keypoints, *(v.keypoints for v in rec.views)])
    error = np.linalg.norm(rec.rig.triangulate(observed[..., :2], observed[..., 2]) - rec.joints, axis=-1)
    assert np.median(error) < 0.005  # four noisy views of 1 px locate the joints to a few mm
