"""Outputs that are either complete or absent: checked path, temporary file, checked, then put in place.

``atomic_path`` yields a temporary path beside the output. When the block ends without error the
temporary file is checked (it exists, and the caller's ``check`` finds it complete: a Rerun file
whose sink failed on a full disk is cut short without telling anyone), synced to disk, and put
in place:

- without ``overwrite``: linked to the final name, which fails if a file appeared there since
  the command started (another run with the same ``--out``): that file is never replaced, and
  the error says so. Where the file system has no hard links, ``renameat2(RENAME_NOREPLACE)``
  does the same; failing both, a check and a rename.
- with ``overwrite`` (``--force``): renamed over the final name.

On any error, Ctrl-C or SIGTERM (``common.signals`` turns it into an exception) the
temporary file is removed and the output left as it was. A read-only or full disk is one
``InputError`` naming the output. Temporary names are ``.NAME.PID.HEX.tmp``: hidden, unique per
process and call, and ``recorder dataset status`` names those a killed process left behind
(``TEMP_PATTERN``; ``recorder dataset clean`` removes them).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import re
import secrets
import stat
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from handreplay.common.errors import InputError
from handreplay.common.inputs import file_kind

TEMP_PATTERN = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.(?P<token>[0-9a-f]{8})\.tmp$")
"""Names of ``atomic_path``'s temporary files: ``.NAME.PID.HEX.tmp``."""


def temp_path(path: Path) -> Path:
    """A fresh temporary name beside ``path`` (``TEMP_PATTERN``)."""
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


_TEMP_EXTRA = len(".") + len(".") + 7 + len(".") + 8 + len(".tmp")
"""What ``temp_path`` adds to a name, at most (Linux pids have at most 7 digits)."""


def _check_output_kind(path: Path, what: str) -> None:
    """The output policy: an output is a regular file or absent (a dangling link counts as
    absent: the rename replaces the link, never its target). A directory, FIFO, socket or device,
    or a link to one, is refused whatever ``--force`` says: replacing it is never ours to do."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return
    except OSError as error:
        if error.errno == errno.ENAMETOOLONG:
            return  # reported by _check_name_limits
        if error.errno == errno.ELOOP:
            raise InputError(f"cannot use as an output: {error.strerror}", path) from None
        return  # a parent that is a file, a folder we may not search: the checks below report it
    if not stat.S_ISREG(mode):
        link = " (a symbolic link to it)" if path.is_symlink() else ""
        raise InputError(f"is {file_kind(mode)}{link}, not a regular file: refused as the {what} output "
                         "(even with --force, only regular files are replaced)", path)


def _name_limits(folder: Path) -> tuple[int, int]:
    """(PC_NAME_MAX, PC_PATH_MAX) of ``folder``'s file system, in bytes; POSIX minimums of Linux where unknown."""
    limits = []
    for name, default in (("PC_NAME_MAX", 255), ("PC_PATH_MAX", 4096)):
        try:
            value = os.pathconf(folder, name)
        except (OSError, ValueError):
            value = -1
        limits.append(value if value and value > 0 else default)
    return limits[0], limits[1]


def _check_name_limits(path: Path, parent: Path, what: str) -> None:
    """``path`` and its temporary name (``temp_path``) fit the file system's name and path
    limits, so that a long ``--out`` fails before anything is computed, not at the rename."""
    name_max, path_max = _name_limits(parent)
    name = len(os.fsencode(path.name))
    if name + _TEMP_EXTRA > name_max:
        raise InputError(f"the {what} name is too long: {name} bytes, at most {name_max - _TEMP_EXTRA} here "
                         f"(the file system allows {name_max} and the temporary name adds {_TEMP_EXTRA})",
                         path)
    full = len(os.fsencode(os.path.abspath(path))) + _TEMP_EXTRA
    if full >= path_max:
        raise InputError(f"the {what} path is too long: {full - _TEMP_EXTRA} bytes, at most "
                         f"{path_max - 1 - _TEMP_EXTRA} here (with the temporary name's {_TEMP_EXTRA})", path)


