"""Round trips, determinism, streaming and every error case of ``formats.recording_io``."""

from __future__ import annotations

import dataclasses
import os
import re
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from mcap.reader import SeekingReader
from mcap.writer import IndexType
from support import make_recording, rewrite_mcap, write_unvalidated

import handreplay.schemas as S
from handreplay.common.errors import InputError
from handreplay.formats import recording_io as mcap_io
from handreplay.formats import recording_writer as mcap_writer
from handreplay.formats.recording import Execution, Recording, SequenceInfo
from handreplay.formats.recording_io import (
    RecordingReader,
    read_recording,
    recording_equal,
    recover_recording,
    write_recording,
)


@pytest.fixture(scope="module")
def full() -> Recording:
    return make_recording()


@pytest.fixture(scope="module")
def full_file(tmp_path_factory: pytest.TempPathFactory, full: Recording) -> Path:
    path = tmp_path_factory.mktemp("rec") / "full.mcap"
    write_recording(path, full, chunk_size=4096)  # several chunks
    return path


# --------------------------------------------------------------------------- round trips


def test_round_trip_every_field(full: Recording, full_file: Path) -> None:
    back = read_recording(full_file)
    assert recording_equal(full, back)
    assert back.keypoints.dtype == np.float32 and back.poses.dtype == np.float64
    assert np.isnan(back.phase[: full.n_frames // 2]).all()
    assert back.info == full.info and back.camera == full.camera and back.shape == full.shape
    assert back.image_format == "png" and back.images == full.images


def test_round_trip_required_fields_only(tmp_path: Path) -> None:
    rec = make_recording(full=False)
    write_recording(tmp_path / "min.mcap", rec)
    back = read_recording(tmp_path / "min.mcap")
    assert recording_equal(rec, back)
    for name in ("poses", "joints", "labels", "phase", "fit_residual", "images"):
        assert getattr(back, name) is None, name
    assert back.info == SequenceInfo()
    with RecordingReader(tmp_path / "min.mcap") as reader:
        assert set(reader.topics) == {S.TOPIC_CALIBRATION, S.TOPIC_SHAPE, S.TOPIC_KEYPOINTS, S.TOPIC_ANNOTATIONS}


@pytest.mark.parametrize(
    "changes",
    [
        {"labels": ["free"] * 40},  # labels without phase
        {"phase": np.linspace(0, 1, 40)},  # phase without labels
        {"fit_residual": np.full(40, 0.002)},  # residual without poses
        {"poses": np.zeros((40, 27), np.float32), "joints": np.ones((40, 21, 3), np.float32)},  # float32 kept
        {"keypoints": np.ones((40, 21, 3), np.float64) * 0.5},  # float64 keypoints kept
    ],
)
def test_round_trip_partial_fields_keep_dtype_and_none(tmp_path: Path, changes: dict) -> None:
    rec = dataclasses.replace(make_recording(full=False), **changes)
    write_recording(tmp_path / "p.mcap", rec)
    back = read_recording(tmp_path / "p.mcap")
    assert recording_equal(rec, back)
    for name, value in changes.items():
        assert getattr(back, name) is not None and np.asarray(getattr(back, name)).dtype == np.asarray(value).dtype


def test_recording_equal_detects_differences(full: Recording) -> None:
    other = dataclasses.replace(full, poses=full.poses.copy())
    assert recording_equal(full, other)
    other.poses[5, 3] += 1e-12
    assert not recording_equal(full, other)
    assert not recording_equal(full, dataclasses.replace(full, poses=full.poses.astype(np.float32)))
    assert not recording_equal(full, dataclasses.replace(full, phase=None))


# --------------------------------------------------------------------------- determinism


def test_identical_input_gives_identical_bytes(tmp_path: Path) -> None:
    write_recording(tmp_path / "a.mcap", make_recording(seed=5))
    write_recording(tmp_path / "b.mcap", make_recording(seed=5))
    write_recording(tmp_path / "c.mcap", make_recording(seed=6))
    a, b, c = ((tmp_path / f"{n}.mcap").read_bytes() for n in "abc")
    assert a == b
    assert a != c


def test_file_layout(full_file: Path) -> None:
    with open(full_file, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        header = reader.get_header()
        assert header.library == mcap_io.LIBRARY
        summary = reader.get_summary()
    assert summary is not None
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert len(summary.chunk_indexes) > 1
    with RecordingReader(full_file) as reader:
        assert list(reader.metadata) == [
            S.METADATA_RECORDING,
            S.METADATA_SEQUENCE,
            S.METADATA_GENERATOR,
            S.METADATA_EXTRA,
        ]
        assert reader.metadata[S.METADATA_RECORDING]["schema_version"] == str(S.SCHEMA_VERSION)
        assert {t: i.schema for t, i in reader.topics.items()} == {
            t: spec.schema for t, spec in S.RECORDING_TOPICS.items() if t != S.TOPIC_TF  # /tf: rigs only
        }


def test_annotations_are_optional_and_ignored_on_read(tmp_path: Path, full: Recording) -> None:
    write_recording(tmp_path / "n.mcap", full, annotations=False)
    with RecordingReader(tmp_path / "n.mcap") as reader:
        assert S.TOPIC_ANNOTATIONS not in reader.topics
    assert recording_equal(full, read_recording(tmp_path / "n.mcap"))


def test_annotations_hold_visible_keypoints_and_bones(full: Recording, full_file: Path) -> None:
    _, message = next(iter(_messages(full_file, S.TOPIC_ANNOTATIONS, frame=3)))
    points, bones = message.points
    visible = full.keypoints[3, :, 2] > 0
    got = np.array([[p.x, p.y] for p in points.points])
    np.testing.assert_array_equal(got, full.keypoints[3, visible, :2].astype(np.float64) + 0.5)
    n_bones = sum(visible[a] and visible[b] for a, b in S.SKELETON_EDGES)
    assert len(bones.points) == 2 * n_bones == 2 * 18  # keypoint 5 of frame 3 is missing: 2 of 20 bones gone


def _reference_annotations(keypoints: np.ndarray, ts: int) -> ImageAnnotations:
    """The annotations built with protobuf, field by field: the oracle for the fast encoder."""
    stamp = mcap_writer.timestamp(ts)
    visible = keypoints[:, 2] > 0
    # Foxglove puts the origin at the top-left corner of the top-left pixel, OpenCV at its centre.
    uv = keypoints[:, :2].astype(np.float64) + 0.5
    message = ImageAnnotations()
    points = message.points.add(
        timestamp=stamp, type=PointsAnnotation.POINTS, outline_color=mcap_writer._KEYPOINT_COLOR, thickness=6.0
    )
    for u, v in uv[visible]:
        points.points.add(x=u, y=v)
    bones = message.points.add(
        timestamp=stamp, type=PointsAnnotation.LINE_LIST, outline_color=mcap_writer._BONE_COLOR, thickness=2.0
    )
    for a, b in S.SKELETON_EDGES:
        if visible[a] and visible[b]:
            bones.points.add(x=uv[a, 0], y=uv[a, 1])
            bones.points.add(x=uv[b, 0], y=uv[b, 1])
    return message


def test_fast_annotation_encoding_equals_protobuf() -> None:
    rng = np.random.default_rng(3)
    for t in range(50):
        keypoints = rng.uniform(-10, 650, (21, 3)).astype(np.float32)
        keypoints[:, 2] = (rng.uniform(size=21) > t / 50) * rng.uniform(0.1, 1, 21)
        ts = 1_700_000_000_123_456_789 + t
        assert mcap_writer._annotations_bytes(keypoints, ts) == _reference_annotations(keypoints, ts).SerializeToString()


def _messages(path: Path, topic: str, frame: int):
    with RecordingReader(path) as reader:
        for i, item in enumerate(reader.messages(topic)):
            if i == frame:
                yield item
                return


# --------------------------------------------------------------------------- streaming


def test_streaming_frames_equal_read_recording(full: Recording, full_file: Path) -> None:
    with RecordingReader(full_file) as reader:
        assert reader.n_frames == full.n_frames
        assert reader.camera == full.camera and reader.shape == full.shape and reader.info == full.info
        frames = list(reader.frames())
    assert [f.index for f in frames] == list(range(full.n_frames))
    for i, frame in enumerate(frames):
        assert frame.timestamp_ns == full.timestamps_ns[i]
        np.testing.assert_array_equal(frame.keypoints, full.keypoints[i])
        np.testing.assert_array_equal(frame.pose, full.poses[i])
        np.testing.assert_array_equal(frame.joints, full.joints[i])
        assert frame.label == full.labels[i]
        assert frame.phase == full.phase[i] or (np.isnan(frame.phase) and np.isnan(full.phase[i]))
        assert frame.fit_residual == full.fit_residual[i]
        assert frame.image == full.images[i]
        assert frame.keypoints.flags.writeable


def test_streaming_memory_does_not_grow_with_length(tmp_path: Path) -> None:
    T = 2000
    rng = np.random.default_rng(1)
    rec = dataclasses.replace(
        make_recording(T, full=False), poses=rng.normal(size=(T, 27)), joints=rng.normal(size=(T, 21, 3))
    )
    path = tmp_path / "long.mcap"
    write_recording(path, rec, annotations=False, chunk_size=32 * 1024)
    tracemalloc.start()
    try:
        with RecordingReader(path) as reader:
            n = sum(1 for _ in reader.frames())
        _, streaming_peak = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        read_recording(path)
        _, all_peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert n == T
    data_bytes = rec.keypoints.nbytes + rec.poses.nbytes + rec.joints.nbytes
    assert all_peak > data_bytes  # read_recording does hold everything ...
    assert streaming_peak < data_bytes / 4  # ... streaming about one 32 KiB chunk


# --------------------------------------------------------------------------- write errors


def test_existing_output_is_refused_and_kept(tmp_path: Path, full: Recording) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(InputError, match="exists") as info:
        write_recording(path, full)
    assert str(path) in str(info.value)
    assert path.read_bytes() == b"precious"
    write_recording(path, full, overwrite=True)
    assert recording_equal(full, read_recording(path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"keypoints": np.zeros((40, 20, 3), np.float32)}, "keypoints has shape"),
        ({"poses": np.full((40, 27), np.nan)}, "poses contains NaN"),
        ({"joints": np.zeros((40, 21, 2))}, "joints has shape"),
        ({"timestamps_ns": np.zeros(40, np.int64)}, "strictly increasing"),
        ({"timestamps_ns": np.arange(40, dtype=np.int64) - 5}, ">= 0"),
        ({"timestamps_ns": np.arange(40, dtype=np.float64)}, "integers"),
        ({"labels": ["free"] * 39}, "labels has 39"),
        ({"labels": [1] * 40}, "strings"),
        ({"keypoints": np.zeros((0, 21, 3), np.float32), "timestamps_ns": np.zeros(0, np.int64)}, "no frames"),
        ({"info": SequenceInfo(generator={"f": object()})}, "JSON"),
        ({"info": SequenceInfo(executions=[Execution("pinch", 5, 3, 8)])}, "execution"),
        ({"joints": np.zeros((40, 21, 3), np.float16)}, "float32 or float64"),
    ],
)
def test_invalid_recording_is_refused(tmp_path: Path, changes: dict, message: str) -> None:
    rec = dataclasses.replace(make_recording(full=False), **changes)
    path = tmp_path / "bad.mcap"
    with pytest.raises(InputError, match=message) as info:
        write_recording(path, rec)
    assert str(info.value).startswith(f"{path}: invalid recording")
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_no_partial_file(tmp_path: Path, full: Recording, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "y.mcap"
    path.write_bytes(b"old")

    def explode(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(mcap_writer, "_annotations_bytes", explode)
    with pytest.raises(RuntimeError):
        write_recording(path, full, overwrite=True)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["y.mcap"]


def test_missing_output_directory(tmp_path: Path, full: Recording) -> None:
    with pytest.raises(InputError, match="does not exist"):
        write_recording(tmp_path / "no" / "such.mcap", full)


# --------------------------------------------------------------------------- read errors


def _expect_error(path: Path, message: str) -> InputError:
    with pytest.raises(InputError, match=message) as info:
        read_recording(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and "\n" not in text
    return info.value


def test_missing_file_and_directory(tmp_path: Path) -> None:
    _expect_error(tmp_path / "nope.mcap", "no such file")
    _expect_error(tmp_path, "is a directory")


@pytest.mark.parametrize("content", [b"", b"hello world, not mcap", b"\x89PNG\r\n\x1a\n" + bytes(100)])
def test_not_an_mcap_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "not.mcap"
    path.write_bytes(content)
    _expect_error(path, "not an MCAP file")


def test_truncated_file(tmp_path: Path, full_file: Path) -> None:
    data = full_file.read_bytes()
    path = tmp_path / "cut.mcap"
    for n in (9, 200, len(data) // 3, len(data) // 2, len(data) - 1):
        path.write_bytes(data[:n])
        _expect_error(path, "truncated")


def test_flipped_bytes_are_detected(tmp_path: Path, full_file: Path, full: Recording) -> None:
    data = full_file.read_bytes()
    path = tmp_path / "flip.mcap"
    rng = np.random.default_rng(0)
    positions = [*rng.choice(len(data), 60, replace=False), len(data) - 20]  # data, summary and footer
    for pos in positions:
        damaged = bytearray(data)
        damaged[pos] ^= 1 << int(rng.integers(8))
        path.write_bytes(bytes(damaged))
        with pytest.raises(InputError) as info:
            read_recording(path)
        assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_recover_complete_frames_of_truncated_file(tmp_path: Path, full: Recording, full_file: Path) -> None:
    data = full_file.read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: len(data) // 2])
    recovered = recover_recording(path)
    T = recovered.recording.n_frames
    assert 0 < T < full.n_frames and recovered.expected_frames == full.n_frames
    assert recovered.stopped is not None
    prefix = dataclasses.replace(
        full,
        **{name: getattr(full, name)[:T] for name in ("keypoints", "timestamps_ns", "poses", "joints", "labels", "phase", "fit_residual", "images")},
        info=dataclasses.replace(full.info, executions=[ex for ex in full.info.executions if ex.end < T]),
    )
    assert recording_equal(prefix, recovered.recording)
    assert recovered.dropped_executions == len(full.info.executions) - len(prefix.info.executions)
    assert recording_equal(full, recover_recording(full_file).recording)


@pytest.mark.parametrize("topic", [S.TOPIC_KEYPOINTS, S.TOPIC_CALIBRATION, S.TOPIC_SHAPE])
def test_missing_required_topic(tmp_path: Path, full_file: Path, topic: str) -> None:
    path = tmp_path / "missing.mcap"
    rewrite_mcap(full_file, path, drop=(topic,))
    _expect_error(path, f"required topic {topic} .* is missing")


def test_missing_optional_topic_is_fine(tmp_path: Path, full: Recording, full_file: Path) -> None:
    path = tmp_path / "nopose.mcap"
    rewrite_mcap(full_file, path, drop=(S.TOPIC_POSE, S.TOPIC_ANNOTATIONS))
    back = read_recording(path)
    assert back.poses is None and back.fit_residual is None
    assert recording_equal(dataclasses.replace(full, poses=None, fit_residual=None), back)


@pytest.mark.parametrize(
    "topic, schema", [(S.TOPIC_KEYPOINTS, "foxglove.PointCloud"), (S.TOPIC_JOINTS, "handreplay.v1.Keypoints2D")]
)
def test_wrong_schema_on_a_topic(tmp_path: Path, full_file: Path, topic: str, schema: str) -> None:
    path = tmp_path / "wrong.mcap"
    rewrite_mcap(full_file, path, schema_of={topic: schema})
    _expect_error(path, f"topic {topic} has schema '{schema}'")


def test_missing_messages_on_a_topic(tmp_path: Path, full_file: Path) -> None:
    path = tmp_path / "gap.mcap"
    rewrite_mcap(full_file, path, drop_messages=1)
    _expect_error(path, f"topic {S.TOPIC_POSE} has 39 messages, expected 40")


def test_newer_schema_version_and_missing_metadata(tmp_path: Path, full_file: Path) -> None:
    path = tmp_path / "v2.mcap"
    rewrite_mcap(full_file, path, metadata={S.METADATA_RECORDING: {"schema_version": "2", "n_frames": "40"}})
    _expect_error(path, "schema version 2")
    rewrite_mcap(full_file, path, metadata={S.METADATA_RECORDING: {"n_frames": "40"}})
    _expect_error(path, "lacks schema_version")


def test_the_wrist_key_round_trips_and_an_unknown_value_is_refused(tmp_path: Path, full: Recording) -> None:
    path = tmp_path / "wrist.mcap"
    for wrist in ("estimated", "measured"):
        write_recording(path, dataclasses.replace(full, info=dataclasses.replace(full.info, wrist=wrist)),
                        overwrite=True)
        assert read_recording(path).info.wrist == wrist
    sequence = {"subject": "s", "source": "x", "fps": "30.0", "actions": "[]", "executions": "[]", "wrist": "guessed"}
    bad = tmp_path / "bad.mcap"
    rewrite_mcap(path, bad, metadata={S.METADATA_SEQUENCE: sequence})
    _expect_error(bad, "wrist 'guessed' is not one of measured, estimated")


def test_file_without_crcs_still_reads(tmp_path: Path, full: Recording, full_file: Path) -> None:
    path = tmp_path / "plain.mcap"
    rewrite_mcap(full_file, path)  # the rewriting Writer writes no data-section CRC
    assert recording_equal(full, read_recording(path))
    assert os.path.getsize(path) > 0


@pytest.mark.parametrize("chunk_size", [1 << 20, 2048])
def test_messages_out_of_time_order_still_read(tmp_path: Path, full: Recording, full_file: Path, chunk_size: int) -> None:
    path = tmp_path / "shuffled.mcap"
    rewrite_mcap(full_file, path, by_topic=True, chunk_size=chunk_size)  # one unsorted chunk, or overlapping chunks
    assert recording_equal(full, read_recording(path))
    with RecordingReader(path) as reader:
        times = [t for t, _ in reader.messages(S.TOPIC_LABEL)]
    assert times == sorted(times) and len(times) == full.n_frames


# --------------------------------------------------------------------------- review fixes


@pytest.mark.parametrize(
    "frame, keypoint, value, message",
    [
        (6, 2, [np.nan, np.nan, 1.0], "frame 6: visible keypoint 2 has non-finite position"),
        (7, 4, [10.0, np.inf, 0.5], "frame 7: visible keypoint 4 has non-finite position"),
        (8, 0, [10.0, 20.0, 1.7], "frame 8: keypoint 0 has confidence 1.7"),
        (9, 20, [10.0, 20.0, -0.25], "frame 9: keypoint 20 has confidence -0.25"),
        (2, 1, [np.nan, np.nan, np.nan], "frame 2: keypoint 1 has confidence nan"),
    ],
)
def test_readers_refuse_bad_keypoints(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, frame: int, keypoint: int,
                                      value: list[float], message: str) -> None:
    rec = make_recording(12)
    keypoints = rec.keypoints.copy()
    keypoints[frame, keypoint] = value
    path = tmp_path / "bad.mcap"
    write_unvalidated(path, dataclasses.replace(rec, keypoints=keypoints), monkeypatch)
    def stream(p: Path) -> None:
        with RecordingReader(p) as reader:
            list(reader.frames())

    for read in (read_recording, stream):
        with pytest.raises(InputError, match=message) as info:
            read(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    # a missing keypoint (confidence 0) may hold anything: the contract says x, y are ignored
    keypoints[frame, keypoint] = [np.nan, np.inf, 0.0]
    ok = tmp_path / "ok.mcap"
    write_unvalidated(ok, dataclasses.replace(rec, keypoints=keypoints), monkeypatch)
    assert np.isinf(read_recording(ok).keypoints[frame, keypoint, 1])


def test_frames_before_damage_are_read_and_the_first_damage_is_named(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    # Frames are decoded in batches (recording_reader._BATCH_FRAMES): across and within a batch, the
    # frames before a damaged one still stream out, and of two damaged frames the earlier is named.
    rec = make_recording(150)
    keypoints = rec.keypoints.copy()
    keypoints[130, 3, 2] = 1.7
    keypoints[100, 5, 2] = -0.5
    path = tmp_path / "bad.mcap"
    write_unvalidated(path, dataclasses.replace(rec, keypoints=keypoints), monkeypatch)
    seen = []
    with pytest.raises(InputError, match="frame 100: keypoint 5 has confidence -0.5"):
        with RecordingReader(path) as reader:
            for frame in reader.frames():
                seen.append(frame.index)
    assert seen == list(range(100))
    with pytest.raises(InputError, match="frame 100: keypoint 5 has confidence -0.5"):
        read_recording(path)
    recovered = recover_recording(path).recording
    assert recovered.n_frames == 100
    np.testing.assert_array_equal(recovered.keypoints, keypoints[:100])


def test_file_without_summary_section(tmp_path: Path, full_file: Path) -> None:
    path = tmp_path / "nosummary.mcap"
    rewrite_mcap(full_file, path, use_chunking=False, index_types=IndexType.NONE, repeat_channels=False,
                 repeat_schemas=False, use_statistics=False, use_summary_offsets=False)
    with open(path, "rb") as f:  # the footer's summary_start is 0: no summary, per the MCAP spec
        f.seek(-8 - 28, os.SEEK_END)
        assert int.from_bytes(f.read(28)[9:17], "little") == 0
    error = _expect_error(path, re.escape("no summary section (not written by a complete writer; try `replay recover FILE OUT.mcap`)"))
    assert "footer points outside" not in str(error)
    assert recover_recording(path).recording.n_frames == 40


def test_recover_counts_cut_and_missing_executions(tmp_path: Path) -> None:
    T = 60
    rec = make_recording(T)
    executions = [Execution("pinch", s, s + 2, s + 4) for s in range(30, 60, 5)]  # 30..34, 35..39, ..., 55..59
    rec = dataclasses.replace(rec, info=dataclasses.replace(rec.info, executions=executions))
    src = tmp_path / "many.mcap"
    write_recording(src, rec, chunk_size=4096)
    data = src.read_bytes()
    for fraction in (0.45, 0.6, 0.75):
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[: int(len(data) * fraction)])
        recovered = recover_recording(path)
        n = recovered.recording.n_frames
        cut = sum(ex.start < n <= ex.end for ex in executions)
        missing = sum(ex.start >= n for ex in executions)
        assert (recovered.cut_executions, recovered.missing_executions) == (cut, missing), (fraction, n)
        assert recovered.dropped_executions == cut + missing
        assert len(recovered.recording.info.executions) == len(executions) - cut - missing
        assert cut <= 1  # executions do not overlap: at most one straddles the damage


def test_errors_inside_atomic_path_are_not_write_errors(tmp_path: Path) -> None:
    from handreplay.common.atomic import atomic_path

    out = tmp_path / "out.bin"
    with pytest.raises(FileNotFoundError):
        with atomic_path(out, overwrite=False) as tmp:
            tmp.write_bytes(b"partial")
            open(tmp_path / "missing-input.bin", "rb")  # noqa: SIM115 - an input that is not there
    assert sorted(tmp_path.iterdir()) == []  # temporary file removed, no output
    src = tmp_path / "in.bin"
    src.write_bytes(b"data")
    with pytest.raises(InputError, match="output is the input"):
        with atomic_path(src, overwrite=True, inputs=[tmp_path / "." / "in.bin"]):
            pass
    assert src.read_bytes() == b"data"
