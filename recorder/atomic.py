"""Outputs that are either complete or absent: checked path, temporary file, rename."""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from handreplay.recorder.errors import InputError


def check_output(
    path: str | os.PathLike[str],
    *,
    overwrite: bool,
    what: str = "file",
    inputs: Iterable[str | os.PathLike[str]] = (),
) -> Path:
    """The output ``path``, or ``InputError`` when it is a folder, exists (without ``overwrite``),
    lies in a folder that does not exist, or is one of ``inputs`` (even with ``overwrite``)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"is a directory, expected a {what} path", path)
    for source in inputs:
        if _same_file(path, Path(source)):
            named = "" if Path(source) == path else f" {source}"
            raise InputError(f"output is the input file{named} (choose another output)", path)
    if path.exists() and not overwrite:
        raise InputError("output exists already (use --force to overwrite)", path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"directory {parent} does not exist", path)
    return path


def _same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file (through links and relative paths)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


@contextmanager
def atomic_path(
    path: str | os.PathLike[str],
    *,
    overwrite: bool,
    what: str = "file",
    inputs: Iterable[str | os.PathLike[str]] = (),
) -> Iterator[Path]:
    """Yield a fresh temporary path beside ``path``; on success it replaces ``path``.

    On any error the temporary file is removed and ``path`` is left as it was. The temporary
    name starts with a dot and is unique per process and call, so concurrent writers never meet.
    Only the final sync and rename become "cannot write" ``InputError``s: errors raised inside
    the ``with`` block (e.g. reading an input) pass through unchanged.
    """
    path = check_output(path, overwrite=overwrite, what=what, inputs=inputs)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        yield tmp
        if not tmp.exists():
            raise RuntimeError(f"nothing was written to {tmp}")
        try:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as error:
            raise InputError(f"cannot write: {error.strerror or error}", path) from None
    finally:
        tmp.unlink(missing_ok=True)
