"""The README's sample inputs (recordings/samples/): what make_samples.py writes, and what the importers make of them."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np

from handreplay.formats.recording_io import read_recording
from handreplay.recorder.cli import main as recorder_main
from handreplay.replay.cli import main as replay_main

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "recordings" / "samples"


def _make(out: Path) -> None:
    spec = importlib.util.spec_from_file_location("make_samples", SAMPLES / "make_samples.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(out)


def test_the_samples_are_what_the_script_writes(tmp_path: Path) -> None:
    _make(tmp_path)
    names = sorted(p.name for p in (SAMPLES / "openpose_json").glob("*.json"))
    assert len(names) == 60 and names == sorted(p.name for p in (tmp_path / "openpose_json").glob("*.json"))
    for name in names:
        assert (tmp_path / "openpose_json" / name).read_bytes() == (SAMPLES / "openpose_json" / name).read_bytes()
    # broken.mcap's bytes follow the MCAP writer; what matters is what survives the cut: the demo's first frames.
    from handreplay.formats.recording_io import recover_recording

    demo = read_recording(ROOT / "recordings" / "demo.mcap")
    for path in (SAMPLES / "broken.mcap", tmp_path / "broken.mcap"):
        kept = recover_recording(path).recording
        assert 100 < kept.n_frames < demo.n_frames
        assert np.array_equal(kept.keypoints, demo.keypoints[: kept.n_frames])
    video = cv2.VideoCapture(str(SAMPLES / "clip.mp4"))
    count = 0
    while True:
        ok, frame = video.read()
        if not ok:
            break
        assert frame.shape == (480, 640, 3)
        count += 1
    assert count == 60


def test_openpose_import_of_the_sample_gives_the_demos_keypoints(tmp_path: Path) -> None:
    out = tmp_path / "clip.mcap"
    assert recorder_main(["import", "openpose", str(SAMPLES / "openpose_json"), "--out", str(out)]) == 0
    clip, demo = read_recording(out), read_recording(ROOT / "recordings" / "demo.mcap")
    assert clip.n_frames == 60 and clip.joints is None
    seen = demo.keypoints[:60, :, 2] > 0
    assert np.array_equal(clip.keypoints[:, :, 2] > 0, seen)
    assert np.allclose(clip.keypoints[:60][seen], demo.keypoints[:60][seen], atol=1e-3)


def test_the_broken_sample_is_salvaged(tmp_path: Path) -> None:
    out = tmp_path / "salvaged.mcap"
    assert replay_main(["recover", str(SAMPLES / "broken.mcap"), str(out)]) == 3  # lossy: the rest is gone
    assert 0 < read_recording(out).n_frames < 806
