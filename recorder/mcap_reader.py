"""Read recordings from MCAP: streaming (:class:`RecordingReader`), all at once, or recovered.

Every problem with a file surfaces as :class:`~recorder.errors.InputError`: one line that
names the file (missing, not MCAP, truncated, CRC mismatch, missing topic, wrong schema,
undecodable message). Topic contract: ``schemas/TOPICS.md``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
import zlib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary

import handreplay.schemas as S
from handreplay.recorder.errors import InputError
from handreplay.recorder.recording import HAND_SHAPES, Execution, Recording, SequenceInfo
from handreplay.schemas.arrays import decode_array
from handreplay.schemas.messages import MESSAGE_TYPES, POINT_FIELD_TYPES
from handreplay.schemas.v1 import handreplay_pb2 as pb
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape

try:  # optional codec errors, so that corrupt chunks never escape as tracebacks
    from zstandard import ZstdError
except ImportError:  # pragma: no cover
    ZstdError = McapError  # type: ignore[misc, assignment]

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, record length, summary_start, summary_offset_start, crc
_DATA_END_SIZE = 1 + 8 + 4
_CRC_BLOCK = 1 << 16

_FRAME_TOPICS = (S.TOPIC_KEYPOINTS, S.TOPIC_IMAGE, S.TOPIC_POSE, S.TOPIC_JOINTS, S.TOPIC_LABEL)
"""Per-frame topics that readers decode (the annotations only serve Foxglove)."""

# Errors that the mcap, protobuf and codec libraries raise on damaged bytes.
_CORRUPT_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    ValueError,  # includes CRCValidationError and UnicodeDecodeError
    OverflowError,
    DecodeError,
    struct.error,
    EOFError,
    KeyError,
    IndexError,
    ZstdError,
    MemoryError,
)
CORRUPT_ERRORS = _CORRUPT_ERRORS
"""What other readers of MCAP bytes (run files) catch to report a corrupt file in one line."""


@dataclass(frozen=True)
class Frame:
    """One frame of a recording as the streaming reader gives it; None where a topic is absent."""

    index: int
    timestamp_ns: int
    keypoints: np.ndarray
    pose: np.ndarray | None = None
    joints: np.ndarray | None = None
    label: str | None = None
    phase: float | None = None
    fit_residual: float | None = None
    image: bytes | None = None


@dataclass(frozen=True)
class TopicInfo:
    """A channel of the file: topic, schema name and message count (from the MCAP summary)."""

    topic: str
    schema: str
    message_encoding: str
    message_count: int


@contextmanager
def _as_input_error(path: Path, what: str) -> Iterator[None]:
    """Turn the libraries' errors on damaged bytes into one-line ``InputError``s."""
    try:
        yield
    except InputError:
        raise
    except _CORRUPT_ERRORS as error:
        detail = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise InputError(f"corrupt MCAP file ({what}: {type(error).__name__}: {detail})", path) from None


