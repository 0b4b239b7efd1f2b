"""Read recordings from MCAP: streaming (:class:`RecordingReader`), all at once, or recovered.

The container is read through the MCAP layer (``common/mcap_file.py``); this module knows
what the topics mean (``schemas/TOPICS.md``). Every problem with a file surfaces as an
:class:`~common.errors.InputError`: one line that names the file (missing, not a regular
file, not MCAP, truncated, CRC mismatch, missing topic, wrong schema name or content,
undecodable message, sizes beyond the file or ``MAX_FRAMES``); damage is a
``DamagedFileError``.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import json
import math
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from google.protobuf.message import DecodeError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema

import handreplay.schemas as S
from handreplay.common import json_limits
from handreplay.common.errors import (
    ChecksumError,
    DamagedFileError,
    DeclaredSizeError,
    InputError,
    NotMcapError,
    SchemaMismatchError,
    TruncatedError,
)
from handreplay.common.mcap_file import (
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
from handreplay.formats.recording import (
    FREE_LABEL,
    HAND_SHAPES,
    MAX_CAMERAS,
    WRISTS,
    Execution,
    Observation,
    Recording,
    SequenceInfo,
    View,
)
from handreplay.formats.schema_check import schema_mismatch
from handreplay.schemas.arrays import ALLOWED_DTYPES, decode_array
from handreplay.schemas.messages import MESSAGE_TYPES, POINT_FIELD_TYPES
from handreplay.schemas.v1 import handreplay_pb2 as pb
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape
from handreplay.tracking.rig import Rig, RigCamera

_FRAME_TOPICS = (S.TOPIC_KEYPOINTS, S.TOPIC_IMAGE, S.TOPIC_POSE, S.TOPIC_JOINTS, S.TOPIC_LABEL)
"""Per-frame topics that readers decode (the annotations only serve Foxglove)."""
_MAX_BUFFERED = 100_000
"""Frame messages the reader keeps while it looks for calibration and shape at open (they come first in
files we write; past this it reads them on their own)."""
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
    views: tuple[Observation, ...] = ()
    """The frame as cameras 1, 2, ... saw it (empty for a one-camera recording); the fields above are
    camera 0's."""
    view_images: tuple[bytes | None, ...] | None = None
    """Cameras 1, 2, ...'s images of the frame (None for a camera without images), or None where no further
    camera has images."""

    def observations(self, rig: Rig) -> tuple[Observation, ...]:
        """The frame as every camera of ``rig`` (the reader's ``rig``) saw it, camera 0 first."""
        return (Observation(rig.cameras[0], self.keypoints, self.timestamp_ns), *self.views)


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
                "no summary statistics (not written by a complete writer; try `replay recover FILE OUT.mcap`)",
                path)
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
                                    "(formats.recording_reader.MAX_FRAMES)", path)
        for topic, spec in S.RECORDING_TOPICS.items():
            if topic not in self.topics or topic in (S.TOPIC_ANNOTATIONS, S.TOPIC_TF):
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
        # Calibration and shape come first in the files we write: read them from the start of the frames'
        # stream and keep the frame messages read meanwhile for frames(), so that their chunk is read once.
        once = (S.TOPIC_CALIBRATION, S.TOPIC_SHAPE)
        found: dict[str, bytes] = {}
        buffered: list[tuple[str, int, bytes]] = []
        first: Iterator[tuple[str, int, bytes]] = self._iter_messages([*once, *self._frame_topics])
        stream: Iterator[tuple[str, int, bytes]] | None = first
        for message in first:
            if message[0] in once:
                found.setdefault(message[0], message[2])
                if len(found) == len(once):
                    break
            else:
                buffered.append(message)
                if len(buffered) > _MAX_BUFFERED:
                    break
        if len(found) < len(once):  # not at the start of the file: read them on their own
            stream, buffered = None, []
            for topic, _log_time, data in self._iter_messages(list(once)):
                found.setdefault(topic, data)
        self._pending = None if stream is None else (buffered, stream)
        self.camera, self.shape = _camera_and_shape(found, path)
        self.n_cameras = _camera_count(self.metadata, path)
        self._view_topics = [S.view_topics(c) for c in range(1, self.n_cameras)]
        self.rig = self._load_rig(channels)
        """Every camera with its pose in the rig frame (camera 0's frame); ``Rig.single(camera)`` for one."""

    def _load_rig(self, channels: Mapping[str, tuple[Channel, Schema | None]]) -> Rig:
        """The further cameras' topics checked, their calibrations and ``/tf`` poses read."""
        path = self.path
        if self.n_cameras == 1:
            return Rig.single(self.camera)
        for topics in self._view_topics:
            check_topics(channels, {spec.topic: spec for spec in topics.values()}, path)
            for spec in topics.values():
                if spec.topic in self.topics and spec.topic != topics["annotations"].topic:
                    count, expected = self.topics[spec.topic].message_count, self.n_frames if spec.per_frame else 1
                    if count != expected:
                        raise InputError(f"topic {spec.topic} has {count} messages, expected {expected}", path)
        if S.TOPIC_TF not in self.topics:
            raise InputError(f"the recording has {self.n_cameras} cameras but no {S.TOPIC_TF} with their poses", path)
        poses: dict[str, FrameTransform] = {}
        for _log_time, message in self.messages(S.TOPIC_TF):
            if message.parent_frame_id == S.camera_frame_id(0):
                poses.setdefault(message.child_frame_id, message)
        cameras = [RigCamera(self.camera)]
        for c, topics in enumerate(self._view_topics, start=1):
            transform = poses.get(S.camera_frame_id(c))
            if transform is None:
                raise InputError(f"topic {S.TOPIC_TF} has no transform {S.camera_frame_id(0)} -> "
                                 f"{S.camera_frame_id(c)} (camera {c}'s pose in the rig)", path)
            topic = topics["calibration"].topic
            data = next((d for _t, _l, d in self._iter_messages([topic])), None)
            if data is None:
                raise InputError(f"topic {topic} has no readable message", path)
            t, r = transform.translation, transform.rotation
            try:
                cameras.append(RigCamera(_camera(data, topic, path), (t.x, t.y, t.z), (r.w, r.x, r.y, r.z)))
            except ValueError as error:
                raise InputError(f"topic {S.TOPIC_TF}, camera {c}: {error}", path) from None
            check_rig_position(cameras[-1].position, c, path)
        return Rig(tuple(cameras))

    def _view_frames(self, with_images: bool = True) -> Iterator[list[tuple[int, np.ndarray, bytes | None]]]:
        """Frame by frame, every further camera's (timestamp_ns, keypoints (21, 3), image or None), each checked.

        One pass over the views' topics (each chunk decompressed once for all of them): a camera's
        messages wait in its queue until every camera has the frame, so memory holds the frames by
        which the cameras' clocks differ. ``with_images=False`` reads the keypoint topics alone (every
        image None): the image topics are neither decoded nor checked."""
        role: dict[str, tuple[int, bool]] = {}
        imaged = [with_images and topics["image"].topic in self.topics for topics in self._view_topics]
        for k, topics in enumerate(self._view_topics):
            role[topics["keypoints"].topic] = (k, False)
            if imaged[k]:
                role[topics["image"].topic] = (k, True)
        n = len(self._view_topics)
        keypoints: list[collections.deque[tuple[int, np.ndarray]]] = [collections.deque() for _ in range(n)]
        images: list[collections.deque[bytes] | None] = [collections.deque() if imaged[k] else None for k in range(n)]
        counts, last = [0] * n, [-1] * n
        for topic, log_time, data in self._iter_messages(list(role)):
            k, is_image = role[topic]
            if is_image:
                images[k].append(_decode(CompressedImage, data, topic, self.path).data)  # type: ignore[union-attr]
            else:
                index = counts[k]
                message = _decode(pb.Keypoints2D, data, topic, self.path)
                _check_frame(message, index, log_time, topic, self.path)
                if log_time <= last[k]:
                    raise InputError(f"topic {topic}, frame {index}: log time {log_time} is not after frame "
                                     f"{index - 1}'s", self.path)
                array = _array(message.keypoints, (21, 3), topic, index, self.path)
                _check_keypoints(array, index, self.path, topic)
                counts[k], last[k] = index + 1, log_time
                keypoints[k].append((log_time, array))
            while all(keypoints) and all(q is None or q for q in images):
                yield [(*keypoints[k].popleft(), None if images[k] is None else images[k].popleft())  # type: ignore[union-attr]
                       for k in range(n)]
        for k, topics in enumerate(self._view_topics):
            if counts[k] != self.n_frames:
                raise InputError(f"topic {topics['keypoints'].topic} has {counts[k]} frames, camera 0 has "
                                 f"{self.n_frames}", self.path)
            if keypoints[k] or images[k]:
                raise InputError(f"topic {topics['image'].topic}: not one image a frame", self.path)

    def views(self) -> list[View]:
        """Cameras 1, 2, ... with all their frames (empty for a one-camera recording)."""
        if self.n_cameras == 1:
            return []
        frames = list(self._view_frames())
        views = []
        for k, camera in enumerate(self.rig.cameras[1:]):
            images = [frame[k][2] for frame in frames]
            views.append(View(
                camera=camera,
                keypoints=np.stack([frame[k][1] for frame in frames]) if frames else np.empty((0, 21, 3), np.float32),
                timestamps_ns=np.array([frame[k][0] for frame in frames], dtype=np.int64),
                images=images if frames and images[0] is not None else None,  # type: ignore[arg-type]
            ))
        return views

    def view_keypoints(self) -> list[np.ndarray]:
        """Cameras 1, 2, ...'s (n_frames, 21, 3) keypoints, checked as ``frames()`` checks them, without reading
        their images (``frames()`` checks those; empty for a one-camera recording)."""
        if self.n_cameras == 1:
            return []
        frames = [[kp for _, kp, _ in frame] for frame in self._view_frames(with_images=False)]
        n = self.n_cameras - 1
        return [np.stack([frame[k] for frame in frames]) if frames else np.empty((0, 21, 3), np.float32)
                for k in range(n)]

    def _frame_messages(self) -> Iterator[tuple[str, int, bytes]]:
        """The frame topics' messages: the first call continues the stream that found calibration and shape."""
        pending, self._pending = self._pending, None
        if pending is None:
            return self._iter_messages(self._frame_topics)
        buffered, stream = pending
        return itertools.chain(buffered, stream)  # its calibration and shape messages are left to the decoder to skip

    def frames(self) -> Iterator[Frame]:
        """Yield the frames in order, one chunk of the file in memory at a time (decoded in batches of
        ``_BATCH_FRAMES``; the frames before a damaged one are yielded before its error is raised)."""
        count = 0
        views = self._view_frames() if self.n_cameras > 1 else None
        cameras = self.rig.cameras[1:]
        has_images = any(topics["image"].topic in self.topics for topics in self._view_topics)
        for batch in _decoded_batches(self._frame_messages(), self._frame_topics, self.path, label_set(self.info)):
            for frame in batch.frames():
                count += 1
                if views is not None:
                    seen = next(views, None)
                    if seen is None:
                        raise InputError(f"camera 0 has frame {frame.index}, a further camera does not", self.path)
                    frame = dataclasses.replace(
                        frame,
                        views=tuple(Observation(cam, kp, t) for cam, (t, kp, _) in zip(cameras, seen)),
                        view_images=tuple(image for _, _, image in seen) if has_images else None)
                yield frame
            if batch.error is not None:
                raise batch.error
        if count != self.n_frames:
            raise InputError(f"found {count} frames, the summary says {self.n_frames}", self.path)
        if views is not None and next(views, None) is not None:  # runs the views' own end checks
            raise InputError(f"a further camera has more frames than camera 0's {count}", self.path)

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
        spec = S.RECORDING_TOPICS.get(topic) or next(
            (v for topics in getattr(self, "_view_topics", ()) for v in topics.values() if v.topic == topic), None)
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
        batches = _decoded_batches(reader._frame_messages(), reader._frame_topics, reader.path,
                                   label_set(reader.info))
        recording = _collect(batches, reader.n_frames, reader.camera, reader.shape, reader.image_format, reader.info,
                             reader.path)
        recording.views = reader.views()
        return recording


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

    Records are walked from the start (``common.mcap_file.walk``), chunks decompressed with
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
    batches: list[_Batch] = []
    try:
        for batch in _decoded_batches(iter(per_frame), frame_topics, path, label_set(info)):
            batches.append(batch)
            if batch.error is not None:  # the first incomplete or invalid frame ends what can be recovered
                stopped = stopped or f"{type(batch.error).__name__}: {batch.error.message}"
                break
    except InputError:
        pass
    T = sum(len(b) for b in batches)
    if T == 0:
        raise InputError(f"no complete frame could be recovered ({stopped or 'no frames'})", path)
    views: list[View] = []
    n_cameras = _camera_count({name: data for name, data in reversed(metadata)}, path)
    if n_cameras > 1:
        views, view_stop = _recover_views(messages, found, n_cameras, camera, path)
        T_views = min([len(v.timestamps_ns) for v in views] or [0])
        if T_views == 0:
            raise InputError(f"no complete frame of all {n_cameras} cameras could be recovered "
                             f"({view_stop or stopped or 'no frames'})", path)
        if T_views < T:  # a frame is complete when every camera has it
            stopped = stopped or view_stop
            whole, batches, left = batches, [], T_views
            for batch in whole:
                if left <= 0:
                    break
                batches.append(_truncated(batch, min(left, len(batch))))
                left -= len(batch)
            T = T_views
        views = [dataclasses.replace(v, keypoints=v.keypoints[:T], timestamps_ns=v.timestamps_ns[:T],
                                     images=None if v.images is None else v.images[:T]) for v in views]
    kept = [ex for ex in info.executions if ex.end < T]
    cut = sum(1 for ex in info.executions if ex.start < T <= ex.end)
    missing = sum(1 for ex in info.executions if ex.start >= T)
    recording = _collect(iter(batches), T, camera, shape, image_format, dataclasses.replace(info, executions=kept), path,
                         strict=False)
    recording.views = views
    return Recovered(recording, expected, stopped, len(info.executions) - len(kept), cut, missing)


