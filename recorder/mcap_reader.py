"""Read recordings from MCAP: streaming (:class:`RecordingReader`), all at once, or recovered.

The container is read through the MCAP layer (``recorder/mcap_format.py``); this module knows
what the topics mean (``schemas/TOPICS.md``). Every problem with a file surfaces as an
:class:`~recorder.errors.InputError`: one line that names the file (missing, not a regular
file, not MCAP, truncated, CRC mismatch, missing topic, wrong schema name or content,
undecodable message, sizes beyond the file or ``MAX_FRAMES``); damage is a
``DamagedFileError``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from google.protobuf.message import DecodeError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema

import handreplay.schemas as S
from handreplay.recorder.errors import (
    ChecksumError,
    DamagedFileError,
    DeclaredSizeError,
    InputError,
    NotMcapError,
    SchemaMismatchError,
    TruncatedError,
)
from handreplay.recorder.mcap_format import (
    MAGIC,
    Damage,
    McapFile,
    chunk_records,
    data_crc,
    mapped,
    parse_record,
    read_chunk_record,
    topics_of,
    walk,
)
from handreplay.recorder.recording import Execution, Recording, SequenceInfo
from handreplay.recorder.schema_check import schema_mismatch
from handreplay.schemas.arrays import decode_array
from handreplay.schemas.messages import MESSAGE_TYPES, POINT_FIELD_TYPES
from handreplay.schemas.v1 import handreplay_pb2 as pb
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape

_FRAME_TOPICS = (S.TOPIC_KEYPOINTS, S.TOPIC_IMAGE, S.TOPIC_POSE, S.TOPIC_JOINTS, S.TOPIC_LABEL)
"""Per-frame topics that readers decode (the annotations only serve Foxglove)."""
MAX_FRAMES = 10_000_000
"""Most frames a recording may declare: 3.8 days at 30 fps (``read_recording`` of that many holds
2.5 GB of keypoints alone). A file declaring more, or more than its chunks can hold
(``McapFile.message_bound``), is refused before any array is allocated."""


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


class RecordingReader:
    """Streams a recording frame by frame; the summary, metadata and calibration load at once.

    Use as a context manager. ``validate_crcs`` checks the chunk, data-section and summary
    CRCs (the data-section check reads the file once, in blocks, at open); ``sha256`` hashes
    the file in that same pass (``reader.sha256``), so a caller that needs both the hash and
    the frames reads the file twice, not three times; ``progress(n)`` follows that pass.

    Attributes: ``path``, ``size``, ``sha256``, ``info`` (SequenceInfo), ``camera``, ``shape``, ``n_frames``,
    ``topics`` (topic -> TopicInfo), ``metadata`` (record name -> dict), ``image_format``,
    ``schema_version``, ``library`` (header), ``start_ns``/``end_ns`` (first/last log time),
    and the flags ``has_poses``, ``has_joints``, ``has_labels``, ``has_images`` (topic present;
    ``/gt/pose`` may hold only fit residuals, ``/gt/label`` only phases). ``frames()`` streams
    whole frames, ``messages(topic)`` the decoded messages of one topic.
    """

    def __init__(self, path: str | os.PathLike[str], *, validate_crcs: bool = True, sha256: bool = False,
                 progress: Callable[[int], object] | None = None) -> None:
        self.path = Path(path)
        self._mcap = McapFile(self.path, validate_crcs=validate_crcs, sha256=sha256, progress=progress)
        self.sha256: str | None = self._mcap.sha256
        """Hex sha256 of the file's bytes when opened with ``sha256=True`` (same pass as the CRC check)."""
        self.size = self._mcap.size
        """The file's size in bytes (as opened)."""
        try:
            self._load()
        except BaseException:
            self._mcap.close()
            raise

    # -- context management
    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._mcap.close()

    # -- loading
    def _load(self) -> None:
        path, mcap = self.path, self._mcap
        summary = mcap.summary
        self.library = mcap.header.library
        if summary.statistics is None:
            raise TruncatedError(
                "no summary statistics (not written by a complete writer; try `recorder info --recover`)", path)
        channels = topics_of(summary, path)
        counts = summary.statistics.channel_message_counts
        self.topics = {
            topic: TopicInfo(
                topic=topic,
                schema=schema.name if schema is not None else "",
                message_encoding=channel.message_encoding
                if schema is None or schema.encoding == S.SCHEMA_ENCODING
                else f"{channel.message_encoding}/{schema.encoding}",
                message_count=int(counts.get(channel.id, 0)),
            )
            for topic, (channel, schema) in channels.items()
        }
        self.start_ns = int(summary.statistics.message_start_time)
        self.end_ns = int(summary.statistics.message_end_time)
        check_topics(channels, S.RECORDING_TOPICS, path)
        self._channel_ids = {topic: channel.id for topic, (channel, _schema) in channels.items()}
        self.n_frames = self.topics[S.TOPIC_KEYPOINTS].message_count
        if self.n_frames > MAX_FRAMES:
            raise DeclaredSizeError(f"the summary declares {self.n_frames} frames, above the cap of {MAX_FRAMES} "
                                    "(recorder.mcap_reader.MAX_FRAMES)", path)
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
        self.metadata, self.schema_version, n_frames, self.image_format, self.info = _parse_metadata(
            mcap.metadata(), path)
        if n_frames != self.n_frames:
            raise InputError(f"metadata says {n_frames} frames, topic {S.TOPIC_KEYPOINTS} has {self.n_frames}", path)
        found: dict[str, bytes] = {}
        for topic, _log_time, data in self._iter_messages([S.TOPIC_CALIBRATION, S.TOPIC_SHAPE]):
            found.setdefault(topic, data)
        self.camera, self.shape = _camera_and_shape(found, path)

    def frames(self) -> Iterator[Frame]:
        """Yield the frames in order, one chunk of the file in memory at a time."""
        count = 0
        for frame in _group_frames(self._iter_messages(self._frame_topics), self._frame_topics, self.path):
            count += 1
            yield frame
        if count != self.n_frames:
            raise InputError(f"found {count} frames, the summary says {self.n_frames}", self.path)

    def _iter_messages(self, topics: list[str]) -> Iterator[tuple[str, int, bytes]]:
        """``(topic, log_time, data)`` of ``topics`` in log-time order; only their chunks are decompressed."""
        by_id = {self._channel_ids[t]: t for t in topics if t in self._channel_ids}
        for message in self._mcap.messages(by_id):
            yield by_id[message.channel_id], message.log_time, message.data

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
        last = -1
        for _topic, log_time, data in self._iter_messages([topic]):
            if log_time < last:
                raise InputError(f"topic {topic}: messages are not in log-time order", self.path)
            last = log_time
            yield log_time, _decode(message_type, data, topic, self.path)