class RecordingReader:
    """Streams a recording frame by frame; the summary, metadata and calibration load at once.

    Use as a context manager. ``validate_crcs`` checks the chunk, data-section and summary
    CRCs (the data-section check reads the file once, in blocks, at open).

    Attributes: ``path``, ``info`` (SequenceInfo), ``camera``, ``shape``, ``n_frames``,
    ``topics`` (topic -> TopicInfo), ``metadata`` (record name -> dict), ``image_format``,
    ``schema_version``, ``library`` (header), ``start_ns``/``end_ns`` (first/last log time),
    and the flags ``has_poses``, ``has_joints``, ``has_labels``, ``has_images`` (topic present;
    ``/gt/pose`` may hold only fit residuals, ``/gt/label`` only phases). ``frames()`` streams
    whole frames, ``messages(topic)`` the decoded messages of one topic.
    """

    def __init__(self, path: str | os.PathLike[str], *, validate_crcs: bool = True) -> None:
        self.path = Path(path)
        self._validate_crcs = validate_crcs
        self._file = _open(self.path)
        try:
            self._load()
        except BaseException:
            self._file.close()
            raise

    # -- context management
    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    # -- loading
    def _load(self) -> None:
        path, f = self.path, self._file
        _check_envelope(f, path, validate_crcs=self._validate_crcs)
        with _as_input_error(path, "header and summary"):
            self._reader = SeekingReader(f, validate_crcs=self._validate_crcs)
            self.library = self._reader.get_header().library
            summary = self._reader.get_summary()
        if summary is None or summary.statistics is None:
            raise InputError(
            "no summary section (not written by a complete writer; try `recorder info --recover`)", path
        )
        self._summary = summary
        self.topics = _topics(summary, path)
        self.start_ns = int(summary.statistics.message_start_time)
        self.end_ns = int(summary.statistics.message_end_time)
        for topic, spec in S.RECORDING_TOPICS.items():
            info = self.topics.get(topic)
            if info is None:
                if spec.required:
                    raise InputError(f"required topic {topic} ({spec.schema}) is missing", path)
                continue
            if info.schema != spec.schema or info.message_encoding != S.MESSAGE_ENCODING:
                raise InputError(
                    f"topic {topic} has schema {info.schema!r} ({info.message_encoding}), expected {spec.schema!r}",
                    path,
                )
        self.n_frames = self.topics[S.TOPIC_KEYPOINTS].message_count
        for topic, spec in S.RECORDING_TOPICS.items():
            if topic not in self.topics or topic == S.TOPIC_ANNOTATIONS:
                continue
            count = self.topics[topic].message_count
            expected = self.n_frames if spec.per_frame else 1
            if count != expected:
                raise InputError(f"topic {topic} has {count} messages, expected {expected}", path)
        self.has_poses = S.TOPIC_POSE in self.topics
        self.has_joints = S.TOPIC_JOINTS in self.topics
        self.has_labels = S.TOPIC_LABEL in self.topics
        self.has_images = S.TOPIC_IMAGE in self.topics
        self._frame_topics = [t for t in _FRAME_TOPICS if t in self.topics]
        with _as_input_error(self.path, "metadata"):
            records = [(m.name, dict(m.metadata)) for m in self._reader.iter_metadata()]
        self.metadata, self.schema_version, n_frames, self.image_format, self.info = _parse_metadata(records, self.path)
        if n_frames != self.n_frames:
            raise InputError(f"metadata says {n_frames} frames, topic {S.TOPIC_KEYPOINTS} has {self.n_frames}", self.path)
        found: dict[str, bytes] = {}
        with _as_input_error(self.path, "messages"):
            for _schema, channel, message in self._reader.iter_messages(
                topics=[S.TOPIC_CALIBRATION, S.TOPIC_SHAPE], log_time_order=False
            ):
                found[channel.topic] = message.data
        self.camera, self.shape = _camera_and_shape(found, self.path)

    def frames(self) -> Iterator[Frame]:
        """Yield the frames in order, one chunk of the file in memory at a time."""
        with _as_input_error(self.path, "messages"):
            count = 0
            for frame in _group_frames(self._iter_messages(self._frame_topics), self._frame_topics, self.path):
                count += 1
                yield frame
        if count != self.n_frames:
            raise InputError(f"found {count} frames, the summary says {self.n_frames}", self.path)

    def _iter_messages(self, topics: list[str]) -> Iterator[tuple[str, int, bytes]]:
        """``(topic, log_time, data)`` of ``topics`` in log-time order, one chunk in memory."""
        # Files we write are in time order, and the library's log-time merge is slow (a heap over
        # every message): read in file order when the chunks do not overlap in time.
        chunks = sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        if all(a.message_end_time <= b.message_start_time for a, b in zip(chunks, chunks[1:])):
            return self._file_order_messages(topics)
        return (
            (channel.topic, message.log_time, message.data)
            for _schema, channel, message in self._reader.iter_messages(topics=topics, log_time_order=True)
        )

    def _file_order_messages(self, topics: list[str]) -> Iterator[tuple[str, int, bytes]]:
        """``(topic, log_time, data)`` chunk after chunk in file order, one chunk in memory."""
        wanted = {cid: c.topic for cid, c in self._summary.channels.items() if c.topic in topics}
        for index in sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if not wanted.keys() & index.message_index_offsets.keys():
                continue
            self._file.seek(index.chunk_start_offset + 1 + 8)  # past opcode and record length
            chunk = Chunk.read(ReadDataStream(self._file))
            messages = [
                (wanted[record.channel_id], record.log_time, record.data)
                for record in breakup_chunk(chunk, validate_crc=self._validate_crcs)
                if isinstance(record, Message) and record.channel_id in wanted
            ]
            messages.sort(key=lambda m: m[1])  # stable; MCAP does not order messages inside a chunk
            yield from messages

    def keypoints(self) -> Iterator[np.ndarray]:
        """Each frame's (21, 3) keypoints in order, checked as ``frames()`` checks them."""
        for index, (_log_time, message) in enumerate(self.messages(S.TOPIC_KEYPOINTS)):
            keypoints = _array(message.keypoints, (21, 3), S.TOPIC_KEYPOINTS, index, self.path)
            _check_keypoints(keypoints, index, self.path)
            yield keypoints

    def messages(self, topic: str) -> Iterator[tuple[int, Any]]:
        """``(log_time, decoded message)`` of one known topic, in log-time order."""
        spec = S.RECORDING_TOPICS.get(topic)
        if spec is None or topic not in self.topics:
            raise InputError(f"topic {topic} is not in this recording", self.path)
        message_type = MESSAGE_TYPES[spec.schema]
        with _as_input_error(self.path, "messages"):
            last = -1
            for _topic, log_time, data in self._iter_messages([topic]):
                if log_time < last:
                    raise InputError(f"topic {topic}: messages are not in log-time order", self.path)
                last = log_time
                yield log_time, _decode(message_type, data, topic, self.path)


