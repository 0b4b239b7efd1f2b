"""JSON from files, with caps on nesting depth and size: the one place every reader of JSON metadata goes through.

Python's ``json`` parses nested arrays and objects recursively: ``[[[[...]]]]`` 100 000 deep
raises ``RecursionError`` (or overflows the C stack), and a metadata record of a gigabyte is a
memory bomb. :func:`loads` measures the depth without recursing (strings stripped, brackets
counted) and refuses, as an ``InputError`` naming the file and what was read, a text deeper
than ``MAX_DEPTH`` or longer than ``MAX_BYTES`` before it parses anything; then every parse
error is an ``InputError`` too. Our own metadata is at most 6 levels deep.
"""

from __future__ import annotations

import json
import os
import re
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.common.inputs import open_input

MAX_DEPTH = 64
"""Most nested arrays/objects a JSON text may have (ours: at most 6)."""
MAX_BYTES = 64 << 20
"""Largest JSON text read (64 MiB: a manifest of 10^5 recordings is ~20 MB)."""

_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_OPEN = np.zeros(256, dtype=np.int8)
_OPEN[[ord("["), ord("{")]] = 1
_OPEN[[ord("]"), ord("}")]] = -1


def depth(text: str | bytes) -> int:
    """The deepest nesting of arrays and objects in a JSON text (brackets inside strings do not count)."""
    data = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else bytes(text)
    if b"[" not in data and b"{" not in data:
        return 0
    if b'"' in data:
        data = _STRING.sub(b'""', data)
    steps = _OPEN[np.frombuffer(data, dtype=np.uint8)]
    steps = steps[steps != 0]
    return int(np.cumsum(steps, dtype=np.int64).max(initial=0))


def check(text: str | bytes, what: str, path: str | os.PathLike[str] | None) -> None:
    """``InputError`` naming ``path`` and ``what`` when ``text`` is larger than ``MAX_BYTES`` or deeper than ``MAX_DEPTH``."""
    size = len(text.encode("utf-8", "surrogatepass")) if isinstance(text, str) and len(text) * 4 > MAX_BYTES \
        else len(text)
    _check_size(size, what, path)
    levels = depth(text)
    if levels > MAX_DEPTH:
        raise InputError(f"{what} is JSON nested {levels} levels deep, above the cap of {MAX_DEPTH} "
                         "(common.json_limits.MAX_DEPTH)", path)


def _check_size(size: int, what: str, path: str | os.PathLike[str] | None) -> None:
    if size > MAX_BYTES:
        raise InputError(f"{what} is {size / 2**20:.1f} MiB of JSON, above the cap of {MAX_BYTES >> 20} MiB "
                         "(common.json_limits.MAX_BYTES)", path)


def loads(text: str | bytes, what: str, path: str | os.PathLike[str] | None, **kwargs: Any) -> Any:
    """``json.loads(text)`` within the caps; any problem is an ``InputError`` naming ``path`` and ``what``.

    ``kwargs`` go to ``json.loads`` (``parse_constant``, ...)."""
    check(text, what, path)
    try:
        return json.loads(text, **kwargs)
    except (ValueError, RecursionError) as error:  # JSONDecodeError, UnicodeDecodeError, huge int literals
        raise InputError(f"{what} is not valid JSON ({type(error).__name__}: {error})", path) from None


def loads_object(text: str | bytes, what: str, path: str | os.PathLike[str] | None) -> dict[str, Any]:
    """:func:`loads` of a text that must hold a JSON object."""
    value = loads(text, what, path)
    if not isinstance(value, dict):
        raise InputError(f"{what} is not a JSON object (a {type(value).__name__})", path)
    return value


def load_file(path: str | os.PathLike[str], what: str, **kwargs: Any) -> Any:
    """:func:`loads` of the file at ``path`` (a JSON file a user gives: an OpenPose frame, a calibration).

    Opened through ``common.inputs`` (a FIFO or device is refused, never read); a file over
    ``MAX_BYTES`` is refused by its size before a byte is read, and at most one byte over the
    cap is ever read (a file that grows meanwhile)."""
    with open_input(path, what) as f:
        _check_size(os.fstat(f.fileno()).st_size, what, path)
        try:
            data = f.read(MAX_BYTES + 1)
        except OSError as error:
            raise InputError(f"cannot read: {error.strerror or error}", path) from None
    return loads(data, what, path, **kwargs)
