"""Errors a user can cause, reported as one line and exit code 2 by the CLIs.

One place for what "this file is damaged" means, as the mcap library's ``exceptions.py`` is for
its reader: the MCAP layer (``common/mcap_file.py``) raises these and nothing else on bad
bytes, and it catches only the few library exceptions that a parse of a bounded record can
raise. A ``KeyError``, ``IndexError`` or ``MemoryError`` is never taken for a corrupt file: it
is a bug of ours and keeps its traceback.

::

    InputError                      a file or argument the user gave is wrong (exit 2)
    +-- NotRegularFileError         a FIFO, device or directory where a file was expected
    +-- SchemaMismatchError         a topic's embedded schema is not the one we decode with
    +-- DamagedFileError            the bytes are not a valid file of their format
        +-- NotMcapError            no MCAP magic
        +-- TruncatedError          the file ends early (no footer, no summary, cut record)
        +-- ChecksumError           a CRC does not match
        +-- CorruptRecordError      a record does not parse, or its lengths or offsets disagree
        +-- DeclaredSizeError       a declared size exceeds the file's real size or a documented cap
"""

from __future__ import annotations

import os
from pathlib import Path

EXIT_USER_ERROR = 2
MAX_MESSAGE_CHARS = 400
"""An error is one line: longer details (a list of 200k names) are cut here, with a count."""


def one_line(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``text`` on one line (newlines become ``; ``), at most ``limit`` characters."""
    flat = "; ".join(part.strip() for part in str(text).splitlines() if part.strip())
    if len(flat) <= limit:
        return flat
    return flat[: limit - 40] + f"... ({len(flat) - limit + 40} more characters)"


class InputError(Exception):
    """A problem with a file or argument the user gave: names the file and what is wrong.

    The CLIs print ``str(error)`` on one line and exit with code 2, without a traceback; the
    message is flattened to one line and capped at ``MAX_MESSAGE_CHARS``.
    """

    def __init__(self, message: str, path: str | os.PathLike[str] | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.message = one_line(message)
        super().__init__(f"{path}: {self.message}" if path is not None else self.message)


class NotRegularFileError(InputError):
    """The input is a FIFO, socket, device or directory: refused at once, never read (it could block)."""


class SchemaMismatchError(InputError):
    """A topic's schema has our name but other content: decoding by ours would misread it."""


class DamagedFileError(InputError):
    """The file's bytes are not a valid instance of its format (corrupt, cut, forged)."""

    def __init__(self, message: str, path: str | os.PathLike[str] | None = None, *, offset: int | None = None) -> None:
        self.offset = offset
        """Byte offset of the damage, where known."""
        super().__init__(message if offset is None else f"{message} (at byte {offset})", path)


class NotMcapError(DamagedFileError):
    """The file does not start (or end) with the MCAP magic bytes."""


class TruncatedError(DamagedFileError):
    """The file ends before its format says it should: no footer, no summary, a cut record."""


class ChecksumError(DamagedFileError):
    """A CRC stored in the file does not match the bytes it covers."""


class CorruptRecordError(DamagedFileError):
    """A record that does not parse, or whose lengths or offsets disagree with the file."""


class DeclaredSizeError(DamagedFileError):
    """A size the file declares (frames, chunk bytes, array elements) exceeds its real size or a cap."""