def _recover_views(messages: list[tuple[str, int, bytes]], found: Mapping[str, tuple[Channel, Schema | None]],
                   n_cameras: int, camera: Camera, path: Path) -> tuple[list[View], str | None]:
    """Cameras 1 .. N-1 of a damaged file: each camera's complete, valid frames before its first bad one (an
    empty list where the rig itself, a pose or a calibration, did not survive) and why one stopped early."""
    by_topic: dict[str, list[tuple[int, bytes]]] = {}
    for topic, log_time, data in messages:
        by_topic.setdefault(topic, []).append((log_time, data))
    poses: dict[str, FrameTransform] = {}
    try:
        for _t, data in by_topic.get(S.TOPIC_TF, []):
            message = _decode(FrameTransform, data, S.TOPIC_TF, path)
            if message.parent_frame_id == S.camera_frame_id(0):
                poses.setdefault(message.child_frame_id, message)
    except InputError as error:
        return [], error.message
    views: list[View] = []
    stop: str | None = None
    for c in range(1, n_cameras):
        topics = S.view_topics(c)
        try:
            check_topics(found, {spec.topic: spec for spec in topics.values()}, path)
            transform, calibration = poses.get(S.camera_frame_id(c)), by_topic.get(topics["calibration"].topic)
            if transform is None or not calibration:
                return [], f"camera {c}'s pose or calibration did not survive"
            t, r = transform.translation, transform.rotation
            rig_camera = RigCamera(_camera(calibration[0][1], topics["calibration"].topic, path), (t.x, t.y, t.z),
                                   (r.w, r.x, r.y, r.z))
            check_rig_position(rig_camera.position, c, path)
        except (InputError, ValueError) as error:
            return [], getattr(error, "message", str(error))
        kp_topic, image_topic = topics["keypoints"].topic, topics["image"].topic
        stamps: list[int] = []
        keypoints: list[np.ndarray] = []
        images: list[bytes] = []
        image_data = sorted(by_topic.get(image_topic, []), key=lambda m: m[0]) if image_topic in found else None
        for index, (log_time, data) in enumerate(sorted(by_topic.get(kp_topic, []), key=lambda m: m[0])):
            try:
                message = _decode(pb.Keypoints2D, data, kp_topic, path)
                _check_frame(message, index, log_time, kp_topic, path)
                if stamps and log_time <= stamps[-1]:
                    raise InputError(f"topic {kp_topic}, frame {index}: log time {log_time} is not after the last", path)
                array = _array(message.keypoints, (21, 3), kp_topic, index, path)
                _check_keypoints(array, index, path, kp_topic)
                if image_data is not None:
                    if index >= len(image_data):
                        raise InputError(f"topic {image_topic} has no message for frame {index}", path)
                    images.append(_decode(CompressedImage, image_data[index][1], image_topic, path).data)
            except InputError as error:
                stop = stop or f"{type(error).__name__}: {error.message}"
                break
            stamps.append(log_time)
            keypoints.append(array)
        views.append(View(rig_camera, np.stack(keypoints) if keypoints else np.empty((0, 21, 3), np.float32),
                          np.array(stamps, dtype=np.int64), images if image_data is not None else None))
    return views, stop


