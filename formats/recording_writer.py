"""Write a :class:`~formats.recording.Recording` to MCAP (topic contract: ``schemas/TOPICS.md``).

zstd chunks with chunk, data-section and summary CRCs; explicit log and publish times, a
fixed header and a fixed record order, so that identical input gives identical bytes.
The file is written next to the output and renamed into place.
"""

from __future__ import annotations

import heapq
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

import handreplay.schemas as S
from handreplay.common.atomic import atomic_path, write_problem
from handreplay.common.errors import InputError
from handreplay.formats.recording import Recording, SequenceInfo, View
from handreplay.formats.recording_reader import (
    MAX_PIXELS,
    check_calibration,
    check_rig_position,
    check_sequence,
    check_shape,
    label_set,
)
from handreplay.schemas.arrays import encode_array
from handreplay.schemas.messages import MESSAGE_TYPES, POINT_FIELD_TYPES
from handreplay.schemas.v1 import handreplay_pb2 as pb
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape
from handreplay.tracking.rig import RigCamera

LIBRARY = "handreplay recorder (schema handreplay.v1)"
"""MCAP header ``library``: fixed, so that identical recordings give identical bytes."""

DEFAULT_CHUNK_SIZE = 1 << 20
"""Uncompressed chunk size in bytes; a streaming reader holds about one chunk."""

_KEYPOINT_COLOR = Color(r=0.1, g=0.9, b=0.2, a=1.0)
_BONE_COLOR = Color(r=1.0, g=0.8, b=0.1, a=1.0)


