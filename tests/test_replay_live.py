"""`replay live`: the tracker on the stream gives `replay run`'s estimates for the recording it wrote, its
run file carries `replay run`'s lineage and every frame's latency, and the live view never holds it up."""

from __future__ import annotations

import importlib.util
import os
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from support import rrd_columns

from handreplay.common.errors import InputError
from handreplay.formats.recording_io import read_recording
from handreplay.formats.run_file import read_run
from handreplay.recorder.live import LiveOptions
from handreplay.replay import rerun_run
from handreplay.replay.cli import main as replay_main
from handreplay.replay.live import run_path_for, track_live
from handreplay.replay.live_source import RecordedDetector, code_image, coded_video, read_code
from handreplay.replay.live_view import LATENCY_ENTITY, ViewSpec
from handreplay.replay.pipeline import BUNDLED_DEMO, RunSpec, run
from handreplay.tracking.keypoint_fit import MIN_START_KEYPOINTS

assert BUNDLED_DEMO is not None
HAS_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None
CLIP = Path(__file__).resolve().parents[1] / "recordings" / "samples" / "clip.mp4"
DEMO_KEYPOINTS = read_recording(BUNDLED_DEMO).keypoints


class _Slowed(RecordedDetector):
    """The recorded detector taking ``seconds`` a frame (and, with ``interrupt_at``, sending this process
    SIGINT on that frame, as a user's Ctrl-C)."""

    def __init__(self, seconds: float, interrupt_at: int | None = None) -> None:
        super().__init__(DEMO_KEYPOINTS, 640, 480)
        self.seconds, self.interrupt_at = seconds, interrupt_at

    def __call__(self, rgb: np.ndarray) -> list:  # type: ignore[type-arg]
        time.sleep(self.seconds)
        if self.interrupt_at is not None and read_code(rgb) == self.interrupt_at:
            os.kill(os.getpid(), signal.SIGINT)
        return super().__call__(rgb)


def _replayed(recording: Path, folder: Path, **options: object) -> Path:
    out = folder / "replayed.run.mcap"
    run(RunSpec(recording=recording, out=out, rerun="none", **{"tracker": "lm", **options}))  # type: ignore[arg-type]
    return out


def _same_run(live: Path, replayed: Path) -> None:
    a, b = read_run(live), read_run(replayed)
    assert a.lineage["run_id"] == b.lineage["run_id"] and a.lineage["live"] is True and "live" not in b.lineage
    assert {k: v for k, v in a.lineage.items() if k != "live"} == b.lineage
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.poses, b.poses)  # to the bit: the same frames through the same tracker
    np.testing.assert_array_equal(a.joints, b.joints)
    if b.smoothed is not None:
        assert a.smoothed is not None
        np.testing.assert_array_equal(a.smoothed.poses, b.smoothed.poses)


def test_coded_frames_carry_their_index_through_mjpeg(tmp_path: Path) -> None:
    import cv2

    assert read_code(code_image(40_000, 640, 480)) == 40_000
    capture = cv2.VideoCapture(str(coded_video(tmp_path / "c.avi", 5, 640, 480, 30.0)))
    seen = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        seen.append(read_code(image))
    assert seen == [0, 1, 2, 3, 4]


def test_a_live_run_is_replay_runs_run_of_the_recording_it_wrote(tmp_path: Path) -> None:
    video = coded_video(tmp_path / "coded.avi", 60, 640, 480, 30.0)
    out = tmp_path / "live.mcap"
    result = track_live(str(video), out, RecordedDetector(DEMO_KEYPOINTS, 640, 480), LiveOptions(images=False),
                        RunSpec(tracker="lm", smooth="lag=3"), report=lambda line: None)
    assert result.recording.frames == 60 and result.recording.dropped == 0
    assert result.run_file == run_path_for(out, "lm") == tmp_path / "live-lm.run.mcap"
    _same_run(result.run_file, _replayed(out, tmp_path, smooth="lag=3"))
    # the latency of every tracked frame, in the run file: capture to estimate covers the detection
    live = read_run(result.run_file).summary["live"]
    assert live["frames_tracked"] == len(live["latency_ms"]) == len(read_run(result.run_file).frames)
    assert (live["captured_frames"], live["dropped_frames"]) == (60, 0)
    assert all(lat >= beyond >= 0 for lat, beyond in zip(live["latency_ms"], live["beyond_detection_ms"], strict=True))


def test_a_live_pf_run_draws_what_replay_run_draws(tmp_path: Path) -> None:
    # the tracker is built from the run's seed once the first frame comes: the compile's probe draws nothing of it
    video = coded_video(tmp_path / "coded.avi", 30, 640, 480, 30.0)
    out = tmp_path / "pf.mcap"
    result = track_live(str(video), out, RecordedDetector(DEMO_KEYPOINTS, 640, 480), LiveOptions(images=False),
                        RunSpec(tracker="pf", particles=200, seed=7), report=lambda line: None)
    _same_run(result.run_file, _replayed(out, tmp_path, tracker="pf", particles=200, seed=7))  # type: ignore[arg-type]


