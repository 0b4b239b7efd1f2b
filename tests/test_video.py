"""`recorder video`: frames through a 2D hand detector (MediaPipe, optional) into a recording."""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from handreplay.common.errors import InputError
from handreplay.formats.recording_io import read_recording
from handreplay.recorder.cli import main
from handreplay.recorder.importers.video import (
    Detection,
    VideoImportOptions,
    choose,
    keypoints_of,
    person_side,
    video_recording,
)

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("HANDREPLAY_DATA", ROOT.parent / "shared" / "data"))
HAS_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None


def _landmarks(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.05, 0.95, size=(21, 2))


class _BrightnessDetector:
    """Fake detector: one hand whose landmarks depend on the image's mean brightness (so the
    test can see which frame went where); no hand on dark frames."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, rgb: np.ndarray) -> list[Detection]:
        self.calls += 1
        level = int(round(rgb.mean() / 20.0))
        if level == 0:
            return []
        return [Detection("Left", 0.3, _landmarks(100)), Detection("Right", 0.8, _landmarks(level))]


def test_choice_follows_mediapipe_mirrored_labels() -> None:
    left_label, right_label = Detection("Left", 0.6, _landmarks(1)), Detection("Right", 0.9, _landmarks(2))
    # MediaPipe's "Left" is the person's right hand in an unmirrored image.
    assert person_side("Left", selfie=False) == "right" and person_side("Left", selfie=True) == "left"
    assert choose([left_label, right_label], "right", selfie=False) is left_label
    assert choose([left_label, right_label], "right", selfie=True) is right_label
    assert choose([left_label, right_label], "any", selfie=False) is right_label
    assert choose([right_label], "right", selfie=False) is None


def test_keypoints_use_the_hand_score_and_zero_outside() -> None:
    lm = _landmarks(3)
    lm[4] = (1.2, 0.5)  # MediaPipe extrapolates beyond the image
    kp = keypoints_of(Detection("Left", 0.75, lm), 640, 480)
    np.testing.assert_allclose(kp[:, 0][np.arange(21) != 4], lm[np.arange(21) != 4, 0] * 640, rtol=1e-6)
    np.testing.assert_allclose(kp[:, 1][np.arange(21) != 4], lm[np.arange(21) != 4, 1] * 480, rtol=1e-6)
    assert kp[4, 2] == 0 and np.all(kp[np.arange(21) != 4, 2] == np.float32(0.75))
    assert np.all(keypoints_of(None, 640, 480) == 0)


def _write_video(path: Path, levels: list[int], size: tuple[int, int] = (64, 48), fps: float = 10.0) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    assert writer.isOpened()
    for level in levels:
        writer.write(np.full((size[1], size[0], 3), level, dtype=np.uint8))
    writer.release()


def test_video_file_frames_images_and_timestamps(tmp_path: Path) -> None:
    clip = tmp_path / "clip.mp4"
    _write_video(clip, [0, 40, 80, 0, 120])
    detector = _BrightnessDetector()
    rec = video_recording(clip, detector, VideoImportOptions(hand="right"), progress=False)
    assert rec.n_frames == 5 == detector.calls
    np.testing.assert_array_equal(rec.timestamps_ns, np.arange(5) * 100_000_000)  # the video's 10 fps
    assert (rec.camera.width, rec.camera.height) == (64, 48)
    assert rec.camera.fx == pytest.approx(615 * 64 / 640) and rec.camera.cx == 32
    # Right hand = MediaPipe label "Left" (score 0.3) on lit frames, nothing on dark ones.
    assert np.all(rec.keypoints[[0, 3], :, 2] == 0)
    assert np.all(rec.keypoints[[1, 2, 4], :, 2] == np.float32(0.3))
    np.testing.assert_allclose(rec.keypoints[1, :, :2], _landmarks(100) * [64, 48], rtol=1e-5)
    decoded = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in rec.images]
    assert all(d.shape == (48, 64, 3) for d in decoded)
    np.testing.assert_allclose([d.mean() for d in decoded], [0, 40, 80, 0, 120], atol=4)


def test_image_folder_is_sorted_and_checked(tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    for name, level in (("b.png", 60), ("a.png", 20), ("c.jpg", 100)):
        cv2.imwrite(str(folder / name), np.full((30, 40, 3), level, dtype=np.uint8))
    (folder / "notes.txt").write_text("ignored")
    rec = video_recording(folder, _BrightnessDetector(), VideoImportOptions(fps=5.0), progress=False)
    # any hand: the highest score ("Right", landmarks from the brightness level) in name order a, b, c.
    for i, level in enumerate((1, 3, 5)):
        np.testing.assert_allclose(rec.keypoints[i, :, :2], _landmarks(level) * [40, 30], rtol=1e-5)
    np.testing.assert_array_equal(rec.timestamps_ns, np.arange(3) * 200_000_000)
    cv2.imwrite(str(folder / "d.png"), np.zeros((31, 40, 3), dtype=np.uint8))
    with pytest.raises(InputError, match="40 x 31"):
        video_recording(folder, _BrightnessDetector(), VideoImportOptions(), progress=False)
    (folder / "d.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot read image"):
        video_recording(folder, _BrightnessDetector(), VideoImportOptions(), progress=False)


def test_bad_inputs_raise_input_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no images"):
        video_recording(empty, _BrightnessDetector(), VideoImportOptions(), progress=False)
    garbage = tmp_path / "clip.mp4"
    garbage.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match="clip.mp4"):
        video_recording(garbage, _BrightnessDetector(), VideoImportOptions(), progress=False)


def test_cli_missing_input_exits_2(tmp_path: Path, capsys) -> None:
    assert main(["video", str(tmp_path / "nothing.mp4"), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.skipif(HAS_MEDIAPIPE, reason="mediapipe is installed")
def test_cli_without_mediapipe_says_how_to_install(tmp_path: Path, capsys) -> None:
    clip = tmp_path / "clip.mp4"
    _write_video(clip, [10, 20])
    out = tmp_path / "o.mcap"
    assert main(["video", str(clip), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'handreplay[detect]'" in err
    assert not out.exists()


@pytest.mark.realdata
@pytest.mark.skipif(not HAS_MEDIAPIPE, reason="needs the detect extra (mediapipe)")
@pytest.mark.skipif(not (DATA / "stb-counting" / "BB_left_0.png").is_file(), reason="real data absent")
def test_mediapipe_on_the_real_stb_image(tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    shutil.copy(DATA / "stb-counting" / "BB_left_0.png", folder / "BB_left_0.png")
    out = tmp_path / "stb.mcap"
    assert main(["video", str(folder), "--out", str(out)]) == 0
    rec = read_recording(out)
    with np.load(DATA / "stb-counting" / "stb_b1counting.npz") as data:
        truth = data["joints"][0].astype(float) @ data["K_left"].T
    truth = truth[:, :2] / truth[:, 2:]
    assert np.all(rec.keypoints[0, :, 2] > 0.5)
    # Joint 0 of STB is the palm centre, MediaPipe's the wrist: compare joints 1-20.
    error = np.linalg.norm(rec.keypoints[0, 1:, :2] - truth[1:], axis=1).mean()
    print(f"MediaPipe mean pixel error on BB_left_0.png (joints 1-20): {error:.2f} px")
    assert error < 15.0
    assert rec.images is not None and cv2.imdecode(np.frombuffer(rec.images[0], np.uint8), 1).shape == (480, 640, 3)



@pytest.mark.parametrize("fps", [float("inf"), 1e-300, 0.0, 2e4])
def test_bad_fps_raises_before_any_detection(tmp_path: Path, fps: float) -> None:
    clip = tmp_path / "clip.mp4"
    _write_video(clip, [40, 80])
    detector = _BrightnessDetector()
    with pytest.raises(InputError, match="--fps must be a finite frame rate in 0.001..10000"):
        video_recording(clip, detector, VideoImportOptions(fps=fps), progress=False)
    assert detector.calls == 0


@pytest.mark.parametrize("fps", ["inf", "1e-300", "nan"])
def test_cli_bad_fps_exits_2(tmp_path: Path, capsys, fps: str) -> None:
    clip = tmp_path / "clip.mp4"
    _write_video(clip, [40])
    assert main(["video", str(clip), "--out", str(tmp_path / "o.mcap"), "--fps", fps]) == 2
    captured = capsys.readouterr()
    assert len(captured.err.strip().splitlines()) == 1 and "--fps must be a finite frame rate" in captured.err
    assert not (tmp_path / "o.mcap").exists()


def test_cli_refuses_an_output_in_a_missing_folder_or_an_existing_one(tmp_path: Path, capsys) -> None:
    clip = tmp_path / "clip.mp4"
    _write_video(clip, [40])
    assert main(["video", str(clip), "--out", str(tmp_path / "no" / "o.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "no").exists()
    (tmp_path / "o.mcap").write_bytes(b"x")
    assert main(["video", str(clip), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "output exists already (use --force to overwrite)" in capsys.readouterr().err
    assert (tmp_path / "o.mcap").read_bytes() == b"x"
