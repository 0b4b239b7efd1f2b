"""Recordings of N >= 1 cameras (schemas/TOPICS.md "Cameras"): the round trip, what one-camera code
reads, what Foxglove sees, the readers' refusals, and `recorder synth --cameras N`."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory
from support import make_recording

import handreplay.schemas as S
from handreplay.common.errors import InputError
from handreplay.formats.recording import View
from handreplay.formats.recording_io import RecordingReader, read_recording, recording_equal, write_recording
from handreplay.recorder.cli import main as recorder_main
from handreplay.tracking.camera import Camera
from handreplay.tracking.rig import RigCamera

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


def _three_cameras(T: int = 40) -> tuple:
    """make_recording's recording seen by two more cameras, each with its own clock (and camera 2 images)."""
    rec = make_recording(T)
    joints = np.array([0.0, 0.0, 0.5]) + 0.05 * rec.joints  # in front of every camera
    rec = dataclasses.replace(rec, joints=joints)
    views = []
    for c, (position, offset) in enumerate((([0.4, -0.1, 0.2], 250_000), ([-0.3, 0.05, 0.8], -1_000)), start=1):
        camera = RigCamera.looking_at(Camera(fx=700.0 + c, fy=701.0, cx=330.0, cy=250.0, width=800, height=600),
                                      np.array(position), np.array([0.0, 0.0, 0.5]))
        uv = camera.project(joints)
        keypoints = np.concatenate([uv, np.full(uv.shape[:-1] + (1,), 0.9)], axis=-1).astype(np.float32)
        keypoints[5, 3, 2] = 0.0  # hidden in this view only
        images = [bytes([c, i % 256]) for i in range(T)] if c == 2 else None
        views.append(View(camera, keypoints, rec.timestamps_ns + offset, images))
    return dataclasses.replace(rec, views=views), joints


def test_three_cameras_round_trip_byte_identically(tmp_path: Path) -> None:
    rec, _ = _three_cameras()
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_recording(a, rec)
    write_recording(b, rec)
    assert a.read_bytes() == b.read_bytes()
    back = read_recording(a)
    assert recording_equal(back, rec) and back.n_cameras == 3
    assert back.rig.cameras == rec.rig.cameras  # poses exactly as written
    np.testing.assert_array_equal(back.views[0].timestamps_ns, rec.timestamps_ns + 250_000)
    assert back.views[1].images == rec.views[1].images and back.views[0].images is None


def test_streaming_gives_every_cameras_observation(tmp_path: Path) -> None:
    rec, joints = _three_cameras()
    path = tmp_path / "r.mcap"
    write_recording(path, rec, chunk_size=4096)
    with RecordingReader(path) as reader:
        assert reader.n_cameras == 3 and reader.rig == rec.rig
        for frame in reader.frames():
            observations = frame.observations(reader.rig)
            expected = rec.observations(frame.index)
            assert len(observations) == 3
            for got, want in zip(observations, expected):
                assert got.camera == want.camera and got.timestamp_ns == want.timestamp_ns
                np.testing.assert_array_equal(got.keypoints, want.keypoints)
            for obs in observations[1:]:  # each view's keypoints are the rig-frame joints in its pixels
                seen = obs.confidences > 0
                np.testing.assert_allclose(obs.camera.project(joints[frame.index])[seen], obs.keypoints[seen, :2],
                                           atol=1e-3)
            assert frame.view_images is not None and frame.view_images[1] == rec.views[1].images[frame.index]