def write_recording(
    path: str | os.PathLike[str],
    recording: Recording,
    *,
    overwrite: bool = False,
    annotations: bool = True,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> None:
    """Write ``recording`` to ``path`` as MCAP, atomically (temporary file + rename).

    Identical recordings give identical bytes.

    Parameters
    ----------
    path : path
        The .mcap file to write.
    recording : Recording
        What to store (validated first).
    overwrite : bool
        Replace an existing file.
    annotations : bool
        Add ``foxglove.ImageAnnotations`` of the keypoints for Foxglove's image panel (readers
        ignore them).
    chunk_size : int
        MCAP chunk size in bytes.

    Raises
    ------
    InputError
        When the recording is invalid or ``path`` exists and ``overwrite`` is false; an existing
        file is never left half-written.
    """
    path = Path(path)
    try:
        recording.validate()
        _check_storable(recording)
    except ValueError as error:
        raise InputError(f"invalid recording: {error}", path) from None
    with atomic_path(path, overwrite=overwrite, what=".mcap file") as tmp:
        try:
            with open(tmp, "xb") as stream:
                _write(stream, recording, annotations=annotations, chunk_size=chunk_size)
        except OSError as error:  # the recording is in memory: any OSError here is the output's
            raise InputError(write_problem(error), path) from None


def _check_storable(recording: Recording) -> None:
    """What ``Recording.validate`` leaves open but MCAP needs (raises ``ValueError``)."""
    if recording.n_frames == 0:
        raise ValueError("recording has no frames")
    # What every reader checks of the camera, shape and sequence (formats.recording_reader's validator):
    # never write a file they refuse.
    try:
        check_calibration(calibration_message(recording.camera, 0), Path())
        check_shape(recording.shape, Path())
        check_sequence(recording.info, recording.n_frames, Path())
    except InputError as error:
        raise ValueError(error.message) from None
    ts = recording.timestamps_ns
    if not np.issubdtype(ts.dtype, np.integer):
        raise ValueError(f"timestamps_ns must be integers, got dtype {ts.dtype}")
    if ts[0] < 0:
        raise ValueError("timestamps_ns must be >= 0 (they become MCAP log times)")
    for name in ("keypoints", "poses"):
        array = getattr(recording, name)
        if array is not None and not np.issubdtype(array.dtype, np.floating):
            raise ValueError(f"{name} must be a float array, got dtype {array.dtype}")
    for name in ("phase", "fit_residual"):
        array = getattr(recording, name)
        if array is not None and not np.issubdtype(array.dtype, np.floating):
            raise ValueError(f"{name} must be a float array, got dtype {array.dtype}")
    if recording.joints is not None and _little(recording.joints.dtype) not in POINT_FIELD_TYPES:
        raise ValueError(f"joints must be float32 or float64, got dtype {recording.joints.dtype}")
    if recording.labels is not None and not all(isinstance(x, str) for x in recording.labels):
        raise ValueError("labels must be strings")
    if recording.images is not None and not all(isinstance(x, bytes) for x in recording.images):
        raise ValueError("images must be bytes (encoded JPEG/PNG)")
    info = recording.info
    for key, value in info.extra.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(f"info.extra must map str to str, got {key!r}: {value!r}")
    _metadata_records(recording)  # JSON-serialisability of generator settings
    if recording.labels is not None:
        allowed = label_set(recording.info)
        unknown = next((i for i, label in enumerate(recording.labels) if label not in allowed), None)
        if unknown is not None:
            raise ValueError(f"frame {unknown}: label {str(recording.labels[unknown])[:60]!r} names no declared action")
    _check_pixels(recording.keypoints, "")
    for c, view in enumerate(recording.views, start=1):
        try:
            check_calibration(calibration_message(view.camera.camera, 0), Path())
            check_rig_position(view.camera.position, c, Path())
        except InputError as error:
            raise ValueError(f"view {c}: {error.message}") from None
        if not np.issubdtype(view.timestamps_ns.dtype, np.integer) or view.timestamps_ns[0] < 0:
            raise ValueError(f"view {c}: timestamps_ns must be integers >= 0")
        if not np.issubdtype(view.keypoints.dtype, np.floating):
            raise ValueError(f"view {c}: keypoints must be a float array, got dtype {view.keypoints.dtype}")
        if view.images is not None and not all(isinstance(x, bytes) for x in view.images):
            raise ValueError(f"view {c}: images must be bytes (encoded JPEG/PNG)")
        _check_pixels(view.keypoints, f"view {c}, ")
    if recording.phase is not None:
        with np.errstate(invalid="ignore"):
            bad = ~(np.isnan(recording.phase) | ((recording.phase >= 0) & (recording.phase <= 1)))
        if bad.any():
            raise ValueError(f"frame {int(np.argmax(bad))}: phase {float(recording.phase[np.argmax(bad)])!r}, "
                             "expected [0, 1] or NaN")


def _check_pixels(kp: np.ndarray, where: str) -> None:
    with np.errstate(invalid="ignore"):
        far = (kp[..., 2] > 0) & ~(np.abs(kp[..., :2]) < MAX_PIXELS).all(axis=-1)
    if far.any():
        frame, k = (int(i) for i in np.argwhere(far)[0])
        raise ValueError(f"{where}frame {frame}: visible keypoint {k} lies beyond {MAX_PIXELS:g} px")


def _little(dtype: np.dtype) -> np.dtype:
    return dtype.newbyteorder("<") if dtype.byteorder == ">" else dtype


def timestamp(ns: int) -> Timestamp:
    """A protobuf Timestamp of nanoseconds (what every Foxglove message stamps with)."""
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _json(value: Any) -> str:
    def default(obj: Any) -> Any:
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, (tuple, set, frozenset)):
            return list(obj)
        if isinstance(obj, os.PathLike):
            return os.fspath(obj)
        raise TypeError(f"{type(obj).__name__} is not JSON serialisable")

    try:
        return json.dumps(value, sort_keys=True, separators=(",", ":"), default=default)
    except (TypeError, ValueError) as error:
        raise ValueError(f"info.generator is not JSON serialisable: {error}") from None


def _metadata_records(recording: Recording) -> list[tuple[str, dict[str, str]]]:
    return metadata_records(recording.info, recording.n_frames, recording.image_format,
                            recording.n_cameras if recording.views else 1)


