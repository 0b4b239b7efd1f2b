"""Errors a user can cause, reported as one line and exit code 2 by the CLIs."""

from __future__ import annotations

from pathlib import Path

EXIT_USER_ERROR = 2


class InputError(Exception):
    """A problem with a file or argument the user gave: names the file and what is wrong.

    The CLIs print ``str(error)`` on one line and exit with code 2, without a traceback.
    """

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.message = message
        super().__init__(f"{path}: {message}" if path is not None else message)
