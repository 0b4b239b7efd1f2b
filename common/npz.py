"""The ``.npz`` container: deterministic archives with a JSON metadata entry, and reading one without trusting it.

Writing (``npz_bytes``, ``write_npz``): the layout of the priors file and the shape-model file, a
zip archive in numpy's ``.npz`` layout, readable with ``numpy.load(path, allow_pickle=False)``;
``metadata`` is a 0-d unicode array holding JSON. Members are written one by one with a fixed
timestamp and permissions, in the given order, so identical content gives identical bytes; files
go through ``common.atomic`` (complete or absent).

Reading (``NpzArchive``, ``read_npz``: priors, shape models, imported archives):

``numpy.load`` on a hostile archive raises whatever zipfile and the ``.npy`` parser raise
(``RuntimeError`` for an encrypted member, ``NotImplementedError`` for an unknown compression,
``MemoryError`` for a member declaring 10^13 float64s, ``AttributeError`` for a name without
``.npy``), and a 2 MB archive of deflated zeros expands to gigabytes. Here:

- only the members a caller names are read (``archive["metadata"]``), nothing else is touched;
- before any byte of a member's data is read: the member must exist as ``NAME.npy``, be stored
  or deflated and not encrypted; its ``.npy`` header must parse, hold no Python objects (no
  pickles), declare at most ``max_member_bytes`` and exactly the bytes the zip entry holds; and
  the archive's reads together stay within ``max_total_bytes``;
- the data is read through a bounded stream (``zipfile`` checks the member's CRC at its end).

Every problem is an ``InputError`` naming the file (``DamagedFileError`` or ``DeclaredSizeError``
for damage and forged sizes), one line.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
import zlib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from handreplay.common import json_limits
from handreplay.common.atomic import write_file
from handreplay.common.errors import DamagedFileError, DeclaredSizeError, InputError
from handreplay.common.inputs import open_input

MAX_MEMBER_BYTES = 64 << 20
"""Most bytes one member's array may declare (64 MiB; the largest priors array is a few MB)."""
MAX_TOTAL_BYTES = 256 << 20
"""Most bytes of arrays read from one archive in all."""
IMPORT_MEMBER_BYTES = 2 << 30
"""The importers' cap on one array of a dataset archive (2 GiB; DexYCB's joints are 18 MB)."""
MAX_HEADER_BYTES = 10_000
"""Most bytes of a ``.npy`` header (numpy's own default limit)."""
ZIP_MAGIC = b"PK\x03\x04"
"""How a zip archive (an .npz) starts: its first local file header."""
_LOCAL_HEADER = 30
"""Bytes of a zip local file header before its name."""
_NPY_MAGIC = b"\x93NUMPY"
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, ValueError)
"""What zipfile and numpy's ``.npy`` header parser raise on bytes they cannot read (checked before:
encryption, compression method, sizes); only ever caught around those calls."""