def metadata_records(info: SequenceInfo, n_frames: int, image_format: str,
                     n_cameras: int = 1) -> list[tuple[str, dict[str, str]]]:
    """A recording's metadata records (schemas/TOPICS.md), in the order they are written."""
    executions = [
        {"action": ex.action, "start": int(ex.start), "middle": int(ex.middle), "end": int(ex.end)}
        for ex in info.executions
    ]
    return [
        (
            S.METADATA_RECORDING,
            {
                "schema_version": str(S.SCHEMA_VERSION),
                "n_frames": str(n_frames),
                "image_format": image_format,
                # Only where there is more than one camera: one-camera files stay as they were.
                **({S.METADATA_CAMERAS_KEY: str(n_cameras)} if n_cameras > 1 else {}),
            },
        ),
        (
            S.METADATA_SEQUENCE,
            {
                "subject": str(info.subject),
                "source": str(info.source),
                "fps": repr(float(info.fps)),
                "actions": json.dumps([str(a) for a in info.actions]),
                "executions": json.dumps(executions, separators=(",", ":")),
                **({"hand_shape": str(info.hand_shape)} if info.hand_shape is not None else {}),
                **({"wrist": str(info.wrist)} if info.wrist is not None else {}),
            },
        ),
        (S.METADATA_GENERATOR, {"json": _json(info.generator)}),
        (S.METADATA_EXTRA, dict(sorted(info.extra.items()))),
    ]


def calibration_message(camera: Camera, ts: int, frame_id: str = S.CAMERA_FRAME_ID) -> CameraCalibration:
    """The ``foxglove.CameraCalibration`` message of ``camera`` (no distortion), stamped ``ts``."""
    fx, fy, cx, cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    return CameraCalibration(
        timestamp=timestamp(ts),
        frame_id=frame_id,
        width=int(camera.width),
        height=int(camera.height),
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )


def _shape_message(shape: HandShape) -> pb.HandShape:
    arrays = shape.to_arrays()
    message = pb.HandShape()
    for name in sorted(arrays):
        entry = message.arrays.add(name=name)
        encode_array(np.asarray(arrays[name]), out=entry.array)
    return message


# Wire format of one foxglove.Point2 inside PointsAnnotation.points (field 3):
# tag 0x1a, length 18, then x (field 1, double, tag 0x09) and y (field 2, double, tag 0x11).
_POINT_RECORD = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"), ("y", "<f8")])
_EDGES = np.array(S.SKELETON_EDGES)
_POINTS_TAIL = PointsAnnotation(outline_color=_KEYPOINT_COLOR, thickness=6.0).SerializeToString()
_BONES_TAIL = PointsAnnotation(outline_color=_BONE_COLOR, thickness=2.0).SerializeToString()


def _annotations_bytes(keypoints: np.ndarray, ts: int) -> bytes:
    """The serialised ``foxglove.ImageAnnotations`` of one frame's keypoints, about 4x faster
    than building the message: the points are encoded by numpy.

    One ``POINTS`` annotation with the visible keypoints and one ``LINE_LIST`` with the bones
    whose ends are both visible, at ``u + 0.5, v + 0.5``: Foxglove puts the origin at the
    top-left corner of the top-left pixel, OpenCV at its centre. Decodes to the message that
    protobuf would build (tests/test_mcap_io.py holds that reference); differs in bytes only
    where a coordinate is exactly 0.0, which protobuf would omit.
    """
    visible = keypoints[:, 2] > 0
    uv = keypoints[:, :2].astype(np.float64) + 0.5
    bones = _EDGES[visible[_EDGES[:, 0]] & visible[_EDGES[:, 1]]].reshape(-1)
    stamp = timestamp(ts)
    out = bytearray()
    for kind, points, tail in (
        (PointsAnnotation.POINTS, uv[visible], _POINTS_TAIL),
        (PointsAnnotation.LINE_LIST, uv[bones], _BONES_TAIL),
    ):
        records = np.empty(len(points), dtype=_POINT_RECORD)
        records["tag"], records["len"], records["tx"], records["ty"] = 0x1A, 18, 0x09, 0x11
        records["x"], records["y"] = points[:, 0], points[:, 1]
        body = PointsAnnotation(timestamp=stamp, type=kind).SerializeToString() + records.tobytes() + tail
        out += b"\x12" + _varint(len(body)) + body  # ImageAnnotations.points, field 2
    return bytes(out)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _point_cloud(joints: np.ndarray, ts: int) -> PointCloud:
    dtype = _little(joints.dtype)
    size = dtype.itemsize
    message = PointCloud(
        timestamp=timestamp(ts),
        frame_id=S.CAMERA_FRAME_ID,
        point_stride=3 * size,
        data=np.ascontiguousarray(joints, dtype=dtype).tobytes(),
    )
    message.pose.orientation.w = 1.0
    for k, name in enumerate("xyz"):
        message.fields.add(name=name, offset=k * size, type=POINT_FIELD_TYPES[dtype])
    return message