def read_recording(path: str | os.PathLike[str], *, validate_crcs: bool = True) -> Recording:
    """Read a whole recording into memory (every array at once)."""
    with RecordingReader(path, validate_crcs=validate_crcs) as reader:
        return _collect(
            reader.frames(), reader.n_frames, reader.camera, reader.shape, reader.image_format, reader.info, reader.path
        )


@dataclass(frozen=True)
class Recovered:
    """What ``recover_recording`` got out of a damaged file."""

    recording: Recording
    expected_frames: int
    """Frame count the file's metadata announces."""
    stopped: str | None
    """Why reading stopped early (the damage), or None if the whole data section was read."""
    dropped_executions: int
    """Executions left out: ``cut_executions`` plus ``missing_executions``."""
    cut_executions: int = 0
    """Executions that the damage cut (they start before the first lost frame and end at or after it)."""
    missing_executions: int = 0
    """Executions that lie wholly in the lost frames (start at or after the first lost frame)."""


def recover_recording(path: str | os.PathLike[str]) -> Recovered:
    """Read every complete frame of a damaged (e.g. truncated) recording, linearly.

    Chunks are read one after the other with their CRCs checked, until the end of the
    file or the first damaged record; frames are kept up to the first incomplete one.
    Unlike ``read_recording`` this holds all messages in memory. Raises ``InputError``
    when not even the calibration, shape and metadata survive.
    """
    path = Path(path)
    with _open(path) as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise InputError("not an MCAP file (bad magic bytes)", path)
        f.seek(0)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        metadata: list[tuple[str, dict[str, str]]] = []
        messages: list[tuple[str, int, bytes]] = []
        stopped: str | None = None
        try:
            for record in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    metadata.append((record.name, dict(record.metadata)))
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is not None:
                        messages.append((channel.topic, record.log_time, record.data))
                elif isinstance(record, DataEnd):
                    break
        except _CORRUPT_ERRORS as error:
            detail = str(error).splitlines()[0] if str(error).strip() else "the file ends inside a record"
            stopped = f"{type(error).__name__}: {detail}"
    _, _, expected, image_format, info = _parse_metadata(metadata, path)
    topics = {}
    for channel in channels.values():
        schema = schemas.get(channel.schema_id)
        topics[channel.topic] = schema.name if schema is not None else ""
    for topic, spec in S.RECORDING_TOPICS.items():
        if topic in topics and topics[topic] != spec.schema:
            raise InputError(f"topic {topic} has schema {topics[topic]!r}, expected {spec.schema!r}", path)
    if S.TOPIC_KEYPOINTS not in topics:
        raise InputError(f"required topic {S.TOPIC_KEYPOINTS} is missing ({stopped or 'not in the file'})", path)
    frame_topics = [t for t in _FRAME_TOPICS if t in topics]
    once: dict[str, bytes] = {}
    per_frame: list[tuple[str, int, bytes]] = []
    for topic, log_time, data in messages:
        if topic in (S.TOPIC_CALIBRATION, S.TOPIC_SHAPE):
            once.setdefault(topic, data)
        elif topic in frame_topics:
            per_frame.append((topic, log_time, data))
    camera, shape = _camera_and_shape(once, path)
    per_frame.sort(key=lambda m: m[1])  # stable: keeps the write order within a frame
    frames: list[Frame] = []
    try:
        for frame in _group_frames(iter(per_frame), frame_topics, path):
            frames.append(frame)
    except InputError:
        pass  # the first incomplete frame ends what can be recovered
    if not frames:
        raise InputError(f"no complete frame could be recovered ({stopped or 'no frames'})", path)
    T = len(frames)
    kept = [ex for ex in info.executions if ex.end < T]
    cut = sum(1 for ex in info.executions if ex.start < T <= ex.end)
    missing = sum(1 for ex in info.executions if ex.start >= T)
    recording = _collect(iter(frames), T, camera, shape, image_format, dataclasses.replace(info, executions=kept), path)
    return Recovered(recording, expected, stopped, len(info.executions) - len(kept), cut, missing)