class NpzArchive(Mapping[str, np.ndarray]):
    """A read-only mapping ``key -> array`` over the ``KEY.npy`` members of an ``.npz`` file, read on access.

    Use as a context manager: the file stays open (one descriptor, opened by
    ``common.inputs.open_input``: regular files only) until the block ends.
    """

    def __init__(self, path: str | os.PathLike[str], *, what: str = "npz file",
                 max_member_bytes: int = MAX_MEMBER_BYTES, max_total_bytes: int = MAX_TOTAL_BYTES) -> None:
        """``what`` names the kind of file in messages ("priors file": "no such priors file")."""
        self.path = Path(path)
        self.max_member_bytes = max_member_bytes
        self.max_total_bytes = max_total_bytes
        self._read_bytes = 0
        self._cache: dict[str, np.ndarray] = {}
        if not self.path.exists() and not self.path.is_symlink():
            raise InputError(f"no such {what}", self.path)
        self._file: IO[bytes] = open_input(self.path, what)
        try:
            magic = self._file.read(len(_NPY_MAGIC))
            if magic.startswith(_NPY_MAGIC):
                raise InputError(f"not a {what} (a bare .npy array, expected an .npz archive)", self.path)
            if not magic.startswith(ZIP_MAGIC):  # np.load would take anything else for a pickle
                raise InputError(f"not a {what} (not a zip archive, as an .npz is)", self.path)
            self._size = os.fstat(self._file.fileno()).st_size
            self._file.seek(0)
            try:
                self._zip = zipfile.ZipFile(self._file)
            except _READ_ERRORS as error:
                raise DamagedFileError(f"not a readable {what} ({_detail(error)})", self.path) from None
            except OSError as error:
                raise InputError(f"cannot read ({_detail(error)})", self.path) from None
            self._members = {info.filename[: -len(".npy")]: info for info in self._zip.infolist()
                             if info.filename.endswith(".npy")}
        except BaseException:
            self._file.close()
            raise

    def __enter__(self) -> NpzArchive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._zip.close()
        self._file.close()

    # -- the mapping
    def __iter__(self) -> Iterator[str]:
        return iter(self._members)

    def __len__(self) -> int:
        return len(self._members)

    def __contains__(self, key: object) -> bool:
        return key in self._members

    @property
    def files(self) -> list[str]:
        """The member keys, as ``numpy.load``'s ``NpzFile.files``."""
        return list(self._members)

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._cache:
            self._cache[key] = self._read(key)
        return self._cache[key]

    # -- one member
    def _read(self, key: str) -> np.ndarray:
        info = self._members.get(key)
        if info is None:
            raise KeyError(key)
        where = f"member {info.filename[:80]!r}"
        if info.flag_bits & 0x1:
            raise InputError(f"{where} is encrypted", self.path)
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise InputError(f"{where} uses compression method {info.compress_type} (expected stored or "
                             "deflated)", self.path)
        if not 0 <= info.header_offset <= self._size - _LOCAL_HEADER or info.compress_size > self._size:
            raise DamagedFileError(f"{where}: the zip directory points outside the file", self.path)
        try:
            with self._zip.open(info) as member:
                dtype, shape, header_bytes = self._header(member, where)
                nbytes = math.prod(shape) * dtype.itemsize
                if nbytes > self.max_member_bytes:
                    raise DeclaredSizeError(f"{where} declares {nbytes} bytes of array (shape {_shape(shape)}), "
                                            f"above the cap of {self.max_member_bytes}", self.path)
                if nbytes + header_bytes != info.file_size:
                    raise DamagedFileError(f"{where}: its header declares {nbytes} bytes of data, the archive "
                                           f"holds {info.file_size - header_bytes}", self.path)
                if self._read_bytes + nbytes > self.max_total_bytes:
                    raise DeclaredSizeError(f"the archive's arrays exceed {self.max_total_bytes} bytes in all",
                                            self.path)
                data = member.read(nbytes)
                if len(data) != nbytes or member.read(1):
                    raise DamagedFileError(f"{where} holds {len(data)} bytes, its header declares {nbytes}", self.path)
        except _READ_ERRORS as error:
            raise DamagedFileError(f"{where} is not readable ({_detail(error)})", self.path) from None
        except OSError as error:  # the archive is the only file open here
            raise InputError(f"cannot read {where} ({_detail(error)})", self.path) from None
        self._read_bytes += nbytes
        return np.frombuffer(data, dtype=dtype).reshape(shape)

    def _header(self, member: IO[bytes], where: str) -> tuple[np.dtype, tuple[int, ...], int]:
        """(dtype, shape, bytes before the data) of a ``.npy`` stream, before any data is read."""
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(member, max_header_size=MAX_HEADER_BYTES)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(member, max_header_size=MAX_HEADER_BYTES)
        else:
            raise DamagedFileError(f"{where} has .npy format version {version}", self.path)
        if dtype.hasobject:
            raise InputError(f"{where} holds Python objects (a pickle): refused, never unpickled", self.path)
        if fortran:
            raise InputError(f"{where} is in Fortran order (expected C order)", self.path)
        if any(n < 0 for n in shape):
            raise DamagedFileError(f"{where} declares a negative dimension", self.path)
        header_bytes = member.tell() if member.seekable() else -1
        return dtype, tuple(int(n) for n in shape), header_bytes


def _shape(shape: tuple[int, ...]) -> str:
    text = " x ".join(str(n) for n in shape[:8])
    return text + (" x ..." if len(shape) > 8 else "")


def _detail(error: BaseException) -> str:
    text = str(error).strip().splitlines()[0] if str(error).strip() else ""
    return f"{type(error).__name__}: {text[:200]}" if text else type(error).__name__


# --- archives with a JSON metadata entry (priors, shape models) ------------------------------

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

    Read through ``common.npz.NpzArchive``: every member is checked (not encrypted, a known
    compression, a ``.npy`` header without objects, declared sizes within the caps and the archive)
    before a byte of it is read; nothing is unpickled."""
    path = Path(path)
    with NpzArchive(path, what=what) as archive:
        arrays = {key: archive[key] for key in archive}
    raw = arrays.pop("metadata", None)
    if raw is None or raw.shape != () or raw.dtype.kind != "U":
        raise InputError(f"not a {what} (no JSON metadata entry)", path)
    return json_limits.loads_object(str(raw), "metadata", path), arrays
