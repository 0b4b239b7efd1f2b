"""`recorder live`: frames logged as they come, a bounded queue that drops the oldest, a crash-safe stream."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from handreplay.formats.recording_io import read_recording
from handreplay.recorder.importers.video import Detection
from handreplay.recorder.live import Captured, FrameQueue, LiveOptions, partial_path, record_live
from handreplay.replay.cli import main as replay_main

ROOT = Path(__file__).resolve().parents[1]
HAS_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None


def _video(path: Path, frames: int, fps: float = 30.0, noise: bool = False) -> Path:
    """An MJPG clip whose frame i has brightness 10 i (noise: random pixels, so that JPEG frames are large)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (160, 120))
    rng = np.random.default_rng(0)
    for i in range(frames):
        image = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) if noise else np.full((120, 160, 3), min(10 * i, 250), np.uint8)
        writer.write(image)
    writer.release()
    return path


class _Slow:
    """A fake detector that takes ``seconds`` a frame and finds a hand on every lit frame."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def __call__(self, rgb: np.ndarray) -> list[Detection]:
        time.sleep(self.seconds)
        landmarks = np.full((21, 2), 0.5) + np.linspace(0, 0.2, 21)[:, None]
        return [Detection("Left", 0.9, landmarks)] if rgb.mean() > 5 else []


def test_the_queue_drops_its_oldest_frame_when_full() -> None:
    queue = FrameQueue(2)
    for i in range(5):
        queue.put(Captured(i, i, np.zeros((1, 1, 3), np.uint8)))
    assert queue.dropped == 3
    got = [queue.get(), queue.get()]
    assert [c.number for c in got if c is not None] == [3, 4] and queue.get(timeout=0.01) is None
    queue.close()
    assert queue.finished


def test_a_file_read_as_fast_as_detection_goes_drops_nothing(tmp_path: Path) -> None:
    clip = _video(tmp_path / "clip.avi", 20)
    out = tmp_path / "live.mcap"
    result = record_live(str(clip), out, _Slow(0.01), LiveOptions(queue=2), report=lambda line: None)
    assert (result.frames, result.dropped, result.captured, result.stopped) == (20, 0, 20, "end of source")
    recording = read_recording(out)
    assert recording.n_frames == 20 and not partial_path(out).exists()
    np.testing.assert_array_equal(recording.timestamps_ns, np.round(np.arange(20) * 1e9 / 30).astype(np.int64))
    assert recording.info.source == "live" and recording.info.extra["dropped_frames"] == "0"
    assert result.frames_with_hand == 19  # frame 0 is black
    np.testing.assert_allclose(recording.keypoints[1, 0, :2], (80.0, 60.0))  # 0.5 of 160 x 120
    assert len(recording.images or []) == 20
    # each frame's latency from capture to its write covers its detection at least
    assert len(result.latency_ms) == 20 and min(lat - d for lat, d in zip(result.latency_ms, result.detect_ms)) >= 0


def test_realtime_drops_what_a_slow_detector_misses(tmp_path: Path) -> None:
    # 30 fps against 100 ms of detection a frame: most frames are dropped, each counted, none out of order
    clip = _video(tmp_path / "clip.avi", 30)
    out = tmp_path / "rt.mcap"
    lines: list[str] = []
    result = record_live(str(clip), out, _Slow(0.1), LiveOptions(queue=1, realtime=True, images=False),
                         report=lines.append)
    recording = read_recording(out)
    assert result.dropped > 10 and result.frames + result.dropped == result.captured == 30
    assert recording.info.extra["dropped_frames"] == str(result.dropped) and lines and "dropped" in lines[0]
    assert np.all(np.diff(recording.timestamps_ns) > 0) and recording.images is None
    # the timestamps are the kept frames' places in the file: multiples of 1/30 s
    frames = recording.timestamps_ns * 30 / 1e9
    np.testing.assert_allclose(frames, np.round(frames), atol=1e-6)


def test_bad_sources_are_one_line_errors(tmp_path: Path) -> None:
    from handreplay.common.errors import InputError

    with pytest.raises(InputError, match="no such video file"):
        record_live(str(tmp_path / "missing.avi"), tmp_path / "x.mcap", _Slow(0), LiveOptions())
    (tmp_path / "junk.avi").write_bytes(b"not a video")
    with pytest.raises(InputError, match="cannot open|no frame came"):
        record_live(str(tmp_path / "junk.avi"), tmp_path / "y.mcap", _Slow(0), LiveOptions())
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "y.mcap").exists()


def _start(clip: Path, out: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "handreplay.recorder.cli", "live", str(clip), "--out", str(out),
                             "--realtime", "--model-complexity", "0"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)


def _wait_for_chunks(child: subprocess.Popen[bytes], partial: Path, size: int) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and child.poll() is None:
        if partial.exists() and partial.stat().st_size > size:
            return
        time.sleep(0.02)
    raise AssertionError(child.stderr.read().decode() if child.stderr else "the recorder ended early")


@pytest.mark.slow
@pytest.mark.skipif(not HAS_MEDIAPIPE, reason="needs the detect extra (MediaPipe)")
def test_a_killed_live_recorder_leaves_a_stream_recover_restores(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    clip = _video(tmp_path / "noise.avi", 600, noise=True)  # 20 s at 30 fps; JPEG frames of ~15 kB
    out = tmp_path / "live.mcap"
    partial = partial_path(out)
    child = _start(clip, out)
    try:
        _wait_for_chunks(child, partial, 200_000)  # a few complete chunks, mid-recording
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait(timeout=30)
    assert not out.exists()
    restored = tmp_path / "restored.mcap"
    assert replay_main(["recover", str(partial), str(restored)]) == 3  # salvaged from a damaged file
    recording = read_recording(restored)
    assert recording.n_frames > 3 and recording.images is not None and len(recording.images) == recording.n_frames
    image = cv2.imdecode(np.frombuffer(recording.images[-1], np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (120, 160, 3)
    assert np.all(np.diff(recording.timestamps_ns) > 0)


@pytest.mark.slow
@pytest.mark.skipif(not HAS_MEDIAPIPE, reason="needs the detect extra (MediaPipe)")
def test_ctrl_c_stops_with_a_complete_recording(tmp_path: Path) -> None:
    clip = _video(tmp_path / "noise.avi", 600, noise=True)
    out = tmp_path / "live.mcap"
    child = _start(clip, out)
    try:
        _wait_for_chunks(child, partial_path(out), 100_000)
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=60)
    finally:
        child.kill()
    assert child.returncode == 0, err.decode()
    recording = read_recording(out)  # complete: its summary, its true frame count
    assert 0 < recording.n_frames < 600 and not partial_path(out).exists()


def test_cli_a_missing_file_is_one_line_before_mediapipe_loads(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from support import one_line_error

    from handreplay.recorder.cli import main as recorder_main

    assert recorder_main(["live", str(tmp_path / "none.avi"), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "none.avi: no such video file" in one_line_error(capsys)
