"""`recorder import stb`: joint 0 is STB's palm centre; free-motion recording with K_left."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from support import one_line_error

from handreplay.formats.recording import wrist_is_measured
from handreplay.formats.recording_io import read_recording
from handreplay.recorder.cli import main
from handreplay.recorder.importers import shared
from handreplay.recorder.importers.stb import estimate_wrist
from handreplay.tracking.hand_model import default_shape, forward_kinematics, neutral_pose

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("HANDREPLAY_DATA", ROOT.parent / "shared" / "data"))
STB = DATA / "stb-counting" / "stb_b1counting.npz"
K = np.array([[822.79, 0.0, 318.47], [0.0, 822.79, 250.31], [0.0, 0.0, 1.0]])


def counting_joints(T: int = 12) -> np.ndarray:
    """Right-hand joints of a hand that curls and opens its fingers, 0.66 m from the camera."""
    poses = np.tile(neutral_pose((0.1, 0.0, 0.66)), (T, 1))
    flex = 0.6 * (1 - np.cos(np.linspace(0, 2 * np.pi, T))) / 2 + 0.1
    for f in range(1, 5):
        poses[:, 7 + 4 * f + 1 : 7 + 4 * f + 4] = flex[:, None] * (1 + 0.2 * f)
    return forward_kinematics(poses, default_shape())


def as_stb(joints: np.ndarray) -> np.ndarray:
    """Joint 0 replaced by the palm centre (midpoint of wrist and MCP centroid), as STB stores it."""
    out = joints.copy()
    out[:, 0] = 0.5 * (joints[:, 0] + joints[:, [5, 9, 13, 17]].mean(axis=1))
    return out


def _save(path: Path, stb_joints: np.ndarray, **extra: object) -> Path:
    arrays = {"joints": stb_joints.astype(np.float32), "K_left": K, "image_size": np.array([640, 480])}
    arrays.update(extra)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


def test_wrist_estimate_inverts_the_palm_centre() -> None:
    joints = counting_joints()
    np.testing.assert_allclose(estimate_wrist(as_stb(joints)), joints, atol=1e-12)


@pytest.mark.parametrize("mirror", [False, True])
def test_import_recovers_the_right_hand_and_labels_free(tmp_path: Path, mirror: bool) -> None:
    right = counting_joints()
    stb = as_stb(shared.mirror_x(right) if mirror else right)
    out = tmp_path / "stb.mcap"
    assert main(["import", "stb", str(_save(tmp_path / "s.npz", stb)), "--out", str(out), "--fps", "25"]) == 0
    rec = read_recording(out)
    assert rec.info.extra["side"] == ("left" if mirror else "right")
    assert rec.info.extra["mirrored"] == ("true" if mirror else "false")
    assert "palm centre" in rec.info.extra["joint0"]
    # Joint 0 is an estimate, and declared so.
    assert rec.info.wrist == "estimated" and not wrist_is_measured(rec.info)
    np.testing.assert_allclose(rec.joints, right, atol=1e-6)  # float32 storage of the input
    assert rec.labels == ["free"] * 12 and np.all(np.isnan(rec.phase)) and rec.info.executions == []
    assert (rec.camera.fx, rec.camera.cx, rec.camera.cy, rec.camera.width) == (822.79, 318.47, 250.31, 640)
    np.testing.assert_allclose(rec.keypoints[..., :2], rec.camera.project(rec.joints), atol=1e-3)
    np.testing.assert_array_equal(rec.timestamps_ns, np.arange(12) * 40_000_000)
    model = forward_kinematics(rec.poses, rec.shape)
    np.testing.assert_allclose(rec.fit_residual, np.linalg.norm(model - rec.joints, axis=-1).mean(1), atol=1e-6)
    assert rec.fit_residual.mean() < 0.002


@pytest.mark.parametrize(
    "arrays, message",
    [
        ({"K_left": None}, "lacks array(s) K_left"),
        ({"joints": np.zeros((5, 20, 3))}, "shape (T, 21, 3)"),
        ({"joints": np.zeros((0, 21, 3))}, "no frames"),
        ({"K_left": np.eye(2)}, "3 x 3"),
        ({"image_size": np.array([640.0, 480.0])}, "image_size"),
    ],
)
def test_malformed_stb_exits_2(tmp_path: Path, capsys, arrays: dict, message: str) -> None:
    path = _save(tmp_path / "s.npz", as_stb(counting_joints(4)), **arrays)
    assert main(["import", "stb", str(path), "--out", str(tmp_path / "o.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "s.npz" in err and message in err
    assert not (tmp_path / "o.mcap").exists()


def test_nan_missing_file_and_existing_output_exit_2(tmp_path: Path, capsys) -> None:
    joints = as_stb(counting_joints(4))
    joints[2, 7, 0] = np.nan
    assert main(["import", "stb", str(_save(tmp_path / "s.npz", joints)), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "first in frame 2" in capsys.readouterr().err
    assert main(["import", "stb", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "o.mcap").write_bytes(b"x")
    good = _save(tmp_path / "g.npz", as_stb(counting_joints(4)))
    assert main(["import", "stb", str(good), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "--force" in capsys.readouterr().err and (tmp_path / "o.mcap").read_bytes() == b"x"


@pytest.mark.realdata
@pytest.mark.skipif(not STB.is_file(), reason="real data absent")
def test_real_stb_is_a_left_hand_by_chirality_and_fit(tmp_path: Path) -> None:
    with np.load(STB) as data:
        joints, K_left = data["joints"][::10], data["K_left"]  # 150 frames of varied counting postures
    small = tmp_path / "stb150.npz"
    np.savez(small, joints=joints, K_left=K_left, image_size=np.array([640, 480]))
    auto, right = tmp_path / "auto.mcap", tmp_path / "right.mcap"
    assert main(["import", "stb", str(small), "--out", str(auto)]) == 0
    assert main(["import", "stb", str(small), "--out", str(right), "--side", "right"]) == 0
    a, r = read_recording(auto), read_recording(right)
    assert a.info.extra["side"] == "left" and a.info.extra["mirrored"] == "true"
    # Unmirrored, K_left puts the joints where the image shows the hand (frame 0: 390-500 px, 175-330 px).
    uv = K_left @ joints[0, 1:].T.astype(float)
    uv = (uv[:2] / uv[2]).T
    np.testing.assert_allclose(r.keypoints[0, 1:, :2], uv, atol=1e-3)
    assert np.all((uv[:, 0] > 380) & (uv[:, 0] < 510) & (uv[:, 1] > 170) & (uv[:, 1] < 360))
    # The right-hand model fits the mirrored joints far better than the joints as given.
    assert a.fit_residual.mean() < 0.3 * r.fit_residual.mean()
    assert a.fit_residual.mean() < 0.003 and a.info.generator["fit_residual_joints_1_20_mean_m"] < 0.003


@pytest.mark.parametrize(
    "arrays, message",
    [
        ({"K_left": np.array([["822", "0", "318"], ["0", "822", "250"], ["0", "0", "1"]])}, "numeric"),
        ({"K_left": np.array("not a matrix")}, "3 x 3 numeric"),
        ({"joints": np.zeros((4, 21, 3))}, "degenerate"),
    ],
)
def test_string_intrinsics_and_zero_joints_exit_2(tmp_path: Path, capsys, arrays: dict, message: str) -> None:
    path = _save(tmp_path / "s.npz", as_stb(counting_joints(4)), **arrays)
    assert main(["import", "stb", str(path), "--out", str(tmp_path / "o.mcap")]) == 2
    err = one_line_error(capsys)
    assert "s.npz" in err and message in err
    assert not (tmp_path / "o.mcap").exists()


def test_one_zero_frame_is_named(tmp_path: Path, capsys) -> None:
    joints = as_stb(counting_joints(6))
    joints[3] = 0.0
    assert main(["import", "stb", str(_save(tmp_path / "s.npz", joints)), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "degenerate" in (err := one_line_error(capsys)) and "first in frame 3" in err


@pytest.mark.parametrize(
    "option, message",
    [
        (("--seed", "-1"), "--seed must be a non-negative integer"),
        (("--noise-px", "1e300"), "--noise-px must be a finite number of pixels in 0..100"),
        (("--fps", "inf"), "--fps must be a finite frame rate"),
        (("--fps", "1e-300"), "--fps must be a finite frame rate"),
    ],
)
def test_bad_options_exit_2(tmp_path: Path, capsys, option: tuple[str, str], message: str) -> None:
    path = _save(tmp_path / "s.npz", as_stb(counting_joints(4)))
    assert main(["import", "stb", str(path), "--out", str(tmp_path / "o.mcap"), *option]) == 2
    assert message in one_line_error(capsys)
    assert not (tmp_path / "o.mcap").exists()


@pytest.mark.parametrize("content", [b"\x89MCAP0\r\n" + b"\x00" * 64, b"seq,subject\n0,s\n", b""])
def test_a_file_that_is_no_npz_says_so(tmp_path: Path, capsys, content: bytes) -> None:
    path = tmp_path / "clip.mcap"
    path.write_bytes(content)
    assert main(["import", "stb", str(path), "--out", str(tmp_path / "o.mcap")]) == 2
    err = one_line_error(capsys)
    assert "clip.mcap: not an .npz file" in err and "pickled" not in err


def test_output_folder_must_exist_and_output_not_be_a_folder(tmp_path: Path, capsys) -> None:
    path = _save(tmp_path / "s.npz", as_stb(counting_joints(4)))
    assert main(["import", "stb", str(path), "--out", str(tmp_path / "no" / "o.mcap")]) == 2
    assert "does not exist" in one_line_error(capsys) and not (tmp_path / "no").exists()
    assert main(["import", "stb", str(path), "--out", str(tmp_path)]) == 2
    assert "is a directory" in one_line_error(capsys)
    (tmp_path / "o.mcap").write_bytes(b"x")
    assert main(["import", "stb", str(path), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "output exists already (use --force to overwrite)" in one_line_error(capsys)


@pytest.mark.parametrize("mirror", [False, True])
def test_stereo_import_is_the_rectified_pair_and_triangulates_back(tmp_path: Path, mirror: bool) -> None:
    right = counting_joints()
    stb = as_stb(shared.mirror_x(right) if mirror else right)
    path = _save(tmp_path / "s.npz", stb, baseline_m=np.float64(0.12))
    out = tmp_path / "stereo.mcap"
    assert main(["import", "stb", str(path), "--out", str(out), "--stereo"]) == 0
    rec = read_recording(out)
    assert rec.n_cameras == 2 and rec.info.generator["baseline_m"] == 0.12
    (view,) = rec.views
    # The right camera: K_left, the left camera's orientation, the baseline along x (mirrored with the scene).
    assert view.camera.camera == rec.camera and view.camera.orientation == (1.0, 0.0, 0.0, 0.0)
    assert view.camera.position == ((-0.12 if mirror else 0.12), 0.0, 0.0)
    np.testing.assert_array_equal(view.timestamps_ns, rec.timestamps_ns)
    disparity = rec.keypoints[..., 0] - view.keypoints[..., 0]  # u_left - u_right = fx b / z (unmirrored)
    np.testing.assert_allclose(np.abs(disparity), rec.camera.fx * 0.12 / rec.joints[..., 2], rtol=1e-4)
    observed = np.stack([rec.keypoints[..., :2], view.keypoints[..., :2]])
    np.testing.assert_allclose(rec.rig.triangulate(observed), rec.joints, atol=2e-4)
    # Camera 0 is the import without --stereo.
    mono = tmp_path / "mono.mcap"
    assert main(["import", "stb", str(path), "--out", str(mono)]) == 0
    np.testing.assert_array_equal(read_recording(mono).keypoints, rec.keypoints)


def test_stereo_without_a_baseline_exits_2(tmp_path: Path, capsys) -> None:
    path = _save(tmp_path / "s.npz", as_stb(counting_joints()))
    assert main(["import", "stb", str(path), "--out", str(tmp_path / "o.mcap"), "--stereo"]) == 2
    assert "baseline_m" in one_line_error(capsys)
    bad = _save(tmp_path / "b.npz", as_stb(counting_joints()), baseline_m=np.float64(-1.0))
    assert main(["import", "stb", str(bad), "--out", str(tmp_path / "o.mcap"), "--stereo"]) == 2
    assert "baseline_m must be one number" in one_line_error(capsys)


@pytest.mark.realdata
@pytest.mark.skipif(not STB.is_file(), reason="real data absent")
def test_real_stb_imports_as_its_stereo_pair(tmp_path: Path) -> None:
    with np.load(STB) as data:
        joints, K_left, baseline = data["joints"][::25], data["K_left"], data["baseline_m"]
    small = tmp_path / "stb60.npz"
    np.savez(small, joints=joints, K_left=K_left, baseline_m=baseline, image_size=np.array([640, 480]))
    out = tmp_path / "stereo.mcap"
    assert main(["import", "stb", str(small), "--out", str(out), "--stereo", "--side", "right"]) == 0
    rec = read_recording(out)
    assert rec.views[0].camera.position == (float(baseline), 0.0, 0.0)
    # Unmirrored, the right camera sees the hand left of where the left camera does (positive disparity),
    # and both views triangulate to the data's joints 1-20.
    assert np.all(rec.keypoints[..., 0] > rec.views[0].keypoints[..., 0])
    observed = np.stack([rec.keypoints[..., :2], rec.views[0].keypoints[..., :2]])
    np.testing.assert_allclose(rec.rig.triangulate(observed)[:, 1:], joints[:, 1:], atol=2e-4)