def _collect(
    batches: Iterator[_Batch],
    T: int,
    camera: Camera,
    shape: HandShape,
    image_format: str,
    info: SequenceInfo,
    path: Path,
    *,
    strict: bool = True,
) -> Recording:
    """Fill whole-sequence arrays from ``T`` frames in batches; a field is kept only if every frame has it.

    ``strict``: a batch's decoding error is raised (else the frames before it are the recording)."""
    arrays: dict[str, np.ndarray | None] = {}
    lists: dict[str, list[Any] | None] = {}
    timestamps = np.empty(T, dtype=np.int64)
    count = 0
    for batch in batches:
        n = len(batch)
        if count + n > T:
            raise InputError(f"more than the {T} frames the summary announces", path)
        rows = slice(count, count + n)
        timestamps[rows] = batch.timestamps
        for name in ("keypoints", "pose", "joints", "phase", "fit_residual"):
            values, has = batch.column(name)
            if count == 0 and n:
                arrays[name] = None if not has[0] else np.empty((T, *values.shape[1:]), dtype=values.dtype)
            column = arrays.get(name)
            _same_presence(has, column is not None, count, name, path)
            if column is not None and n:
                if values.dtype != column.dtype:
                    raise InputError(f"frame {count}: {name} has dtype {values.dtype}, frame 0 has {column.dtype}", path)
                column[rows] = values
        for name in ("label", "image"):
            values = getattr(batch, name)
            if count == 0 and n:
                lists[name] = [] if values is not None and values[0] is not None else None
            kept = lists.get(name)
            has = np.array([v is not None for v in values]) if values is not None else np.zeros(n, dtype=bool)
            _same_presence(has, kept is not None, count, name, path)
            if kept is not None:
                kept.extend(values)
        count += n
        if batch.error is not None:
            if strict:
                raise batch.error
            break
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