def test_frames_dropped_at_capture_are_in_neither_file(tmp_path: Path) -> None:
    # 30 fps against 60 ms of detection a frame: most frames drop; the tracker saw exactly the recording's
    video = coded_video(tmp_path / "coded.avi", 45, 640, 480, 30.0)
    out = tmp_path / "rt.mcap"
    result = track_live(str(video), out, _Slowed(0.06), LiveOptions(images=False, realtime=True, queue=1),
                        RunSpec(tracker="lm"), report=lambda line: None)
    assert result.recording.dropped > 10 and result.recording.frames + result.recording.dropped == 45
    _same_run(result.run_file, _replayed(out, tmp_path))  # type: ignore[arg-type]
    assert read_run(result.run_file).summary["live"]["dropped_frames"] == result.recording.dropped  # type: ignore[arg-type]


def test_ctrl_c_ends_with_a_complete_recording_and_run(tmp_path: Path) -> None:
    video = coded_video(tmp_path / "coded.avi", 200, 640, 480, 30.0)
    out = tmp_path / "cc.mcap"
    result = track_live(str(video), out, _Slowed(0.0, interrupt_at=20), LiveOptions(images=False),
                        RunSpec(tracker="lm"), report=lambda line: None)
    assert result.recording.stopped == "SIGINT" and 20 < result.recording.frames < 200
    _same_run(result.run_file, _replayed(out, tmp_path))  # type: ignore[arg-type]


def test_the_live_view_shows_frames_estimates_and_latency(tmp_path: Path) -> None:
    video = coded_video(tmp_path / "coded.avi", 20, 640, 480, 30.0)
    rrd = tmp_path / "live.rrd"
    result = track_live(str(video), tmp_path / "v.mcap", RecordedDetector(DEMO_KEYPOINTS, 640, 480), LiveOptions(),
                        RunSpec(tracker="lm"), ViewSpec("rrd", rrd=rrd), report=lambda line: None)
    cols = rrd_columns(rrd)
    shown = set(cols["/world/camera/estimate"]["frame"])
    assert shown == set(cols[f"/{LATENCY_ENTITY}"]["frame"]) == set(cols["/world/camera/image"]["frame"])
    assert len(shown) + result.view_dropped == len(read_run(result.run_file).frames)  # type: ignore[arg-type]


class _LateHand(RecordedDetector):
    """The recorded detector with no hand before frame 5."""

    def __call__(self, rgb: np.ndarray) -> list:  # type: ignore[type-arg]
        return [] if read_code(rgb) < 5 else super().__call__(rgb)


def test_frames_before_the_tracker_starts_are_shown_untracked(tmp_path: Path) -> None:
    video = coded_video(tmp_path / "coded.avi", 12, 640, 480, 30.0)
    rrd, out = tmp_path / "late.rrd", tmp_path / "late.mcap"
    result = track_live(str(video), out, _LateHand(DEMO_KEYPOINTS, 640, 480), LiveOptions(realtime=True),
                        RunSpec(tracker="lm"), ViewSpec("rrd", rrd=rrd), report=lambda line: None)
    cols, recording = rrd_columns(rrd), read_recording(out)
    # the recording's frames are the captured ones (a loaded machine may drop some): its first with a hand
    first = int(np.argmax((recording.keypoints[..., 2] > 0).sum(axis=1) >= MIN_START_KEYPOINTS))
    assert read_run(result.run_file).frames[0] == first == min(cols["/world/camera/estimate"]["frame"])  # type: ignore[arg-type]
    assert first == 0 or min(cols["/world/camera/image"]["frame"]) < first
    assert len(set(cols["/world/camera/image"]["frame"])) + result.view_dropped == recording.n_frames
    _same_run(result.run_file, _replayed(out, tmp_path))  # type: ignore[arg-type]


def test_without_a_tracker_the_view_shows_the_recording(tmp_path: Path) -> None:
    video = coded_video(tmp_path / "coded.avi", 12, 640, 480, 30.0)
    rrd = tmp_path / "plain.rrd"
    result = track_live(str(video), tmp_path / "p.mcap", RecordedDetector(DEMO_KEYPOINTS, 640, 480), LiveOptions(),
                        None, ViewSpec("rrd", rrd=rrd), report=lambda line: None)
    cols = rrd_columns(rrd)
    assert result.run_file is None and result.viewed
    shown = set(cols["/world/camera/keypoints"]["frame"])
    assert shown == set(cols["/world/camera/image"]["frame"]) and len(shown) + result.view_dropped == 12
    assert "/world/camera/estimate" not in cols


def test_a_viewer_that_answers_gets_the_stream(tmp_path: Path) -> None:
    import rerun as rr

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = rr.RecordingStream("test-viewer")  # a gRPC server as a viewer runs it
    url = server.serve_grpc(grpc_port=port)
    video = coded_video(tmp_path / "coded.avi", 10, 640, 480, 30.0)
    result = track_live(str(video), tmp_path / "c.mcap", RecordedDetector(DEMO_KEYPOINTS, 640, 480),
                        LiveOptions(images=False), RunSpec(tracker="lm"), ViewSpec("connect", connect=url),
                        report=lambda line: None)
    assert result.viewed and result.notes == [] and len(read_run(result.run_file).frames) == 10  # type: ignore[arg-type]
    server.disconnect()