def read_recording(path: str | os.PathLike[str], *, validate_crcs: bool = True) -> Recording:
    """Read a whole recording into memory (every array at once).

    Parameters
    ----------
    path : path
        An MCAP recording (topics of ``schemas/TOPICS.md``).
    validate_crcs : bool
        Check the chunk, data-section and summary CRCs.

    Returns
    -------
    Recording
        Keypoints ``(T, 21, 3)`` (u, v, confidence), timestamps, camera, hand shape and, where
        the file has them, ground-truth poses, joints, labels, phases and images.

    Raises
    ------
    InputError
        One line naming the file: missing, not MCAP, truncated, CRC mismatch, wrong schema, ...

    See Also
    --------
    RecordingReader : streams the frames with one chunk in memory.
    """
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

    Records are walked from the start (``recorder.mcap_format.walk``), chunks decompressed with
    their CRCs checked, until the end of the data section or the first damaged record; frames
    are kept up to the first incomplete one. Unlike ``read_recording`` this holds all messages
    in memory. Raises ``InputError`` when not even the calibration, shape and metadata survive.
    """
    path = Path(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: list[tuple[str, dict[str, str]]] = []
    messages: list[tuple[str, int, bytes]] = []
    stopped: str | None = None

    def take(record: Any) -> None:
        if isinstance(record, Schema):
            schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            channels.setdefault(record.id, record)
        elif isinstance(record, Metadata):
            metadata.append((record.name, dict(record.metadata)))
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is not None:
                messages.append((channel.topic, record.log_time, record.data))

    with mapped(path) as buf:
        if buf[: len(MAGIC)] != MAGIC:
            raise NotMcapError("not an MCAP file (bad magic bytes)", path)
        for item in walk(buf, path, resync=False):
            if isinstance(item, Damage):
                stopped = f"{item.kind.__name__}: {item.what}"
                break
            offset, opcode, body = item
            try:
                if opcode == Opcode.CHUNK:
                    for record in chunk_records(read_chunk_record(body, path, offset), path, offset):
                        take(record)
                elif opcode == Opcode.DATA_END:
                    expected_crc = int.from_bytes(body[:4], "little") if len(body) >= 4 else 0
                    if expected_crc and data_crc(buf, offset) != expected_crc:
                        raise ChecksumError("the data section's CRC does not match", path, offset=offset)
                    break
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.MESSAGE):
                    take(parse_record(opcode, body, path, offset))
            except DamagedFileError as error:
                stopped = f"{type(error).__name__}: {error.message}"
                break
    _, _, expected, image_format, info = _parse_metadata(metadata, path)
    found = {channel.topic: (channel, schemas.get(channel.schema_id)) for channel in channels.values()}
    check_topics(found, S.RECORDING_TOPICS, path, required=(S.TOPIC_KEYPOINTS,))
    topics = set(found)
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


def check_topics(channels: Mapping[str, tuple[Channel, Schema | None]], contract: Mapping[str, S.TopicSpec],
                 path: Path, *, required: tuple[str, ...] | None = None) -> None:
    """Every required topic of ``contract`` present, and every present one with our schema: name,
    encodings and content (``recorder.schema_check``). ``required`` overrides the contract's list."""
    for topic, spec in contract.items():
        entry = channels.get(topic)
        if entry is None:
            if (spec.required if required is None else topic in required):
                raise InputError(f"required topic {topic} ({spec.schema}) is missing", path)
            continue
        channel, schema = entry
        name = schema.name if schema is not None else ""
        encoding = channel.message_encoding if schema is None or schema.encoding == S.SCHEMA_ENCODING \
            else f"{channel.message_encoding}/{schema.encoding}"
        if name != spec.schema or encoding != S.MESSAGE_ENCODING:
            raise InputError(f"topic {topic} has schema {name!r} ({encoding}), expected {spec.schema!r}", path)
        assert schema is not None
        problem = schema_mismatch(spec.schema, schema.data)
        if problem is not None:
            raise SchemaMismatchError(f"topic {topic}: schema {spec.schema} is not ours: {problem} (refused: "
                                      "decoding it as ours would misread its fields)", path)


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
    defaults = SequenceInfo()
    return SequenceInfo(
        subject=sequence.get("subject", defaults.subject),
        source=sequence.get("source", defaults.source),
        fps=fps,
        actions=actions,
        executions=executions,
        generator=generator,
        extra=dict(metadata.get(S.METADATA_EXTRA, {})),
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