def _same_presence(has: np.ndarray, kept: bool, start: int, name: str, path: Path) -> None:
    """Every frame of a batch has ``name`` exactly when frame 0 had it."""
    bad = np.flatnonzero(has != kept)
    if bad.size:
        i = start + int(bad[0])
        raise InputError(f"frame {i} {'lacks' if kept else 'has'} a {name}, unlike frame 0", path)


def check_topics(channels: Mapping[str, tuple[Channel, Schema | None]], contract: Mapping[str, S.TopicSpec],
                 path: Path, *, required: tuple[str, ...] | None = None) -> None:
    """Every required topic of ``contract`` present, and every present one with our schema: name,
    encodings and content (``formats.schema_check``). ``required`` overrides the contract's list."""
    for topic, spec in contract.items():
        entry = channels.get(topic)
        if entry is None:
            if (spec.required if required is None else topic in required):
                if S.TOPIC_RUN_ESTIMATE in channels:  # the commonest mix-up: a run file for a recording
                    raise InputError("is a run file (written by replay run or sweep), not a recording; give the "
                                     "recording it was made from (`replay lineage` names it)", path)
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


def _camera_count(metadata: Mapping[str, Mapping[str, str]], path: Path) -> int:
    """The ``cameras`` key of ``handreplay.recording`` (1 where absent, as in files written before it)."""
    text = metadata.get(S.METADATA_RECORDING, {}).get(S.METADATA_CAMERAS_KEY, "1")
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= MAX_CAMERAS:
        raise InputError(f"metadata record {S.METADATA_RECORDING}: cameras {text[:20]!r}, expected an integer "
                         f"1 .. {MAX_CAMERAS}", path)
    return n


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
    info = _sequence_info(metadata, path)
    check_sequence(info, n_frames, path)
    return metadata, schema_version, n_frames, image_format, info


def _camera(data: bytes, topic: str, path: Path) -> Camera:
    """The pinhole camera of one ``foxglove.CameraCalibration`` message of ``topic``."""
    calibration = _decode(CameraCalibration, data, topic, path)
    K = list(calibration.K)
    if len(K) != 9 or calibration.width <= 0 or calibration.height <= 0:
        raise InputError(f"topic {topic} has no 3 x 3 K or no image size", path)
    check_calibration(calibration, path, topic)
    return Camera(fx=K[0], fy=K[4], cx=K[2], cy=K[5], width=int(calibration.width), height=int(calibration.height))


def _camera_and_shape(found: Mapping[str, bytes], path: Path) -> tuple[Camera, HandShape]:
    for topic in (S.TOPIC_CALIBRATION, S.TOPIC_SHAPE):
        if topic not in found:
            raise InputError(f"topic {topic} has no readable message", path)
    camera = _camera(found[S.TOPIC_CALIBRATION], S.TOPIC_CALIBRATION, path)
    message = _decode(pb.HandShape, found[S.TOPIC_SHAPE], S.TOPIC_SHAPE, path)
    try:
        shape = HandShape.from_arrays({entry.name: decode_array(entry.array) for entry in message.arrays})
    except ValueError as error:
        raise InputError(f"topic {S.TOPIC_SHAPE}: {error}", path) from None
    check_shape(shape, path)
    return camera, shape


# --- the recording validator: what every reader checks of a recording's values (schemas/TOPICS.md) ---------

MAX_PIXELS = 1e6
"""Largest |u|, |v| of a visible keypoint and |cx|, |cy| (pixels): beyond, a tracker's arithmetic loses its digits."""
FOCAL_RANGE = (1.0, 1e6)
"""Focal lengths (pixels) a camera may have: a 1-pixel focal length is a pinhole of 1 degree per pixel."""
MAX_IMAGE_SIDE = 1_000_000
FPS_RANGE = (1e-3, 1e6)
BONE_RANGE = (1e-4, 0.25)
"""Lengths (metres) a hand's bone may have: a tenth of a millimetre to a quarter of a metre."""
MAX_HAND_EXTENT = 1.0
"""Largest |coordinate| (metres) of the shape's wrist and finger bases."""


MAX_RIG_EXTENT = 1e3
"""Largest |coordinate| (metres) of a camera's position in the rig frame (camera 0's): rigs span metres; a camera
1e300 m away is finite, and a hand it sees projects to nothing a tracker can use."""