def _collect(
    frames: Iterator[Frame],
    T: int,
    camera: Camera,
    shape: HandShape,
    image_format: str,
    info: SequenceInfo,
    path: Path,
) -> Recording:
    """Fill whole-sequence arrays from ``T`` frames; a field is kept only if every frame has it."""
    arrays: dict[str, np.ndarray | None] = {}
    lists: dict[str, list[Any] | None] = {}
    timestamps = np.empty(T, dtype=np.int64)
    count = 0
    for i, frame in enumerate(frames):
        if i >= T:
            raise InputError(f"more than the {T} frames the summary announces", path)
        timestamps[i] = frame.timestamp_ns
        for name in ("keypoints", "pose", "joints"):
            _put_array(arrays, name, getattr(frame, name), i, T, path)
        for name in ("phase", "fit_residual"):
            value = getattr(frame, name)
            _put_array(arrays, name, None if value is None else np.float64(value), i, T, path)
        for name in ("label", "image"):
            value = getattr(frame, name)
            if i == 0:
                lists[name] = [] if value is not None else None
            column = lists[name]
            if (column is None) != (value is None):
                raise InputError(f"frame {i} {'lacks' if value is None else 'has'} a {name}, unlike frame 0", path)
            if column is not None:
                column.append(value)
        count = i + 1
    if count != T:
        raise InputError(f"found {count} frames, expected {T}", path)
    return Recording(
        keypoints=arrays["keypoints"],  # type: ignore[arg-type]
        timestamps_ns=timestamps,
        camera=camera,
        shape=shape,
        poses=arrays["pose"],
        joints=arrays["joints"],
        labels=lists["label"],
        phase=arrays["phase"],
        fit_residual=arrays["fit_residual"],
        images=lists["image"],
        image_format=image_format,
        info=info,
    )


def _put_array(arrays: dict[str, np.ndarray | None], name: str, value: np.ndarray | None, i: int, T: int, path: Path) -> None:
    """Store frame ``i``'s value of ``name``, allocating (T, ...) of frame 0's dtype and shape."""
    if i == 0:
        arrays[name] = None if value is None else np.empty((T, *value.shape), dtype=value.dtype)
    column = arrays[name]
    if (column is None) != (value is None):
        raise InputError(f"frame {i} {'lacks' if value is None else 'has'} a {name}, unlike frame 0", path)
    if column is not None:
        if value.dtype != column.dtype:  # type: ignore[union-attr]
            raise InputError(f"frame {i}: {name} has dtype {value.dtype}, frame 0 has {column.dtype}", path)  # type: ignore[union-attr]
        column[i] = value


def _parse_metadata(
    records: list[tuple[str, dict[str, str]]], path: Path
) -> tuple[dict[str, dict[str, str]], int, int, str, SequenceInfo]:
    """(records by name, schema version, n_frames, image format, SequenceInfo)."""
    metadata: dict[str, dict[str, str]] = {}
    for name, data in records:
        if name in metadata:
            raise InputError(f"metadata record {name} appears twice", path)
        metadata[name] = data
    recording = metadata.get(S.METADATA_RECORDING)
    if recording is None:
        raise InputError(f"metadata record {S.METADATA_RECORDING} is missing (not a handreplay recording)", path)
    try:
        schema_version = int(recording["schema_version"])
        n_frames = int(recording["n_frames"])
    except (KeyError, ValueError):
        raise InputError(f"metadata record {S.METADATA_RECORDING} lacks schema_version or n_frames", path) from None
    if schema_version > S.SCHEMA_VERSION:
        raise InputError(
            f"written with schema version {schema_version}; this handreplay reads up to {S.SCHEMA_VERSION}", path
        )
    image_format = recording.get("image_format", "jpeg")
    return metadata, schema_version, n_frames, image_format, _sequence_info(metadata, path)


