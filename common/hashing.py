"""File digests: the sha256 that lineage records, dataset versions and run ids name inputs by."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable

from handreplay.common.errors import InputError
from handreplay.common.inputs import open_input

HASH_BLOCK = 1 << 20
"""Bytes per read when hashing: large enough that the syscalls cost nothing next to sha256."""


def sha256_file(path: str | os.PathLike[str], progress: Callable[[int], object] | None = None) -> str:
    """Hex sha256 of a file's bytes, read in ``HASH_BLOCK`` blocks (``progress(n)`` after each)."""
    digest = hashlib.sha256()
    buffer = bytearray(HASH_BLOCK)
    view = memoryview(buffer)
    try:
        with open_input(path) as f:
            while n := f.readinto(buffer):  # type: ignore[attr-defined]
                digest.update(view[:n])
                if progress is not None:
                    progress(n)
    except OSError as error:
        raise InputError(f"cannot read: {error.strerror or error}", path) from None
    return digest.hexdigest()