def write_problem(error: OSError) -> str:
    """An ``OSError`` of a write as the words a user needs (full disk, read-only file system, ...)."""
    if error.errno == errno.ENOSPC:
        return "cannot write: no space left on the device (disk full)"
    if error.errno == errno.EROFS:
        return "cannot write: read-only file system"
    if error.errno == errno.EDQUOT:
        return "cannot write: disk quota exceeded"
    return f"cannot write: {error.strerror or error}"


@contextmanager
def write_errors(path: str | os.PathLike[str]) -> Iterator[None]:
    """Turn ``OSError``s of the enclosed writes into one ``InputError`` naming the output ``path``.

    Only for blocks that write (an input's read errors must keep naming the input)."""
    try:
        yield
    except OSError as error:
        raise InputError(write_problem(error), path) from None


def check_output(
    path: str | os.PathLike[str],
    *,
    overwrite: bool,
    what: str = "file",
    inputs: Iterable[str | os.PathLike[str]] = (),
) -> Path:
    """The output ``path``, or ``InputError`` when it is a folder, exists (without ``overwrite``),
    lies in a folder that does not exist or cannot be written, is one of ``inputs`` (even with
    ``overwrite``), is not a regular file (``_check_output_kind``: a device, FIFO, socket or
    folder, even with ``overwrite``), or has a name or path too long for its file system
    (``_check_name_limits``, the temporary name included).

    Every writer checks its outputs here, before it computes anything."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    _check_name_limits(path, parent, what)
    _check_output_kind(path, what)
    for source in inputs:
        if _same_file(path, Path(source)):
            named = "" if Path(source) == path else f" {source}"
            raise InputError(f"output is the input file{named} (choose another output)", path)
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise InputError("output exists already (use --force to overwrite)", path)
    if not parent.is_dir():
        problem = f"{parent} is a file, not a directory" if parent.exists() else f"directory {parent} does not exist"
        raise InputError(problem, path)
    if not os.access(parent, os.W_OK):
        readonly = _read_only(parent)
        raise InputError(f"cannot write: {'read-only file system' if readonly else f'directory {parent} is not writable'}",
                         path)
    return path


def make_folder(path: str | os.PathLike[str], what: str = "output folder") -> Path:
    """Create the folder ``path`` and its parents, or raise ``InputError`` naming it: a file of that
    name (or a file where a parent should be), or a folder that cannot be made (read-only, full)."""
    path = Path(path)
    for part in (path, *path.parents):
        if part.exists():
            if not part.is_dir():
                problem = f"is a file, not a folder (the {what})"
                raise InputError(problem if part == path else f"{part} {problem}", path)
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        problem = write_problem(error).removeprefix("cannot write: ")
        raise InputError(f"cannot create the {what}: {problem}", path) from None
    return path


def _read_only(folder: Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def _same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file (through links and relative paths)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


class OutputGroup:
    """Outputs that appear together or not at all (a run file and its Rerun file).

    Give the same group to several ``atomic_path``s: each checks and syncs its temporary file
    when its block ends, and when the last one ends the group puts them all in place. If any
    block fails, or any placement does (a file appeared at one of the names), none is left: the
    names placed so far are taken back (they were new names, made by this group).
    """

    def __init__(self) -> None:
        self._open = 0
        self._failed = False
        self._ready: list[tuple[Path, Path, bool]] = []

    def _enter(self) -> None:
        self._open += 1

    def _exit(self, item: tuple[Path, Path, bool] | None) -> None:
        """A member's block ended: ``item`` = (tmp, path, overwrite) when it succeeded, None when it failed."""
        self._open -= 1
        if item is None:
            self._failed = True
        else:
            self._ready.append(item)
        if self._open:
            return
        ready, self._ready = self._ready, []
        try:
            if not self._failed:
                placed: list[Path] = []
                try:
                    for tmp, path, overwrite in ready:
                        _place(tmp, path, overwrite)
                        if not overwrite:
                            placed.append(path)
                except BaseException:
                    for path in placed:  # names this group made: never another command's file
                        _remove(path)
                    raise
        finally:
            for tmp, _path, _overwrite in ready:
                _remove(tmp)