def test_serve_web_serves_and_refuses_a_port_in_use(tmp_path: Path) -> None:
    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    video = coded_video(tmp_path / "coded.avi", 5, 640, 480, 30.0)
    detector = RecordedDetector(DEMO_KEYPOINTS, 640, 480)
    with socket.socket() as busy:
        busy.bind(("0.0.0.0", 0))
        with pytest.raises(InputError, match="in use.*--web-port"):
            track_live(str(video), tmp_path / "w.mcap", detector, LiveOptions(), None,
                       ViewSpec("serve-web", web_port=busy.getsockname()[1], grpc_port=ports[1]))
    assert not (tmp_path / "w.mcap").exists()
    result = track_live(str(video), tmp_path / "w.mcap", detector, LiveOptions(), None,
                        ViewSpec("serve-web", web_port=ports[0], grpc_port=ports[1]), report=lambda line: None)
    assert result.url == f"http://localhost:{ports[0]}/?url=rerun+http://127.0.0.1:{ports[1]}/proxy" and result.viewed


def test_a_slow_viewer_drops_view_frames_not_recorded_ones(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    add = rerun_run.RerunRunLogger.add

    def slow_add(self: rerun_run.RerunRunLogger, result: object) -> None:
        time.sleep(0.05)
        add(self, result)  # type: ignore[arg-type]

    monkeypatch.setattr(rerun_run.RerunRunLogger, "add", slow_add)
    video = coded_video(tmp_path / "coded.avi", 60, 640, 480, 30.0)
    result = track_live(str(video), tmp_path / "s.mcap", RecordedDetector(DEMO_KEYPOINTS, 640, 480),
                        LiveOptions(images=False), RunSpec(tracker="lm"), ViewSpec("rrd", rrd=tmp_path / "s.rrd"),
                        report=lambda line: None)
    assert result.view_dropped > 0 and result.recording.frames == 60 and result.recording.dropped == 0
    assert len(read_run(result.run_file).frames) == 60  # type: ignore[arg-type]


def test_no_viewer_answering_is_a_warning_not_a_failure(tmp_path: Path) -> None:
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    video = coded_video(tmp_path / "coded.avi", 10, 640, 480, 30.0)
    result = track_live(str(video), tmp_path / "n.mcap", RecordedDetector(DEMO_KEYPOINTS, 640, 480),
                        LiveOptions(images=False), None, ViewSpec("connect", connect=f"rerun+http://127.0.0.1:{port}/proxy"),
                        report=lambda line: None)
    assert result.recording.frames == 10 and any("without a live view" in note for note in result.notes)


def test_what_a_live_run_cannot_do_is_refused_before_recording(tmp_path: Path) -> None:
    video = coded_video(tmp_path / "coded.avi", 5, 640, 480, 30.0)
    detector = RecordedDetector(DEMO_KEYPOINTS, 640, 480)
    for spec, message in ((RunSpec(tracker="lm", smooth="interval"), "fixed lag"),
                          (RunSpec(tracker="lm", occlusion="drop=0.2"), "no --occlude"),
                          (RunSpec(tracker="lm-free", smooth="lag=2"), "--smooth needs"),
                          (RunSpec(tracker="lm", out=tmp_path / "x.txt"), "must end in .mcap")):
        with pytest.raises(InputError, match=message):
            track_live(str(video), tmp_path / "r.mcap", detector, LiveOptions(), spec)
    assert not (tmp_path / "r.mcap").exists()
    with pytest.raises(InputError, match="end in .rrd"):
        track_live(str(video), tmp_path / "r.mcap", detector, LiveOptions(), None, ViewSpec("rrd", rrd=tmp_path / "v"))


@pytest.mark.slow
@pytest.mark.skipif(not HAS_MEDIAPIPE, reason="needs the detect extra (MediaPipe)")
def test_cli_tracks_the_sample_clip_live(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, rrd = tmp_path / "clip.mcap", tmp_path / "clip.rrd"
    assert replay_main(["live", str(CLIP), "--out", str(out), "--realtime", "--model-complexity", "0", "--track",
                        "lm", "--smooth", "lag=2", "--rrd", str(rrd)]) == 0
    printed = capsys.readouterr().out
    assert "capture to estimate" in printed and rrd.exists()
    _same_run(run_path_for(out, "lm"), _replayed(out, tmp_path, smooth="lag=2"))


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert replay_main(["live", str(tmp_path / "missing.avi"), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "no such video file" in capsys.readouterr().err
    video = coded_video(tmp_path / "coded.avi", 5, 640, 480, 30.0)
    assert replay_main(["live", str(video), "--out", str(tmp_path / "o.mcap"), "--smooth", "lag=2"]) == 2
    assert "--smooth needs --track" in capsys.readouterr().err
