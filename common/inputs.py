"""Input files: regular files only, opened without ever blocking.

Every reader of a user's file opens it here. A FIFO, socket, character device or directory
given as an input is refused at once (``NotRegularFileError``): opening a FIFO for reading
blocks until a writer appears, and reading ``/dev/zero`` never ends. The file is opened with
``O_NONBLOCK`` (so that a FIFO cannot block the ``open`` itself), checked with ``fstat`` on
the open descriptor (so that nothing can swap the path between check and use), then switched
back to blocking reads.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

from handreplay.common.errors import InputError, NotRegularFileError


def file_kind(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, in words (a FIFO, a device, ...)."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def open_input(path: str | os.PathLike[str], what: str = "file") -> BinaryIO:
    """``path`` opened for binary reading; ``InputError`` (one line) when it cannot be.

    Missing: "no such file"; a FIFO, socket, device or directory: ``NotRegularFileError``
    ("is a FIFO ..., expected a regular WHAT"), without reading a byte or waiting.
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except IsADirectoryError:
        raise NotRegularFileError(f"is a directory, expected a {what}", path) from None
    except OSError as error:
        raise InputError(f"cannot open: {error.strerror or error}", path) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise NotRegularFileError(f"is {file_kind(mode)}, expected a regular {what}", path)
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def check_regular(path: str | os.PathLike[str], what: str = "file") -> Path:
    """``path`` when it names a regular file (following links), else ``InputError`` at once."""
    open_input(path, what).close()
    return Path(path)