def _camera_and_shape(found: Mapping[str, bytes], path: Path) -> tuple[Camera, HandShape]:
    for topic in (S.TOPIC_CALIBRATION, S.TOPIC_SHAPE):
        if topic not in found:
            raise InputError(f"topic {topic} has no readable message", path)
    calibration = _decode(CameraCalibration, found[S.TOPIC_CALIBRATION], S.TOPIC_CALIBRATION, path)
    K = list(calibration.K)
    if len(K) != 9 or calibration.width <= 0 or calibration.height <= 0:
        raise InputError(f"topic {S.TOPIC_CALIBRATION} has no 3 x 3 K or no image size", path)
    camera = Camera(fx=K[0], fy=K[4], cx=K[2], cy=K[5], width=int(calibration.width), height=int(calibration.height))
    message = _decode(pb.HandShape, found[S.TOPIC_SHAPE], S.TOPIC_SHAPE, path)
    try:
        shape = HandShape.from_arrays({entry.name: decode_array(entry.array) for entry in message.arrays})
    except ValueError as error:
        raise InputError(f"topic {S.TOPIC_SHAPE}: {error}", path) from None
    return camera, shape


def _group_frames(
    messages: Iterator[tuple[str, int, bytes]], frame_topics: list[str], path: Path
) -> Iterator[Frame]:
    """Frames from ``(topic, log_time, data)`` in log-time order: one group per log time."""
    index = 0
    group: dict[str, bytes] = {}
    current = -1
    for topic, log_time, data in messages:
        if log_time < current:
            raise InputError(f"messages are not in log-time order (topic {topic} at {log_time} after {current})", path)
        if log_time != current:
            if group:
                yield _decode_frame(group, index, current, frame_topics, path)
                index += 1
            group = {}
            current = log_time
        if topic in group:
            raise InputError(f"topic {topic} has two messages at log time {current}", path)
        group[topic] = data
    if group:
        yield _decode_frame(group, index, current, frame_topics, path)


def _decode_frame(group: Mapping[str, bytes], index: int, log_time: int, frame_topics: list[str], path: Path) -> Frame:
    for topic in frame_topics:
        if topic not in group:
            raise InputError(f"frame {index} (log time {log_time}) has no message on {topic}", path)
    kp = _decode(pb.Keypoints2D, group[S.TOPIC_KEYPOINTS], S.TOPIC_KEYPOINTS, path)
    _check_frame(kp, index, log_time, S.TOPIC_KEYPOINTS, path)
    keypoints = _array(kp.keypoints, (21, 3), S.TOPIC_KEYPOINTS, index, path)
    _check_keypoints(keypoints, index, path)
    pose = joints = label = phase = fit_residual = image = None
    if S.TOPIC_POSE in group:
        msg = _decode(pb.HandPose, group[S.TOPIC_POSE], S.TOPIC_POSE, path)
        _check_frame(msg, index, log_time, S.TOPIC_POSE, path)
        if msg.HasField("pose"):
            pose = _array(msg.pose, (27,), S.TOPIC_POSE, index, path)
        if msg.HasField("fit_residual"):
            fit_residual = msg.fit_residual
    if S.TOPIC_JOINTS in group:
        joints = _joints(_decode(PointCloud, group[S.TOPIC_JOINTS], S.TOPIC_JOINTS, path), index, path)
    if S.TOPIC_LABEL in group:
        msg = _decode(pb.FrameLabel, group[S.TOPIC_LABEL], S.TOPIC_LABEL, path)
        _check_frame(msg, index, log_time, S.TOPIC_LABEL, path)
        if msg.HasField("label"):
            label = msg.label
        if msg.HasField("phase"):
            phase = msg.phase
    if S.TOPIC_IMAGE in group:
        image = _decode(CompressedImage, group[S.TOPIC_IMAGE], S.TOPIC_IMAGE, path).data
    return Frame(
        index=index,
        timestamp_ns=int(kp.timestamp_ns),
        keypoints=keypoints,
        pose=pose,
        joints=joints,
        label=label,
        phase=phase,
        fit_residual=fit_residual,
        image=image,
    )


