"""`replay view`: what lands in the .rrd is what the recording holds, frame by frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support import rrd_columns, write_unvalidated

from handreplay.formats.recording import Execution, Recording, SequenceInfo
from handreplay.formats.recording_io import RecordingReader, write_recording
from handreplay.replay.cli import main as replay_main
from handreplay.replay.rerun_recording import SKELETON, write_rrd
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    default_shape,
    forward_kinematics,
    neutral_pose,
    project_keypoints,
)

T = 40


@pytest.fixture()
def recording_path(tmp_path: Path) -> tuple[Path, Recording]:
    poses = np.repeat(neutral_pose()[None], T, axis=0)
    poses[:, 0] = np.linspace(-0.05, 0.05, T)
    camera = Camera()
    uv = project_keypoints(poses, camera)
    keypoints = np.concatenate([uv, np.full((T, 21, 1), 0.9)], axis=-1).astype(np.float32)
    keypoints[5, 3, 2] = 0.0  # one missing keypoint
    phase = np.full(T, np.nan)
    phase[15:] = np.linspace(0, 1, T - 15)
    rec = Recording(
        keypoints=keypoints,
        timestamps_ns=np.arange(T, dtype=np.int64) * 33_333_333,
        camera=camera,
        shape=default_shape(),
        poses=poses,
        joints=forward_kinematics(poses),
        labels=["free"] * 15 + ["pinch"] * (T - 15),
        phase=phase,
        info=SequenceInfo(actions=["pinch"], executions=[Execution("pinch", 15, 27, T - 1)]),
    )
    path = tmp_path / "seq.mcap"
    write_recording(path, rec)
    return path, rec


def test_rrd_holds_the_recording(tmp_path: Path, recording_path: tuple[Path, Recording]) -> None:
    path, rec = recording_path
    out = tmp_path / "seq.rrd"
    with RecordingReader(path) as reader:
        assert write_rrd(out, "test", reader.camera, reader.frames()) == T
    cols = rrd_columns(out)

    kp = cols["/world/camera/keypoints"]
    assert kp["frame"] == list(range(T))
    assert len(kp["Points2D:positions"][5]) == 20  # the missing keypoint is left out
    assert kp["Points2D:keypoint_ids"][5] == [i for i in range(21) if i != 3]
    np.testing.assert_allclose(np.array(kp["Points2D:positions"][0]), rec.keypoints[0, :, :2], rtol=0, atol=1e-4)

    joints = cols["/world/ground_truth/joints"]
    np.testing.assert_allclose(np.array(joints["Points3D:positions"][T - 1]), rec.joints[T - 1], atol=1e-6)

    phase = cols["/status/phase"]
    assert phase["frame"] == list(range(15, T))
    np.testing.assert_allclose(np.concatenate(phase["Scalars:scalars"]), rec.phase[15:])

    labels = cols["/status/label"]
    assert labels["frame"] == [0, 15]
    assert [t[0] for t in labels["TextLog:text"]] == ["frame 0: free", "frame 15: pinch"]

    context = cols["/world (static)"]["AnnotationContext:context"][0][0][0]
    connections = {(c["keypoint0"], c["keypoint1"]) for c in context["class_description"]["keypoint_connections"]}
    assert connections == set(SKELETON)


def test_same_input_same_content(tmp_path: Path, recording_path: tuple[Path, Recording]) -> None:
    path, _ = recording_path
    results = []
    for name in ("a.rrd", "b.rrd"):
        assert replay_main(["view", str(path), "--out", str(tmp_path / name)]) == 0
        results.append(rrd_columns(tmp_path / name))
    assert results[0] == results[1]


def test_view_refuses_to_overwrite(tmp_path: Path, recording_path: tuple[Path, Recording],
                                   capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = recording_path
    out = tmp_path / "seq.rrd"
    out.write_bytes(b"keep me")
    assert replay_main(["view", str(path), "--out", str(out)]) == 2
    assert out.read_bytes() == b"keep me"
    assert "exists" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq.mcap", "seq.rrd"]


def test_view_refuses_to_replace_its_input(tmp_path: Path, recording_path: tuple[Path, Recording],
                                           capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    path, _ = recording_path
    before = path.read_bytes()
    monkeypatch.chdir(tmp_path)
    link = tmp_path / "link.mcap"
    link.symlink_to(path)
    for out in (str(path), "seq.mcap", "./sub/../seq.mcap", str(link)):
        (tmp_path / "sub").mkdir(exist_ok=True)
        assert replay_main(["view", str(path), "--out", out, "--force"]) == 2, out
        err = capsys.readouterr().err
        assert "output is the input" in err and len(err.strip().splitlines()) == 1
    assert path.read_bytes() == before


def test_view_refuses_bad_keypoints(tmp_path: Path, recording_path: tuple[Path, Recording],
                                    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    _, rec = recording_path
    rec.keypoints[7, 2] = [np.nan, np.nan, 1.7]
    bad = tmp_path / "bad.mcap"
    write_unvalidated(bad, rec, monkeypatch)
    assert replay_main(["view", str(bad), "--out", str(tmp_path / "bad.rrd")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: topic /hand/keypoints, frame 7: keypoint 2 has confidence 1.7" in err
    assert not (tmp_path / "bad.rrd").exists()


def test_images_land_on_their_frames(tmp_path: Path, recording_path: tuple[Path, Recording]) -> None:
    import dataclasses

    import cv2

    _, rec = recording_path
    images = []
    for i in range(T):
        ok, jpeg = cv2.imencode(".jpg", np.full((8, 8, 3), i * 5, dtype=np.uint8))
        assert ok
        images.append(jpeg.tobytes())
    path = tmp_path / "with_images.mcap"
    write_recording(path, dataclasses.replace(rec, images=images))
    out = tmp_path / "with_images.rrd"
    assert replay_main(["view", str(path), "--out", str(out)]) == 0  # the CLI passes the image format on
    cols = rrd_columns(out)
    image = cols["/world/camera/image"]
    assert image["frame"] == list(range(T))
    blobs = image["EncodedImage:blob"]
    assert [bytes(b[0]) for b in blobs] == images
    assert cols["/status/label"]["frame"] == [0, 15]  # labels still logged only where they change


def test_view_writes_into_the_current_folder_and_defaults_to_the_bundled_demo(
        tmp_path: Path, recording_path: tuple[Path, Recording], monkeypatch: pytest.MonkeyPatch) -> None:
    path, _ = recording_path
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    # Like `replay run`: the output lands where the user is, not beside the input (a data folder, site-packages)
    assert replay_main(["view", str(path)]) == 0
    assert sorted(p.name for p in here.iterdir()) == ["seq.rrd"] and not path.with_suffix(".rrd").exists()
    assert len(rrd_columns(here / "seq.rrd")["/world/camera/keypoints"]["frame"]) == T
    # No recording: the demo the package installs, as `replay run` replays it
    from handreplay.formats.bundled import demo_recording

    assert replay_main(["view"]) == 0
    with RecordingReader(demo_recording()) as reader:
        frames = reader.n_frames
    assert len(rrd_columns(here / "demo.rrd")["/world/camera/keypoints"]["frame"]) == frames


class _StuckStream:
    """A stream whose ``set_sinks`` never returns until told to: Rerun's file sink on a disk that filled."""

    def __init__(self) -> None:
        import threading

        self.release = threading.Event()

    def set_sinks(self, *sinks: object, default_blueprint: object = None) -> None:
        self.release.wait(30)