def test_view_keypoints_reads_every_cameras_keypoints_and_no_image(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    rec, _ = _three_cameras()
    path = tmp_path / "r.mcap"
    write_recording(path, rec, chunk_size=4096)
    import handreplay.formats.recording_reader as reader_module
    decode = reader_module._decode
    decoded: list[type] = []

    def counted(kind: type, *args: object) -> object:
        decoded.append(kind)
        return decode(kind, *args)

    monkeypatch.setattr(reader_module, "_decode", counted)
    with RecordingReader(path) as reader:
        got = reader.view_keypoints()
    assert [k.shape for k in got] == [(40, 21, 3), (40, 21, 3)]
    for k, view in zip(got, rec.views):
        np.testing.assert_array_equal(k, view.keypoints)
    assert decoded and reader_module.CompressedImage not in decoded  # camera 2's images were never decoded


def test_a_one_camera_reader_sees_camera_0(tmp_path: Path) -> None:
    rec, _ = _three_cameras()
    path = tmp_path / "r.mcap"
    write_recording(path, rec)
    back = read_recording(path)
    single = dataclasses.replace(rec, views=[])
    assert recording_equal(dataclasses.replace(back, views=[]), single)
    only = tmp_path / "one.mcap"
    write_recording(only, single)
    with RecordingReader(only) as reader:
        assert reader.n_cameras == 1 and len(reader.rig) == 1 and S.TOPIC_TF not in reader.topics
        assert next(reader.frames()).views == ()


def test_the_bundled_demo_as_written_before_reads_and_rewrites_to_its_bytes(tmp_path: Path) -> None:
    rec = read_recording(DEMO)
    assert rec.n_cameras == 1 and rec.views == [] and rec.rig.cameras[0].camera == rec.camera
    observations = rec.observations(10)
    assert len(observations) == 1 and observations[0].camera.is_origin
    np.testing.assert_array_equal(observations[0].keypoints, rec.keypoints[10])
    out = tmp_path / "demo.mcap"
    write_recording(out, rec)
    assert out.read_bytes() == DEMO.read_bytes()  # one-camera files are what they always were


def _decoded(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _, channel, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append(decoded)
    return out


def test_foxglove_sees_a_calibration_per_camera_and_the_rig_on_tf(tmp_path: Path) -> None:
    rec, _ = _three_cameras()
    path = tmp_path / "r.mcap"
    write_recording(path, rec)
    messages = _decoded(path)
    for c in range(3):
        topic = S.TOPIC_CALIBRATION if c == 0 else S.view_topics(c)["calibration"].topic
        (calibration,) = messages[topic]
        assert calibration.frame_id == S.camera_frame_id(c)
        assert calibration.K[0] == rec.rig.cameras[c].camera.fx
    transforms = {t.child_frame_id: t for t in messages[S.TOPIC_TF]}
    assert set(transforms) == {"camera1", "camera2"}
    for c in (1, 2):
        t = transforms[f"camera{c}"]
        camera = rec.rig.cameras[c]
        assert t.parent_frame_id == "camera"
        assert (t.translation.x, t.translation.y, t.translation.z) == camera.position
        assert (t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z) == camera.orientation
    assert messages[S.view_topics(2)["image"].topic][0].frame_id == "camera2"
    assert len(messages[S.view_topics(1)["annotations"].topic]) == rec.n_frames


def _rewrite(src: Path, dst: Path, *, drop: str | None = None, metadata: dict[str, str] | None = None,
             keep: int | None = None, edit: tuple[str, Callable[[bytes], bytes]] | None = None) -> None:
    """Copy an MCAP file record by record, leaving out a topic, the last messages of ``drop`` (``keep``)
    or changing the recording metadata: files that no writer of ours produces."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        records = list(reader.iter_metadata())
        messages = list(reader.iter_messages())
    with open(dst, "wb") as out:
        writer = Writer(out)
        writer.start()
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for cid, c in summary.channels.items() if c.topic != drop or keep is not None}
        for record in records:
            data = dict(record.metadata)
            if record.name == S.METADATA_RECORDING and metadata is not None:
                data.update(metadata)
            writer.add_metadata(record.name, data)
        counts: dict[str, int] = {}
        for _, channel, message in messages:
            if channel.id not in channel_ids:
                continue
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == drop and keep is not None and counts[channel.topic] > keep:
                continue
            data = edit[1](message.data) if edit is not None and channel.topic == edit[0] else message.data
            writer.add_message(channel_ids[channel.id], message.log_time, data, message.publish_time,
                               message.sequence)
        writer.finish()


@pytest.mark.parametrize(("change", "message"), [
    ({"drop": S.TOPIC_TF}, "no /tf with their poses"),
    ({"drop": "/camera2/keypoints"}, "required topic /camera2/keypoints"),
    ({"drop": "/camera1/calibration"}, "required topic /camera1/calibration"),
    ({"drop": "/camera1/keypoints", "keep": 30}, "topic /camera1/keypoints has 30 messages, expected 40"),
    ({"metadata": {"cameras": "0"}}, "cameras '0', expected an integer 1 .. 64"),
    ({"metadata": {"cameras": "many"}}, "cameras 'many'"),
])
def test_a_rig_missing_a_piece_is_refused_naming_it(tmp_path: Path, change: dict, message: str) -> None:
    rec, _ = _three_cameras()
    good, bad = tmp_path / "good.mcap", tmp_path / "bad.mcap"
    write_recording(good, rec)
    _rewrite(good, bad, **change)
    with pytest.raises(InputError, match=message) as error:
        read_recording(bad)
    assert str(bad) in str(error.value)


def _unnormalised(data: bytes) -> bytes:
    message = FrameTransform.FromString(data)
    message.rotation.w = 2.0
    return message.SerializeToString()


def _no_focal_length(data: bytes) -> bytes:
    message = CameraCalibration.FromString(data)
    message.K[0] = 0.0
    return message.SerializeToString()


def _nan_translation(data: bytes) -> bytes:
    message = FrameTransform.FromString(data)
    message.translation.x = float("nan")
    return message.SerializeToString()


@pytest.mark.parametrize(("edit", "message"), [
    ((S.TOPIC_TF, _unnormalised), r"topic /tf, camera 1: camera orientation .* is not a unit quaternion"),
    ((S.TOPIC_TF, _nan_translation), "topic /tf, camera 1: camera position must be 3 finite values"),
    (("/camera2/calibration", _no_focal_length), "topic /camera2/calibration: focal length fx = 0.0 px"),
])
def test_a_rig_of_values_no_writer_writes_is_refused(tmp_path: Path, edit: tuple, message: str) -> None:
    rec, _ = _three_cameras()
    good, bad = tmp_path / "good.mcap", tmp_path / "bad.mcap"
    write_recording(good, rec)
    _rewrite(good, bad, edit=edit)
    with pytest.raises(InputError, match=message):
        read_recording(bad)


def test_the_writer_refuses_a_view_of_another_length(tmp_path: Path) -> None:
    rec, _ = _three_cameras()
    view = rec.views[0]
    short = dataclasses.replace(view, keypoints=view.keypoints[:-1], timestamps_ns=view.timestamps_ns[:-1])
    with pytest.raises(InputError, match="view 1 keypoints has shape"):
        write_recording(tmp_path / "x.mcap", dataclasses.replace(rec, views=[short, rec.views[1]]))
    assert not (tmp_path / "x.mcap").exists()


def test_synth_cameras_n_writes_a_rig_around_the_hand(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    one, three = tmp_path / "one.mcap", tmp_path / "three.mcap"
    common = ["synth", "--actions", "tripod", "--free-frames", "5,8", "--seed", "4"]
    assert recorder_main([*common, "--out", str(one)]) == 0
    assert recorder_main([*common, "--cameras", "3", "--out", str(three)]) == 0
    a, b = read_recording(one), read_recording(three)
    assert b.n_cameras == 3 and b.info.generator["cameras"] == 3
    assert recording_equal(a, dataclasses.replace(b, views=[], info=dataclasses.replace(b.info, generator=a.info.generator)))
    assert b.joints is not None
    # The projection round trip through the file's rig: ground truth into every camera and back.
    np.testing.assert_allclose(b.rig.triangulate(b.rig.project(b.joints)), b.joints, atol=1e-9)
    # The observed keypoints of all three views triangulate to within a few millimetres of the joints.
    observed = np.stack([b.keypoints, *(v.keypoints for v in b.views)])
    error = np.linalg.norm(b.rig.triangulate(observed[..., :2], observed[..., 2]) - b.joints, axis=-1)
    assert np.median(error) < 0.005
    for view in b.views:  # every camera sees the hand, from elsewhere
        assert (view.keypoints[..., 2] > 0).mean() > 0.9
        assert np.linalg.norm(view.camera.position) > 0.2
    capsys.readouterr()
    assert recorder_main(["info", str(three), "--json"]) == 0
    cameras = json.loads(capsys.readouterr().out)["cameras"]
    assert [c["frame_id"] for c in cameras] == ["camera", "camera1", "camera2"]
    assert recorder_main(["info", str(three)]) == 0
    assert "cameras:      3, poses in the rig frame" in capsys.readouterr().out
    assert recorder_main(["synth", "--cameras", "0", "--out", str(tmp_path / "x.mcap")]) == 2


def test_a_truncated_rig_recovers_the_frames_every_camera_has(tmp_path: Path) -> None:
    from handreplay.formats.recording_io import recover_recording

    rec, _ = _three_cameras(T=120)
    path = tmp_path / "r.mcap"
    write_recording(path, rec, chunk_size=4096)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    recovered = recover_recording(cut).recording
    T = recovered.n_frames
    assert 0 < T < 120 and recovered.n_cameras == 3 and recovered.rig == rec.rig
    for got, want in zip(recovered.views, rec.views):
        assert len(got.timestamps_ns) == T
        np.testing.assert_array_equal(got.keypoints, want.keypoints[:T])
    assert recovered.views[1].images == rec.views[1].images[:T]
    np.testing.assert_array_equal(recovered.keypoints, rec.keypoints[:T])
    out = tmp_path / "recovered.mcap"  # what `replay recover` writes: every camera
    write_recording(out, recovered)
    assert recording_equal(read_recording(out), recovered)