def _open(path: Path) -> IO[bytes]:
    if not path.exists():
        raise InputError("no such file", path)
    if path.is_dir():
        raise InputError("is a directory, expected an .mcap file", path)
    try:
        return open(path, "rb")
    except OSError as error:
        raise InputError(f"cannot open: {error.strerror}", path) from None


def _check_envelope(f: IO[bytes], path: Path, *, validate_crcs: bool) -> None:
    """Magic at both ends, footer, and (optionally) the summary and data-section CRCs."""
    size = f.seek(0, io.SEEK_END)
    f.seek(0)
    head = f.read(len(MAGIC))
    if head != MAGIC:
        raise InputError("not an MCAP file (bad magic bytes)", path)
    if size < 2 * len(MAGIC) + _FOOTER_SIZE:
        raise InputError(f"truncated MCAP file ({size} bytes, no footer)", path)
    f.seek(size - len(MAGIC) - _FOOTER_SIZE)
    footer = f.read(_FOOTER_SIZE + len(MAGIC))
    if footer[-len(MAGIC) :] != MAGIC or footer[0] != 0x02:
        raise InputError(
            "truncated MCAP file (no footer at the end; `recorder info --recover` reads the complete chunks)",
            path,
        )
    _, summary_start, _summary_offset_start, summary_crc = struct.unpack_from("<QQQI", footer, 1)
    footer_start = size - len(MAGIC) - _FOOTER_SIZE
    if summary_start == 0:  # the MCAP spec's "no summary section"
        raise InputError(
            "no summary section (not written by a complete writer; try `recorder info --recover`)", path
        )
    if not 0 < summary_start <= footer_start:
        raise InputError("corrupt MCAP file (footer points outside the file)", path)
    if validate_crcs:
        _check_crcs(f, path, summary_start, footer_start, summary_crc)
    f.seek(0)


def _check_crcs(f: IO[bytes], path: Path, summary_start: int, footer_start: int, summary_crc: int) -> None:
    if summary_crc:
        f.seek(summary_start)
        summary_bytes = f.read(footer_start - summary_start + 1 + 8 + 8 + 8)
        if zlib.crc32(summary_bytes) != summary_crc:
            raise InputError("corrupt MCAP file (summary CRC mismatch)", path)
    data_end = summary_start - _DATA_END_SIZE
    f.seek(data_end)
    record = f.read(_DATA_END_SIZE)
    if len(record) != _DATA_END_SIZE or record[0] != 0x0F:
        raise InputError("corrupt MCAP file (no DataEnd record before the summary)", path)
    (data_crc,) = struct.unpack_from("<I", record, 9)
    if data_crc:
        f.seek(0)
        crc, remaining = 0, data_end
        while remaining:
            block = f.read(min(remaining, _CRC_BLOCK))
            if not block:
                break
            crc = zlib.crc32(block, crc)
            remaining -= len(block)
        if crc != data_crc:
            raise InputError("corrupt MCAP file (data section CRC mismatch)", path)


def _topics(summary: Summary, path: Path) -> dict[str, TopicInfo]:
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    topics: dict[str, TopicInfo] = {}
    for channel_id, channel in sorted(summary.channels.items()):
        schema = summary.schemas.get(channel.schema_id)
        if channel.topic in topics:
            raise InputError(f"topic {channel.topic} appears on two channels", path)
        topics[channel.topic] = TopicInfo(
            topic=channel.topic,
            schema=schema.name if schema is not None else "",
            message_encoding=channel.message_encoding
            if schema is None or schema.encoding == S.SCHEMA_ENCODING
            else f"{channel.message_encoding}/{schema.encoding}",
            message_count=int(counts.get(channel_id, 0)),
        )
    return topics