@contextmanager
def atomic_path(
    path: str | os.PathLike[str],
    *,
    overwrite: bool,
    what: str = "file",
    inputs: Iterable[str | os.PathLike[str]] = (),
    check: Callable[[Path], str | None] | None = None,
    group: OutputGroup | None = None,
) -> Iterator[Path]:
    """Yield a fresh temporary path beside ``path``; on success it becomes ``path`` (see the module docstring).

    ``check(tmp)`` returns None when the finished temporary file is complete, else what is
    wrong with it. With ``group``, the placement waits for the group's other outputs (``OutputGroup``).
    Only the checks, the sync and the final placement become "cannot write" ``InputError``s here:
    errors raised inside the ``with`` block (e.g. reading an input) pass through unchanged (wrap
    the block's writes in ``write_errors``).
    """
    path = check_output(path, overwrite=overwrite, what=what, inputs=inputs)
    tmp = temp_path(path)
    if group is not None:
        group._enter()
    done: tuple[Path, Path, bool] | None = None
    try:
        yield tmp
        if not tmp.exists():
            raise RuntimeError(f"nothing was written to {tmp}")
        problem = check(tmp) if check is not None else None
        if problem is not None:
            if disk_full(path.parent):
                problem += "; no space left on the device (disk full)"
            raise InputError(f"cannot write: {problem}; the output was not written", path)
        try:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        except OSError as error:
            raise InputError(write_problem(error), path) from None
        done = (tmp, path, overwrite)
        if group is None:
            _place(tmp, path, overwrite)
    finally:
        if group is None or done is None:
            _remove(tmp)  # a ready member of a group waits for the group to place or remove it
        if group is not None:
            group._exit(done)  # places the group's outputs when this is the last to end


def _place(tmp: Path, path: Path, overwrite: bool) -> None:
    """``tmp`` becomes ``path``: replacing it (``overwrite``), else only if no file has that name."""
    try:
        if overwrite:
            os.replace(tmp, path)
        else:
            _place_new(tmp, path)
        _sync_folder(path.parent)
    except FileExistsError:
        raise InputError("a file appeared at the output path while this command ran (another command "
                         "writing the same output?); it was not replaced (use --force to replace it)",
                         path) from None
    except OSError as error:
        raise InputError(write_problem(error), path) from None


def write_file(path: str | os.PathLike[str], data: bytes, *, overwrite: bool, what: str = "file",
               inputs: Iterable[str | os.PathLike[str]] = ()) -> None:
    """Write ``data`` to ``path`` through ``atomic_path``; a full or read-only disk is one ``InputError``."""
    with atomic_path(path, overwrite=overwrite, what=what, inputs=inputs) as tmp, write_errors(path):
        tmp.write_bytes(data)


def _place_new(tmp: Path, path: Path) -> None:
    """Give ``tmp`` the name ``path`` unless a file has it: ``FileExistsError`` then, and ``path`` is untouched."""
    try:
        os.link(tmp, path)  # fails if path exists: a rename that cannot replace
    except FileExistsError:
        raise
    except OSError as error:
        if error.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EMLINK, errno.ENOSYS):
            raise
        if not _renameat2_noreplace(tmp, path):
            if path.exists() or path.is_symlink():
                raise FileExistsError(errno.EEXIST, "exists", str(path)) from None
            os.replace(tmp, path)  # no link, no renameat2: a check and a rename is the best there is
        return
    _remove(tmp)


_RENAME_NOREPLACE = 1
_AT_FDCWD = -100


def _renameat2_noreplace(src: Path, dst: Path) -> bool:
    """``renameat2(src, dst, RENAME_NOREPLACE)`` (Linux); False where the call does not exist."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), _RENAME_NOREPLACE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL):
        return False
    raise OSError(code, os.strerror(code), str(dst))


def _sync_folder(folder: Path) -> None:
    """Make the new name durable (best effort: some file systems cannot open a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def disk_full(folder: Path) -> bool:
    """Whether the file system holding ``folder`` has no block left for us (a write error's likely cause)."""
    try:
        return os.statvfs(folder).f_bavail == 0
    except OSError:
        return False


def _remove(tmp: Path) -> None:
    """Remove a temporary file if it is there; never raises (cleanup must not hide the real error;
    ``Path.unlink(missing_ok=True)`` still raises EROFS on a read-only file system)."""
    try:
        os.unlink(tmp)
    except OSError:
        pass
