"""Deterministic ``.npz`` archives with a JSON metadata entry, and their safe loading.

The layout of the priors file and the shape-model file: a zip archive in numpy's ``.npz`` layout,
readable with ``numpy.load(path, allow_pickle=False)``; ``metadata`` is a 0-d unicode array holding
JSON. Members are written one by one with a fixed timestamp and permissions, in the given order, so
identical content gives identical bytes; files go through ``recorder.atomic`` (complete or absent).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.recorder.atomic import write_file
from handreplay.recorder.errors import InputError
from handreplay.recorder.npz_reader import NpzArchive

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def npz_bytes(metadata: dict[str, Any], arrays: Sequence[tuple[str, np.ndarray]]) -> bytes:
    """The archive's bytes: ``metadata`` as JSON (sorted keys, no NaN) first, then ``arrays`` in order."""
    members = [("metadata", np.array(json.dumps(metadata, sort_keys=True, allow_nan=False))), *arrays]
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for key, array in members:
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.create_system = 3
            info.external_attr = 0o644 << 16
            archive.writestr(info, member.getvalue(), compresslevel=6)
    return buffer.getvalue()


def write_npz(path: str | os.PathLike[str], data: bytes, *, what: str, overwrite: bool = False) -> None:
    """Write archive bytes atomically; ``InputError`` if ``path`` exists and not ``overwrite``, or cannot be written."""
    write_file(path, data, overwrite=overwrite, what=what)


def read_npz(path: str | os.PathLike[str], *, what: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(metadata, arrays) of an archive; every problem is an ``InputError`` naming the file and ``what`` it should be.

    Read through ``recorder.npz_reader.NpzArchive``: every member is checked (not encrypted, a known
    compression, a ``.npy`` header without objects, declared sizes within the caps and the archive)
    before a byte of it is read; nothing is unpickled."""
    path = Path(path)
    with NpzArchive(path, what=what) as archive:
        arrays = {key: archive[key] for key in archive}
    raw = arrays.pop("metadata", None)
    if raw is None or raw.shape != () or raw.dtype.kind != "U":
        raise InputError(f"not a {what} (no JSON metadata entry)", path)
    try:
        metadata = json.loads(str(raw))
    except json.JSONDecodeError as error:
        raise InputError(f"metadata is not valid JSON ({error})", path) from None
    if not isinstance(metadata, dict):
        raise InputError("metadata is not a JSON object", path)
    return metadata, arrays
