"""Recordings in MCAP: the public API of ``formats.recording_writer`` and ``formats.recording_reader``.

``write_recording`` stores a :class:`~formats.recording.Recording` (atomic, byte-identical
for identical input); ``read_recording`` loads every array at once; :class:`RecordingReader`
streams frame by frame with one chunk in memory; ``recover_recording`` salvages the complete
frames of a damaged file. Topic contract: ``schemas/TOPICS.md``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from handreplay.formats.recording import Recording
from handreplay.formats.recording_reader import (
    Frame,
    RecordingReader,
    Recovered,
    TopicInfo,
    read_recording,
    recover_recording,
)
from handreplay.formats.recording_writer import DEFAULT_CHUNK_SIZE, LIBRARY, write_recording

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "LIBRARY",
    "Frame",
    "RecordingReader",
    "Recovered",
    "TopicInfo",
    "read_recording",
    "recording_equal",
    "recover_recording",
    "write_recording",
]


def recording_equal(a: Recording, b: Recording) -> bool:
    """Whether two recordings hold the same values, dtypes and None-ness (NaN equals NaN)."""

    def same(x: Any, y: Any) -> bool:
        if x is None or y is None:
            return x is None and y is None
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            return x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
        if isinstance(x, float) and isinstance(y, float):
            return x == y or (math.isnan(x) and math.isnan(y))
        return bool(x == y)

    fields = ("keypoints", "timestamps_ns", "poses", "joints", "labels", "phase", "fit_residual", "images")
    view_fields = ("keypoints", "timestamps_ns", "images")
    return (
        all(same(getattr(a, f), getattr(b, f)) for f in fields)
        and len(a.views) == len(b.views)
        and all(u.camera == v.camera and all(same(getattr(u, f), getattr(v, f)) for f in view_fields)
                for u, v in zip(a.views, b.views))
        and a.camera == b.camera
        and a.shape == b.shape
        and a.image_format == b.image_format
        and a.info == b.info
    )