def _sequence_info(metadata: Mapping[str, Mapping[str, str]], path: Path) -> SequenceInfo:
    sequence = metadata.get(S.METADATA_SEQUENCE, {})
    try:
        executions = [
            Execution(str(e["action"]), int(e["start"]), int(e["middle"]), int(e["end"]))
            for e in json.loads(sequence.get("executions", "[]"))
        ]
        actions = [str(a) for a in json.loads(sequence.get("actions", "[]"))]
        fps = float(sequence.get("fps", "30.0"))
        generator = json.loads(metadata.get(S.METADATA_GENERATOR, {}).get("json", "{}"))
    except (ValueError, KeyError, TypeError) as error:
        raise InputError(f"metadata record {S.METADATA_SEQUENCE} or {S.METADATA_GENERATOR} is malformed: {error}", path) from None
    if not isinstance(generator, dict):
        raise InputError(f"metadata record {S.METADATA_GENERATOR} does not hold a JSON object", path)
    hand_shape = sequence.get("hand_shape")
    if hand_shape is not None and hand_shape not in HAND_SHAPES:
        raise InputError(f"metadata record {S.METADATA_SEQUENCE}: hand_shape {hand_shape!r} is not one of "
                         f"{', '.join(HAND_SHAPES)}", path)
    defaults = SequenceInfo()
    return SequenceInfo(
        subject=sequence.get("subject", defaults.subject),
        source=sequence.get("source", defaults.source),
        fps=fps,
        actions=actions,
        executions=executions,
        generator=generator,
        extra=dict(metadata.get(S.METADATA_EXTRA, {})),
        hand_shape=hand_shape,
    )


def _decode(message_type: Any, data: bytes, topic: str, path: Path) -> Any:
    try:
        return message_type.FromString(data)
    except (DecodeError, ValueError, RuntimeError) as error:
        raise InputError(f"topic {topic}: message does not decode as {message_type.DESCRIPTOR.full_name} ({error})", path) from None


def _check_frame(message: Any, index: int, log_time: int, topic: str, path: Path) -> None:
    if message.frame != index or message.timestamp_ns != log_time:
        raise InputError(
            f"topic {topic}: message at log time {log_time} says frame {message.frame} at {message.timestamp_ns} ns,"
            f" expected frame {index}",
            path,
        )


def _array(message: pb.Array, shape: tuple[int, ...], topic: str, index: int, path: Path) -> np.ndarray:
    try:
        array = decode_array(message)
    except ValueError as error:
        raise InputError(f"topic {topic}, frame {index}: {error}", path) from None
    if array.shape != shape:
        raise InputError(f"topic {topic}, frame {index}: array has shape {array.shape}, expected {shape}", path)
    return array


def _check_keypoints(keypoints: np.ndarray, index: int, path: Path) -> None:
    """Confidences finite and in [0, 1]; (u, v) finite where the confidence is above 0."""
    conf = keypoints[:, 2]
    bad = ~(np.isfinite(conf) & (conf >= 0) & (conf <= 1))
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(
            f"topic {S.TOPIC_KEYPOINTS}, frame {index}: keypoint {k} has confidence {float(conf[k])!r}, expected [0, 1]",
            path,
        )
    bad = (conf > 0) & ~np.isfinite(keypoints[:, :2]).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(
            f"topic {S.TOPIC_KEYPOINTS}, frame {index}: visible keypoint {k} has non-finite position"
            f" ({float(keypoints[k, 0])!r}, {float(keypoints[k, 1])!r})",
            path,
        )


def _joints(cloud: PointCloud, index: int, path: Path) -> np.ndarray:
    fields = [(f.name, f.offset, f.type) for f in cloud.fields]
    types = {f[2] for f in fields}
    by_type = {v: k for k, v in POINT_FIELD_TYPES.items()}
    if len(types) != 1 or next(iter(types)) not in by_type:
        raise InputError(f"topic {S.TOPIC_JOINTS}, frame {index}: fields must all be FLOAT32 or FLOAT64", path)
    dtype = by_type[next(iter(types))]
    size = dtype.itemsize
    if fields != [(n, k * size, fields[0][2]) for k, n in enumerate("xyz")] or cloud.point_stride != 3 * size:
        raise InputError(f"topic {S.TOPIC_JOINTS}, frame {index}: expected packed x, y, z fields", path)
    if len(cloud.data) != 21 * 3 * size:
        raise InputError(f"topic {S.TOPIC_JOINTS}, frame {index}: {len(cloud.data)} bytes, expected 21 points", path)
    return np.frombuffer(cloud.data, dtype=dtype).reshape(21, 3).copy()