def test_a_file_sink_stuck_on_a_full_disk_is_abandoned_with_enospc(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import errno
    import time

    from handreplay.replay import rerun_recording

    abandoned: list[object] = []
    monkeypatch.setattr(rerun_recording, "abandon", abandoned.append)
    monkeypatch.setattr(rerun_recording, "SINK_FULL_GRACE_S", 0.2)
    stream = _StuckStream()
    monkeypatch.setattr(rerun_recording, "disk_full", lambda folder: True)
    start = time.monotonic()
    with pytest.raises(OSError) as raised:
        rerun_recording.attach_file_sink(stream, tmp_path / "x.rrd", None)  # type: ignore[arg-type]
    stream.release.set()
    assert raised.value.errno == errno.ENOSPC and str(tmp_path / "x.rrd") in str(raised.value)
    assert abandoned == [stream] and time.monotonic() - start < 5


def test_a_slow_file_sink_on_a_disk_with_room_is_waited_for(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import threading

    from handreplay.replay import rerun_recording

    monkeypatch.setattr(rerun_recording, "disk_full", lambda folder: False)
    stream = _StuckStream()
    threading.Timer(1.0, stream.release.set).start()  # slower than several of the watcher's polls
    rerun_recording.attach_file_sink(stream, tmp_path / "x.rrd", None)  # type: ignore[arg-type]
    assert stream.release.is_set()
