"""Numpy arrays to and from ``handreplay.v1.Array`` (little-endian bytes, shape, dtype)."""

from __future__ import annotations

import math

import numpy as np

from handreplay.schemas.v1 import handreplay_pb2 as pb

ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<i4", "<i8", "<u4", "<u8", "|u1", "|i1", "|b1", "<f2", "<i2", "<u2"})
"""dtype strings an ``Array`` may carry: fixed-size numbers, always little-endian."""
_NAMES = {np.dtype(name): name for name in ALLOWED_DTYPES}
"""The allowed dtypes (little-endian, or byte order not applicable) by dtype: their ``dtype.str``."""


def encode_array(array: np.ndarray, out: pb.Array | None = None) -> pb.Array:
    """Store ``array`` as C-order little-endian bytes; big-endian input is byte-swapped."""
    array = np.asarray(array)
    name = _NAMES.get(array.dtype)  # a dict look-up: dtype.str builds its string anew each time (issue 26)
    if name is None:
        dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
        if dtype.str not in ALLOWED_DTYPES:
            raise ValueError(f"cannot store an array of dtype {array.dtype} (allowed: {sorted(ALLOWED_DTYPES)})")
        name = dtype.str
    message = pb.Array() if out is None else out
    message.shape[:] = array.shape
    message.dtype = name
    message.data = np.ascontiguousarray(array, dtype=name).tobytes()
    return message


def decode_array(message: pb.Array, *, copy: bool = True) -> np.ndarray:
    """The array an ``Array`` message holds; ``ValueError`` when dtype or size do not fit."""
    if message.dtype not in ALLOWED_DTYPES:
        raise ValueError(f"unsupported array dtype {message.dtype!r}")
    dtype = np.dtype(message.dtype)
    shape = tuple(int(n) for n in message.shape)
    expected = math.prod(shape) * dtype.itemsize
    if len(message.data) != expected:
        raise ValueError(f"array of shape {shape} and dtype {message.dtype} needs {expected} bytes, has {len(message.data)}")
    array = np.frombuffer(message.data, dtype=dtype).reshape(shape)
    return array.copy() if copy else array