def _write(stream: IO[bytes], recording: Recording, *, annotations: bool, chunk_size: int) -> None:
    writer = McapWriter(
        stream,
        chunk_size=chunk_size,
        compression=CompressionType.ZSTD,
        enable_crcs=True,
        enable_data_crcs=True,
    )
    writer.start(profile=S.PROFILE, library=LIBRARY)
    present = {
        S.TOPIC_CALIBRATION: True,
        S.TOPIC_SHAPE: True,
        S.TOPIC_KEYPOINTS: True,
        S.TOPIC_ANNOTATIONS: annotations,
        S.TOPIC_IMAGE: recording.images is not None,
        S.TOPIC_POSE: recording.poses is not None or recording.fit_residual is not None,
        S.TOPIC_JOINTS: recording.joints is not None,
        S.TOPIC_LABEL: recording.labels is not None or recording.phase is not None,
        S.TOPIC_TF: bool(recording.views),
    }
    specs = [spec for topic, spec in S.RECORDING_TOPICS.items() if present[topic]]
    for c, view in enumerate(recording.views, start=1):
        topics = S.view_topics(c)
        specs += [topics["calibration"], topics["keypoints"]]
        specs += [topics["annotations"]] if annotations else []
        specs += [topics["image"]] if view.images is not None else []
    channels: dict[str, int] = {}
    schema_ids: dict[str, int] = {}
    for spec in specs:
        if spec.schema not in schema_ids:
            fds = build_file_descriptor_set(MESSAGE_TYPES[spec.schema])
            schema_ids[spec.schema] = writer.register_schema(
                name=spec.schema, encoding=S.SCHEMA_ENCODING, data=fds.SerializeToString()
            )
        channels[spec.topic] = writer.register_channel(
            topic=spec.topic, message_encoding=S.MESSAGE_ENCODING, schema_id=schema_ids[spec.schema]
        )
    for name, data in _metadata_records(recording):
        writer.add_metadata(name, data)
    streams = [_camera0_messages(recording, present, annotations)]
    if recording.views:
        start = min(int(recording.timestamps_ns[0]), *(int(v.timestamps_ns[0]) for v in recording.views))
        streams.append(_rig_messages(recording, start))
        streams += [_view_messages(c, view, annotations, recording.image_format)
                    for c, view in enumerate(recording.views, start=1)]
    # Every camera's messages in log-time order (ties: camera 0 first), so that chunks' time ranges do
    # not overlap and a streaming reader holds one chunk.
    for topic, message, ts, sequence in heapq.merge(*streams, key=lambda m: m[2]):
        payload = message if isinstance(message, bytes) else message.SerializeToString()
        writer.add_message(channel_id=channels[topic], log_time=ts, publish_time=ts, data=payload, sequence=sequence)
    writer.finish()


_Message = tuple[str, Any, int, int]
"""(topic, message or its bytes, log time, MCAP sequence)."""