def check_rig_position(position: tuple[float, float, float], c: int, path: Path) -> None:
    """Camera ``c``'s position in the rig frame within ``MAX_RIG_EXTENT`` (``RigCamera`` itself checks finite)."""
    extent = max(abs(float(v)) for v in position)
    if not extent <= MAX_RIG_EXTENT:
        raise InputError(f"topic {S.TOPIC_TF}, camera {c}: position {tuple(position)} m, expected every coordinate "
                         f"within {MAX_RIG_EXTENT:g} m of camera 0", path)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_calibration(calibration: CameraCalibration, path: Path, topic: str = S.TOPIC_CALIBRATION) -> None:
    """A pinhole camera without distortion: finite focal lengths within ``FOCAL_RANGE``, a finite principal
    point within ``MAX_PIXELS``, an image of positive size, a K of the pinhole form, zero distortion."""
    K = [float(k) for k in calibration.K]
    where = f"topic {topic}"
    fx, fy, cx, cy = K[0], K[4], K[2], K[5]
    low, high = FOCAL_RANGE
    for name, value in (("fx", fx), ("fy", fy)):
        if not (math.isfinite(value) and low <= value <= high):
            raise InputError(f"{where}: focal length {name} = {value!r} px, expected a finite value in "
                             f"[{low:g}, {high:g}]", path)
    for name, value in (("cx", cx), ("cy", cy)):
        if not (math.isfinite(value) and abs(value) < MAX_PIXELS):
            raise InputError(f"{where}: principal point {name} = {value!r} px, expected finite and below "
                             f"{MAX_PIXELS:g} in magnitude", path)
    if (K[1], K[3], K[6], K[7], K[8]) != (0.0, 0.0, 0.0, 0.0, 1.0):
        raise InputError(f"{where}: K = {K} is not a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1] (skew or a "
                         "scaled last row are not supported)", path)
    for name, value in (("width", calibration.width), ("height", calibration.height)):
        if not 0 < value <= MAX_IMAGE_SIDE:
            raise InputError(f"{where}: image {name} {value}, expected 1 .. {MAX_IMAGE_SIDE}", path)
    D = [float(d) for d in calibration.D]
    if any(d != 0.0 for d in D):
        raise InputError(f"{where}: distortion {calibration.distortion_model or '(no model)'} D = {D[:8]} is not "
                         "zero; handreplay's trackers assume undistorted keypoints: undistort them and write D = 0",
                         path)


def check_shape(shape: HandShape, path: Path) -> None:
    """Bones within ``BONE_RANGE`` and the palm within ``MAX_HAND_EXTENT`` (``HandShape`` itself checks finite)."""
    low, high = BONE_RANGE
    bones = shape.bone_lengths
    bad = np.argwhere((bones < low) | (bones > high))
    if bad.size:
        f, b = (int(i) for i in bad[0])
        raise InputError(f"topic {S.TOPIC_SHAPE}: bone {b} of finger {f} is {float(bones[f, b])!r} m long, "
                         f"expected {low:g} .. {high:g} m", path)
    extent = float(np.max(np.abs(np.concatenate([shape.wrist[None], shape.bases]))))
    if extent > MAX_HAND_EXTENT:
        raise InputError(f"topic {S.TOPIC_SHAPE}: wrist or finger base {extent!r} m from the palm origin, expected "
                         f"at most {MAX_HAND_EXTENT:g} m", path)


def check_sequence(info: SequenceInfo, n_frames: int, path: Path) -> None:
    """A finite positive frame rate within ``FPS_RANGE``, unique declared actions, and executions of declared
    actions ordered within the ``n_frames`` frames (start <= middle <= end < n_frames)."""
    where = f"metadata record {S.METADATA_SEQUENCE}"
    low, high = FPS_RANGE
    if not (math.isfinite(info.fps) and low <= info.fps <= high):
        raise InputError(f"{where}: frame rate {info.fps!r} fps, expected a finite value in [{low:g}, {high:g}]", path)
    declared = set(info.actions)
    if len(declared) != len(info.actions):
        twice = next(a for a in info.actions if info.actions.count(a) > 1)
        raise InputError(f"{where}: action {twice[:60]!r} is declared twice", path)
    if FREE_LABEL in declared:
        raise InputError(f"{where}: an action is named {FREE_LABEL!r}, the label of frames outside every action",
                         path)
    for i, ex in enumerate(info.executions):
        if ex.action not in declared:
            raise InputError(f"{where}: execution {i} is of action {ex.action[:60]!r}, which the recording does not "
                             "declare", path)
        if not 0 <= ex.start <= ex.middle <= ex.end < n_frames:
            raise InputError(f"{where}: execution {i} ({ex.action[:60]}) has start {ex.start}, middle {ex.middle}, "
                             f"end {ex.end}: expected 0 <= start <= middle <= end < {n_frames} frames", path)


def label_set(info: SequenceInfo) -> frozenset[str]:
    """The labels a frame may carry: the declared actions and ``FREE_LABEL``."""
    return frozenset([*info.actions, FREE_LABEL])


_BATCH_FRAMES = 64
"""Frames decoded together: one numpy operation per topic and check instead of one per frame, which
took read_recording from 3.4x to ~1.2x of iterating the file's messages and parsing them."""


