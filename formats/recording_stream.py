"""A recording written frame by frame as it is captured (``recorder live``), crash-safe chunk by chunk.

``RecordingStream`` writes the topics of ``schemas/TOPICS.md`` into an MCAP file as frames arrive:
the metadata records, calibration and hand shape first, then each frame's keypoints (with their
Foxglove annotations) and image. Chunks are small (``LIVE_CHUNK_SIZE``) and written straight to the
operating system (no buffer in this process), so a recorder killed at any moment (SIGKILL, a power
cut after the kernel wrote the pages) leaves a file whose every complete chunk ``replay recover``
restores (``formats.salvage``: the frames of the complete chunks, rebuilt as a valid recording).

The frame count is not known while recording: the stream's ``handreplay.recording`` record says
``n_frames`` 0, and ``recover_recording`` takes the frames it finds. A clean stop does not keep the
stream: ``recorder live`` writes the finished recording with ``write_recording`` (its true count and
the usual layout) and removes the stream.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

import handreplay.schemas as S
from handreplay.common.atomic import write_problem
from handreplay.common.errors import InputError
from handreplay.formats.recording import SequenceInfo
from handreplay.formats.recording_writer import (
    LIBRARY,
    _annotations_bytes,
    _shape_message,
    calibration_message,
    metadata_records,
    timestamp,
)
from handreplay.schemas.arrays import encode_array
from handreplay.schemas.messages import MESSAGE_TYPES
from handreplay.schemas.v1 import handreplay_pb2 as pb
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape

LIVE_CHUNK_SIZE = 64 << 10
"""Uncompressed bytes a chunk holds before it is written: a few frames with JPEG images, a few hundred
without; what a crash can lose at most."""


class RecordingStream:
    """An open stream: ``add`` each frame, then ``close`` (or let the process die: the chunks stay)."""

    def __init__(self, path: str | os.PathLike[str], *, camera: Camera, shape: HandShape, info: SequenceInfo,
                 images: bool, image_format: str = "jpeg", chunk_size: int = LIVE_CHUNK_SIZE) -> None:
        self.path = Path(path)
        self.frames = 0
        self._image_format = image_format
        try:
            self._file = open(self.path, "xb", buffering=0)  # unbuffered: a written chunk is the kernel's at once
        except FileExistsError:
            raise InputError("exists already (a stream of an earlier live recording? `replay recover` restores "
                             "it; remove it to start again)", self.path) from None
        except OSError as error:
            raise InputError(write_problem(error), self.path) from None
        self._writer = McapWriter(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                                  enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile=S.PROFILE, library=LIBRARY)
        topics = [S.TOPIC_CALIBRATION, S.TOPIC_SHAPE, S.TOPIC_KEYPOINTS, S.TOPIC_ANNOTATIONS]
        topics += [S.TOPIC_IMAGE] if images else []
        schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        for topic in topics:
            schema = S.RECORDING_TOPICS[topic].schema
            if schema not in schema_ids:
                schema_ids[schema] = self._writer.register_schema(
                    name=schema, encoding=S.SCHEMA_ENCODING,
                    data=build_file_descriptor_set(MESSAGE_TYPES[schema]).SerializeToString())
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=S.MESSAGE_ENCODING, schema_id=schema_ids[schema])
        for name, data in metadata_records(info, 0, image_format):
            self._writer.add_metadata(name, data)
        self._camera, self._shape = camera, shape

    def _add(self, topic: str, message: Any, ts: int, sequence: int) -> None:
        data = message if isinstance(message, bytes) else message.SerializeToString()
        self._writer.add_message(channel_id=self._channels[topic], log_time=ts, publish_time=ts, data=data,
                                 sequence=sequence)

    def add(self, timestamp_ns: int, keypoints: np.ndarray, image: bytes | None = None) -> None:
        """Frame ``self.frames``: (21, 3) keypoints (u, v, confidence) at ``timestamp_ns``, with its encoded image
        where the stream has images."""
        ts, i = int(timestamp_ns), self.frames
        try:
            if i == 0:
                self._add(S.TOPIC_CALIBRATION, calibration_message(self._camera, ts), ts, 0)
                self._add(S.TOPIC_SHAPE, _shape_message(self._shape), ts, 0)
            message = pb.Keypoints2D(frame=i, timestamp_ns=ts)
            kp = np.asarray(keypoints, dtype=np.float32)
            encode_array(kp, out=message.keypoints)
            self._add(S.TOPIC_KEYPOINTS, message, ts, i)
            self._add(S.TOPIC_ANNOTATIONS, _annotations_bytes(kp, ts), ts, i)
            if S.TOPIC_IMAGE in self._channels and image is not None:
                self._add(S.TOPIC_IMAGE, CompressedImage(timestamp=timestamp(ts), frame_id=S.CAMERA_FRAME_ID,
                                                         data=image, format=self._image_format), ts, i)
        except OSError as error:
            raise InputError(write_problem(error), self.path) from None
        self.frames += 1

    def close(self) -> None:
        """End the MCAP file properly (summary and footer) and close it."""
        try:
            self._writer.finish()
        except OSError as error:
            raise InputError(write_problem(error), self.path) from None
        finally:
            self._file.close()