def _camera0_messages(recording: Recording, present: dict[str, bool], annotations: bool) -> Iterator[_Message]:
    """Camera 0's and the ground truth's messages, in the order one-camera files have always had."""
    timestamps = [int(t) for t in recording.timestamps_ns]
    t0 = timestamps[0]
    yield S.TOPIC_CALIBRATION, calibration_message(recording.camera, t0), t0, 0
    yield S.TOPIC_SHAPE, _shape_message(recording.shape), t0, 0
    kp_all = recording.keypoints
    for i, ts in enumerate(timestamps):
        keypoints = pb.Keypoints2D(frame=i, timestamp_ns=ts)
        encode_array(kp_all[i], out=keypoints.keypoints)
        yield S.TOPIC_KEYPOINTS, keypoints, ts, i
        if annotations:
            yield S.TOPIC_ANNOTATIONS, _annotations_bytes(kp_all[i], ts), ts, i
        if recording.images is not None:
            image = CompressedImage(
                timestamp=timestamp(ts),
                frame_id=S.CAMERA_FRAME_ID,
                data=recording.images[i],
                format=recording.image_format,
            )
            yield S.TOPIC_IMAGE, image, ts, i
        if present[S.TOPIC_POSE]:
            pose = pb.HandPose(frame=i, timestamp_ns=ts)
            if recording.poses is not None:
                encode_array(recording.poses[i], out=pose.pose)
            if recording.fit_residual is not None:
                pose.fit_residual = float(recording.fit_residual[i])
            yield S.TOPIC_POSE, pose, ts, i
        if recording.joints is not None:
            yield S.TOPIC_JOINTS, _point_cloud(recording.joints[i], ts), ts, i
        if present[S.TOPIC_LABEL]:
            label = pb.FrameLabel(frame=i, timestamp_ns=ts)
            if recording.labels is not None:
                label.label = recording.labels[i]
            if recording.phase is not None:
                label.phase = float(recording.phase[i])
            yield S.TOPIC_LABEL, label, ts, i


def frame_transform(camera: RigCamera, c: int, ts: int) -> FrameTransform:
    """Camera ``c``'s pose in the rig as a ``foxglove.FrameTransform`` from the rig frame (camera 0's,
    ``camera``) to ``camera<c>``: a point of the camera's frame is ``rotation * p + translation`` in the rig."""
    message = FrameTransform(timestamp=timestamp(ts), parent_frame_id=S.camera_frame_id(0),
                             child_frame_id=S.camera_frame_id(c))
    message.translation.x, message.translation.y, message.translation.z = camera.position
    w, x, y, z = camera.orientation
    message.rotation.w, message.rotation.x, message.rotation.y, message.rotation.z = w, x, y, z
    return message


def _rig_messages(recording: Recording, ts: int) -> Iterator[_Message]:
    """``/tf``: every further camera's pose, once, at the earliest first frame time of any camera."""
    for c, view in enumerate(recording.views, start=1):
        yield S.TOPIC_TF, frame_transform(view.camera, c, ts), ts, c - 1


def _view_messages(c: int, view: View, annotations: bool, image_format: str) -> Iterator[_Message]:
    """Camera ``c``'s calibration and per-frame messages at its own frame times."""
    topics = {role: spec.topic for role, spec in S.view_topics(c).items()}
    timestamps = [int(t) for t in view.timestamps_ns]
    frame_id = S.camera_frame_id(c)
    yield topics["calibration"], calibration_message(view.camera.camera, timestamps[0], frame_id), timestamps[0], 0
    for i, ts in enumerate(timestamps):
        keypoints = pb.Keypoints2D(frame=i, timestamp_ns=ts)
        encode_array(view.keypoints[i], out=keypoints.keypoints)
        yield topics["keypoints"], keypoints, ts, i
        if annotations:
            yield topics["annotations"], _annotations_bytes(view.keypoints[i], ts), ts, i
        if view.images is not None:
            image = CompressedImage(timestamp=timestamp(ts), frame_id=frame_id, data=view.images[i], format=image_format)
            yield topics["image"], image, ts, i