@dataclass
class _Batch:
    """Frames ``start`` .. ``start + len - 1`` decoded together; a field is None where the file lacks its
    topic. ``has_*`` masks say which frames' messages hold the optional fields; ``error`` is the damage
    found in the frame after the last one here (the batch stops there), or None."""

    start: int
    timestamps: np.ndarray
    keypoints: np.ndarray
    pose: np.ndarray | None = None
    has_pose: np.ndarray | None = None
    fit_residual: np.ndarray | None = None
    has_fit_residual: np.ndarray | None = None
    joints: np.ndarray | None = None
    label: list[str | None] | None = None
    phase: np.ndarray | None = None
    has_phase: np.ndarray | None = None
    image: list[bytes] | None = None
    error: InputError | None = None

    def __len__(self) -> int:
        return len(self.timestamps)

    def column(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(values, mask of the frames that have them) of an array field."""
        values = getattr(self, name)
        n = len(self)
        if values is None:
            return np.empty((n, 0)), np.zeros(n, dtype=bool)
        has = getattr(self, f"has_{name}", None)
        return values, (np.ones(n, dtype=bool) if has is None else has)

    def frames(self) -> Iterator[Frame]:
        for j in range(len(self)):
            yield Frame(
                index=self.start + j,
                timestamp_ns=int(self.timestamps[j]),
                keypoints=self.keypoints[j],
                pose=self.pose[j] if self.pose is not None and self.has_pose[j] else None,  # type: ignore[index]
                joints=self.joints[j] if self.joints is not None else None,
                label=self.label[j] if self.label is not None else None,
                phase=float(self.phase[j]) if self.phase is not None and self.has_phase[j] else None,  # type: ignore[index]
                fit_residual=(float(self.fit_residual[j]) if self.fit_residual is not None
                              and self.has_fit_residual[j] else None),  # type: ignore[index]
                image=self.image[j] if self.image is not None else None,
            )


def _decoded_batches(messages: Iterator[tuple[str, int, bytes]], frame_topics: list[str], path: Path,
                     labels: frozenset[str]) -> Iterator[_Batch]:
    """Decoded frames from ``(topic, log_time, data)`` of ``frame_topics`` in log-time order (one frame per log
    time), in batches of ``_BATCH_FRAMES``.

    A batch that meets damage ends with it (``_Batch.error``) and is the last one; the frames before
    the damage are in it, as a reader that decodes frame by frame would have given them before raising."""
    start = 0
    times: list[int] = []
    per_topic: dict[str, list[tuple[int, bytes]]] = {t: [] for t in frame_topics}
    current = -1
    try:
        for topic, log_time, data in messages:
            items = per_topic.get(topic)
            if items is None:  # not a frame topic (the stream that found calibration and shape at open)
                continue
            if log_time != current:
                if log_time < current:
                    raise InputError(f"messages are not in log-time order (topic {topic} at {log_time} after {current})",
                                     path)
                if len(times) == _BATCH_FRAMES:
                    batch = _decode_batch(times, per_topic, start, frame_topics, path, labels)
                    yield batch
                    if batch.error is not None:
                        return
                    start += len(times)
                    times = []
                    per_topic = {t: [] for t in frame_topics}
                    items = per_topic[topic]
                times.append(log_time)
                current = log_time
            items.append((log_time, data))
    except InputError as error:
        # Damage in the ordering comes after the frames already read: decode those first.
        batch = _decode_batch(times, per_topic, start, frame_topics, path, labels)
        if batch.error is None:
            batch.error = error
        yield batch
        return
    if times:
        yield _decode_batch(times, per_topic, start, frame_topics, path, labels)


def _capture(check: Callable[..., object], *args: Any) -> InputError | None:
    """The InputError a per-message check raises, or None."""
    try:
        check(*args)
    except InputError as error:
        return error
    return None


# Order of a frame's checks: of two damaged frames the earlier is named, and within a frame the first
# check in this order (what a reader decoding frame by frame would meet first).
_DUPLICATE, _MISSING = -2, -1
_ORDER = {S.TOPIC_KEYPOINTS: 0, S.TOPIC_POSE: 4, S.TOPIC_JOINTS: 7, S.TOPIC_LABEL: 9, S.TOPIC_IMAGE: 11}
_TYPES: dict[str, Any] = {S.TOPIC_KEYPOINTS: pb.Keypoints2D, S.TOPIC_POSE: pb.HandPose, S.TOPIC_JOINTS: PointCloud,
          S.TOPIC_LABEL: pb.FrameLabel, S.TOPIC_IMAGE: CompressedImage}


def _decode_batch(times: list[int], per_topic: dict[str, list[tuple[int, bytes]]], start: int, frame_topics: list[str],
                  path: Path, allowed: frozenset[str]) -> _Batch:
    """Decode frames ``start`` .. (log times ``times``, each topic's ``(log_time, data)``) with every check of the
    per-frame contract, topic by topic and check by check over the whole batch; the first damaged frame (by
    ``_ORDER`` within it) ends the batch with its error."""
    n = len(times)
    log_times = np.array(times, dtype=np.int64)
    errors: list[tuple[int, int, InputError]] = []
    decoded: dict[str, list[Any]] = {}
    for topic in frame_topics:
        items = per_topic[topic]
        if len(items) != n or any(t != u for (t, _), u in zip(items, times)):
            j, order, error = _misgrouped(items, times, start, topic, path)
            errors.append((j, order, error))
            items = items[:j]
        message_type = _TYPES[topic]
        try:
            decoded[topic] = [message_type.FromString(data) for _, data in items]
        except (DecodeError, ValueError, RuntimeError):
            ok: list[Any] = []
            for j, (_, data) in enumerate(items):
                failed = _capture(_decode, message_type, data, topic, path)
                if failed is not None:
                    errors.append((j, _ORDER[topic], failed))
                    break
                ok.append(message_type.FromString(data))
            decoded[topic] = ok
    kps = decoded[S.TOPIC_KEYPOINTS]
    stamps = _frame_check(kps, log_times, start, 1, S.TOPIC_KEYPOINTS, path, errors)
    keypoints, _ = _stack_arrays([m.keypoints for m in kps], (21, 3), S.TOPIC_KEYPOINTS, start, 2, path, errors)
    conf = keypoints[:, :, 2]
    with np.errstate(invalid="ignore"):
        far = ~(np.abs(keypoints[:, :, :2]) < MAX_PIXELS).all(axis=2)  # NaN too
    wrong = ~(np.isfinite(conf) & (conf >= 0) & (conf <= 1)) | ((conf > 0) & far)
    rows = np.flatnonzero(wrong.any(axis=1))
    if rows.size:
        j = int(rows[0])
        errors.append((j, 3, _capture(_check_keypoints, keypoints[j], start + j, path)))  # type: ignore[arg-type]
    batch = _Batch(start=start, timestamps=stamps[: len(keypoints)], keypoints=keypoints)
    if S.TOPIC_POSE in decoded:
        poses = decoded[S.TOPIC_POSE]
        _frame_check(poses, log_times, start, 5, S.TOPIC_POSE, path, errors)
        batch.has_pose = np.array([m.HasField("pose") for m in poses], dtype=bool)
        with_pose = np.flatnonzero(batch.has_pose)
        stacked, _ = _stack_arrays([poses[j].pose for j in with_pose], (27,), S.TOPIC_POSE, start, 6, path, errors,
                                   rows=with_pose)
        batch.pose = np.zeros((len(poses), 27), dtype=stacked.dtype)
        batch.pose[with_pose[: len(stacked)]] = stacked
        _finite_rows(stacked, S.TOPIC_POSE, "ground-truth pose", with_pose, start, 6, path, errors)
        batch.has_fit_residual = np.array([m.HasField("fit_residual") for m in poses], dtype=bool)
        batch.fit_residual = np.array([m.fit_residual for m in poses], dtype=np.float64)
    if S.TOPIC_JOINTS in decoded:
        batch.joints = _stack_joints(decoded[S.TOPIC_JOINTS], start, path, errors)
        _finite_rows(batch.joints, S.TOPIC_JOINTS, "ground-truth joints", None, start, 8, path, errors)
    if S.TOPIC_LABEL in decoded:
        labels = decoded[S.TOPIC_LABEL]
        _frame_check(labels, log_times, start, 10, S.TOPIC_LABEL, path, errors)
        batch.label = [m.label if m.HasField("label") else None for m in labels]
        batch.has_phase = np.array([m.HasField("phase") for m in labels], dtype=bool)
        batch.phase = np.array([m.phase for m in labels], dtype=np.float64)
        with np.errstate(invalid="ignore"):
            bad_phase = batch.has_phase & ~(np.isnan(batch.phase) | ((batch.phase >= 0) & (batch.phase <= 1)))
        unknown = [(j, label) for j, label in enumerate(batch.label) if label is not None and label not in allowed]
        if unknown:
            j, label = unknown[0]
            errors.append((j, 10, InputError(f"topic {S.TOPIC_LABEL}, frame {start + j}: label "
                                             f"{label[:60]!r} names no action the recording declares "
                                             f"({', '.join(sorted(allowed))[:120]})", path)))
        if bad_phase.any():
            j = int(np.argmax(bad_phase))
            errors.append((j, 10, InputError(f"topic {S.TOPIC_LABEL}, frame {start + j}: phase "
                                             f"{float(batch.phase[j])!r}, expected [0, 1] or NaN", path)))
    if S.TOPIC_IMAGE in decoded:
        batch.image = [m.data for m in decoded[S.TOPIC_IMAGE]]
    if errors:
        j, _, error = min(errors, key=lambda e: (e[0], e[1]))
        batch.error = error
        n = j
    return _truncated(batch, n)


def _finite_rows(values: np.ndarray, topic: str, what: str, rows: np.ndarray | None, start: int, order: int,
                 path: Path, errors: list[tuple[int, int, InputError]]) -> None:
    """The first frame whose ``values`` (k, ...) are not all finite is an error (``rows``: their frames)."""
    if not values.size:
        return
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        j = int(rows[k]) if rows is not None else k
        errors.append((j, order, InputError(f"topic {topic}, frame {start + j}: {what} holds NaN or infinite "
                                            "values", path)))


def _misgrouped(items: list[tuple[int, bytes]], times: list[int], start: int, topic: str, path: Path
                ) -> tuple[int, int, InputError]:
    """Where a topic's log times first part from the frames' (one message per frame): a second message at
    a frame's time, or a frame without one."""
    for j, u in enumerate(times):
        if j >= len(items) or items[j][0] > u:
            return j, _MISSING, InputError(f"frame {start + j} (log time {u}) has no message on {topic}", path)
        if items[j][0] < u:  # items[j] shares frame j - 1's time
            return j - 1, _DUPLICATE, InputError(f"topic {topic} has two messages at log time {items[j][0]}", path)
    j = len(times) - 1  # more messages than frames: the extra one repeats the last frame's time
    return j, _DUPLICATE, InputError(f"topic {topic} has two messages at log time {times[j]}", path)


def _truncated(batch: _Batch, n: int) -> _Batch:
    """The batch's first ``n`` frames."""
    def cut(value: Any) -> Any:
        return None if value is None else value[:n]

    return _Batch(start=batch.start, timestamps=batch.timestamps[:n], keypoints=batch.keypoints[:n],
                  pose=cut(batch.pose), has_pose=cut(batch.has_pose), fit_residual=cut(batch.fit_residual),
                  has_fit_residual=cut(batch.has_fit_residual), joints=cut(batch.joints), label=cut(batch.label),
                  phase=cut(batch.phase), has_phase=cut(batch.has_phase), image=cut(batch.image), error=batch.error)


def _frame_check(messages: list[Any], log_times: np.ndarray, start: int, order: int, topic: str, path: Path,
                 errors: list[tuple[int, int, InputError]]) -> np.ndarray:
    """Each message names its frame and the frame's log time (``_check_frame``, all at once); their timestamps."""
    n = len(messages)
    ids = np.fromiter((m.frame for m in messages), dtype=np.int64, count=n)
    stamps = np.fromiter((m.timestamp_ns for m in messages), dtype=np.int64, count=n)
    bad = np.flatnonzero((ids != start + np.arange(n)) | (stamps != log_times[:n]))
    if bad.size:
        j = int(bad[0])
        errors.append((j, order, _capture(_check_frame, messages[j], start + j, int(log_times[j]), topic, path)))  # type: ignore[arg-type]
    return stamps


def _stack_arrays(arrays: list[pb.Array], shape: tuple[int, ...], topic: str, start: int, order: int, path: Path,
                  errors: list[tuple[int, int, InputError]], rows: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """(k, *shape) from k ``Array`` messages of one dtype (``_array``'s checks); stops at the first bad one."""
    k = len(arrays)
    if k == 0:
        return np.empty((0, *shape), dtype=np.float64), 0
    first = arrays[0].dtype
    dims = list(shape)
    good = k
    if first in ALLOWED_DTYPES:
        nbytes = math.prod(shape) * np.dtype(first).itemsize
        for j, a in enumerate(arrays):
            if a.dtype != first or len(a.data) != nbytes or a.shape != dims:
                good = j
                break
    else:
        good = 0
    if good < k:
        frame = int(rows[good]) if rows is not None else good
        error = _capture(_array, arrays[good], shape, topic, start + frame, path)
        if error is None:
            error = InputError(f"topic {topic}, frame {start + frame}: array has dtype {arrays[good].dtype}, "
                               f"frame {start} has {first}", path)
        errors.append((frame, order, error))
        if good == 0:
            return np.empty((0, *shape), dtype=np.float64), 0
    data = b"".join(a.data for a in arrays[:good])
    return np.frombuffer(data, dtype=np.dtype(first)).reshape(good, *shape).copy(), good


def _stack_joints(clouds: list[Any], start: int, path: Path, errors: list[tuple[int, int, InputError]]) -> np.ndarray:
    """(k, 21, 3) joints from k ``PointCloud`` messages of one layout (``_joints``'s checks)."""
    k = len(clouds)
    if k == 0:
        return np.empty((0, 21, 3))
    error = _capture(_joints, clouds[0], start, path)
    if error is not None:
        errors.append((0, 8, error))
        return np.empty((0, 21, 3))
    ref = clouds[0]
    dtype = np.dtype("<f8") if ref.point_stride == 24 else np.dtype("<f4")
    nbytes = 63 * dtype.itemsize
    good = k
    for j, c in enumerate(clouds):
        if c.point_stride != ref.point_stride or len(c.data) != nbytes or c.fields != ref.fields:
            good = j
            break
    if good < k:
        error = _capture(_joints, clouds[good], start + good, path) or InputError(
            f"topic {S.TOPIC_JOINTS}, frame {start + good}: points of another layout than frame {start}'s", path)
        errors.append((good, 8, error))
    data = b"".join(c.data for c in clouds[:good])
    return np.frombuffer(data, dtype=dtype).reshape(good, 21, 3).copy()


def _sequence_info(metadata: Mapping[str, Mapping[str, str]], path: Path) -> SequenceInfo:
    sequence = metadata.get(S.METADATA_SEQUENCE, {})
    where = f"metadata record {S.METADATA_SEQUENCE}"
    raw_executions = json_limits.loads(sequence.get("executions", "[]"), f"{where}: executions", path)
    raw_actions = json_limits.loads(sequence.get("actions", "[]"), f"{where}: actions", path)
    generator = json_limits.loads(metadata.get(S.METADATA_GENERATOR, {}).get("json", "{}"),
                                  f"metadata record {S.METADATA_GENERATOR}", path)
    if not isinstance(raw_actions, list) or not all(isinstance(a, str) for a in raw_actions):
        raise InputError(f"{where}: actions is not a JSON list of names", path)
    if not isinstance(raw_executions, list):
        raise InputError(f"{where}: executions is not a JSON list", path)
    executions = []
    for i, e in enumerate(raw_executions):
        if not (isinstance(e, dict) and isinstance(e.get("action"), str)
                and all(_is_int(e.get(key)) for key in ("start", "middle", "end"))):
            raise InputError(f"{where}: execution {i} is not an object with an action name and integer start, "
                             f"middle and end ({json.dumps(e, default=str)[:80]})", path)
        executions.append(Execution(e["action"], e["start"], e["middle"], e["end"]))
    actions = list(raw_actions)
    try:
        fps = float(sequence.get("fps", "30.0"))
    except ValueError as error:
        raise InputError(f"{where}: fps is not a number ({error})", path) from None
    if not isinstance(generator, dict):
        raise InputError(f"metadata record {S.METADATA_GENERATOR} does not hold a JSON object", path)
    hand_shape = sequence.get("hand_shape")
    if hand_shape is not None and hand_shape not in HAND_SHAPES:
        raise InputError(f"metadata record {S.METADATA_SEQUENCE}: hand_shape {hand_shape!r} is not one of "
                         f"{', '.join(HAND_SHAPES)}", path)
    wrist = sequence.get("wrist")
    if wrist is not None and wrist not in WRISTS:
        raise InputError(f"metadata record {S.METADATA_SEQUENCE}: wrist {wrist!r} is not one of {', '.join(WRISTS)}",
                         path)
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
        wrist=wrist,
    )


def _decode(message_type: Any, data: bytes, topic: str, path: Path) -> Any:
    try:
        return message_type.FromString(data)
    except (DecodeError, ValueError, RuntimeError) as error:
        raise InputError(f"topic {topic}: message does not decode as {message_type.DESCRIPTOR.full_name} ({error})",
                         path) from None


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


def _check_keypoints(keypoints: np.ndarray, index: int, path: Path, topic: str = S.TOPIC_KEYPOINTS) -> None:
    """Confidences finite and in [0, 1]; (u, v) finite where the confidence is above 0."""
    conf = keypoints[:, 2]
    bad = ~(np.isfinite(conf) & (conf >= 0) & (conf <= 1))
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(
            f"topic {topic}, frame {index}: keypoint {k} has confidence {float(conf[k])!r}, expected [0, 1]",
            path,
        )
    with np.errstate(invalid="ignore"):
        bad = (conf > 0) & ~(np.abs(keypoints[:, :2]) < MAX_PIXELS).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        finite = bool(np.isfinite(keypoints[k, :2]).all())
        raise InputError(
            f"topic {topic}, frame {index}: visible keypoint {k} has "
            f"{'a position beyond ' + format(MAX_PIXELS, 'g') + ' px' if finite else 'non-finite position'}"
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

