"""Versioned datasets of recordings: a text manifest, content-addressed versions, tags.

A dataset is a folder (its *root*) that holds a ``.handreplay/`` store. Its recordings are
the ``*.mcap`` files below the root, recursively, except hidden files and folders (names
starting with a dot: the store itself, temporary outputs) and paths matched by a glob
line of ``.handreplay/ignore``. Other files (``.npz`` priors, ``.rrd`` views) are not
part of it. Store layout, all small text files meant to be committed to git::

    .handreplay/
      HEAD               id of the current version (absent before the first commit)
      manifest.tsv       the manifest of HEAD: a commit shows up in git as changed lines
      versions/ID.json   one version record each (JSON, sorted keys)
      manifests/SHA.tsv  the manifest of each version, named by its sha256
      tags/NAME          the version id a tag names
      ignore             optional: glob patterns (one a line) of .mcap paths to leave out
      cache.tsv          (size, mtime_ns) and facts from the last scan; not for git
      .gitignore         keeps cache.tsv out of git

A manifest line is one recording, sorted by path, tab-separated: path (POSIX, relative to
the root), sha256, size in bytes, frames, subject, source, schema version and actions (a
JSON list); tab, newline and backslash in a field are written ``\\t``, ``\\n``, ``\\\\``.
The facts come from each file's summary and metadata (``RecordingReader``), not from
decoding its frames.

A version record names its parent version (``null`` for the first), the message, the
commit time (UTC; ``SOURCE_DATE_EPOCH`` sets it for reproducible stores), the sha256 of
its manifest, and the file count and bytes. Its id is the sha256 of the record file's
bytes, so an id names exactly one record, its manifest and, through the parent, its whole
history; records are never rewritten. The time is part of what is hashed: committing the
same files twice at different times gives two ids, as in git.

Scanning hashes in parallel threads (hashlib releases the GIL) with 1 MiB reads; a file
whose size and mtime_ns match ``cache.tsv`` is not re-read. ``verify`` always re-hashes.

API for lineage (``replay train`` and ``replay run``):

- ``find_dataset(path)``: the dataset whose root contains ``path`` (walking up), or None.
- ``claimed_version(recording)``: ``{"root", "version", "tag", "path", "sha256_expected"}``
  for a recording inside a dataset, or None outside one. ``version`` is HEAD's id when
  HEAD lists the recording (else None: added since, or never committed), ``tag`` the first
  tag (by name) on that version, ``path`` the path relative to the root, and
  ``sha256_expected`` the hash HEAD holds for it (None when ``version`` is None).
- ``check_membership(recording, sha256=None)``: ``(claimed_version(...), matches)``;
  ``matches`` is False only when the recording claims a version whose manifest holds
  another hash for it (the file changed since that version); True when it matches or
  claims no version.
"""

from __future__ import annotations

import fnmatch
import functools
import hashlib
import json
import os
import re
import time
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from handreplay.common.atomic import TEMP_PATTERN, write_errors, write_file
from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.common.progress import progress as progress_display

STORE = ".handreplay"
VERSION_FORMAT = "handreplay.dataset.version"
FORMAT_VERSION = 1
MANIFEST_HEADER = "# handreplay dataset manifest, format 1\n# path\tsha256\tsize\tframes\tsubject\tsource\tschema\tactions\n"
_CACHE_HEADER = "# handreplay dataset cache (not for git), format 1: manifest columns, then mtime_ns\n"
_COLUMNS = 8
_ID = re.compile(r"^[0-9a-f]{64}$")
_TAG = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
_ESCAPES = {"\\": "\\\\", "\t": "\\t", "\n": "\\n", "\r": "\\r"}
_UNESCAPES = {"\\\\": "\\", "\\t": "\t", "\\n": "\n", "\\r": "\r"}


@dataclass(frozen=True)
class Entry:
    """One recording of a manifest."""

    path: str
    """POSIX path relative to the dataset root."""
    sha256: str
    size: int
    frames: int
    subject: str
    source: str
    schema_version: int
    actions: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "sha256": self.sha256, "size": self.size, "frames": self.frames,
                "subject": self.subject, "source": self.source, "schema_version": self.schema_version,
                "actions": list(self.actions)}


@dataclass(frozen=True)
class Version:
    """A committed version: its id and record."""

    id: str
    parent: str | None
    message: str
    time: str
    manifest: str
    """sha256 of the version's manifest text."""
    files: int
    bytes: int


@dataclass(frozen=True)
class Scan:
    """What is in the folder now."""

    entries: dict[str, Entry]
    unreadable: dict[str, str] = field(default_factory=dict)
    """Path -> why it is not a readable recording."""
    hashed_bytes: int = 0
    """Bytes read this time (files not in the cache)."""
    mtimes: dict[str, int] = field(default_factory=dict)
    """Path -> st_mtime_ns when scanned (for the cache)."""


@dataclass(frozen=True)
class Changes:
    """Differences between two manifests."""

    added: list[Entry]
    removed: list[Entry]
    changed: list[tuple[Entry, Entry]]
    moved: list[tuple[Entry, Entry]]
    """(old, new): same content under another path."""

    @property
    def count(self) -> int:
        return len(self.added) + len(self.removed) + len(self.changed) + len(self.moved)

    def to_dict(self) -> dict[str, Any]:
        return {
            "added": [e.to_dict() for e in self.added],
            "removed": [e.to_dict() for e in self.removed],
            "changed": [{"old": a.to_dict(), "new": b.to_dict()} for a, b in self.changed],
            "moved": [{"old": a.to_dict(), "new": b.to_dict()} for a, b in self.moved],
        }


@dataclass(frozen=True)
class Verification:
    """Re-hashing a version's files."""

    version: Version
    ok: list[str]
    missing: list[str]
    changed: list[tuple[str, str]]
    """(path, sha256 found now)."""
    extra: list[str]
    """Recordings on disk that the version does not list (informational)."""
    hashed_bytes: int
    seconds: float

    @property
    def passed(self) -> bool:
        return not self.missing and not self.changed


# --- hashing ---------------------------------------------------------------------------------


def default_jobs() -> int:
    """Hashing threads: one a core, at most 8 (disks rarely keep up with more)."""
    return max(1, min(8, os.cpu_count() or 1))


# --- manifest text ---------------------------------------------------------------------------


def _escape(text: str) -> str:
    return re.sub(r"[\\\t\n\r]", lambda m: _ESCAPES[m.group()], text)


def _unescape(text: str) -> str:
    return re.sub(r"\\[\\tnr]", lambda m: _UNESCAPES[m.group()], text)


def _entry_fields(entry: Entry) -> list[str]:
    actions = json.dumps(list(entry.actions), ensure_ascii=False, separators=(",", ":"))
    return [_escape(entry.path), entry.sha256, str(entry.size), str(entry.frames), _escape(entry.subject),
            _escape(entry.source), str(entry.schema_version), _escape(actions)]


def _parse_entry(fields: list[str]) -> Entry:
    """An entry from a line's first ``_COLUMNS`` fields (``ValueError`` if malformed)."""
    from handreplay.common import json_limits  # numpy: not imported with this module, which `recorder --help` loads

    text = _unescape(fields[7])
    if len(text) > json_limits.MAX_BYTES or json_limits.depth(text) > json_limits.MAX_DEPTH:
        raise ValueError(f"actions is JSON beyond the caps of common.json_limits ({len(text)} characters)")
    actions = json.loads(text)
    if not isinstance(actions, list) or not all(isinstance(a, str) for a in actions):
        raise ValueError("actions is not a JSON list of names")
    if not _ID.match(fields[1]):
        raise ValueError("bad sha256")
    return Entry(_unescape(fields[0]), fields[1], int(fields[2]), int(fields[3]), _unescape(fields[4]),
                 _unescape(fields[5]), int(fields[6]), tuple(actions))


def manifest_text(entries: Iterable[Entry]) -> str:
    """The manifest file's text: header, then one line a recording, sorted by path."""
    lines = ["\t".join(_entry_fields(e)) + "\n" for e in sorted(entries, key=lambda e: e.path)]
    return MANIFEST_HEADER + "".join(lines)


def outside_reason(rel: str) -> str | None:
    """Why ``rel`` cannot name a file inside a dataset root (None when it can): a manifest path is
    relative, POSIX, normalised, without ``..``; anything else would read files outside the dataset."""
    if not rel:
        return "an empty path"
    if "\0" in rel:
        return "a NUL byte"
    if rel.startswith("/") or re.match(r"^[A-Za-z]:", rel):
        return "an absolute path"
    if any(part in ("", ".", "..") for part in rel.split("/")):
        return "a '..', '.' or empty component"
    return None


def parse_manifest(text: str, path: str | os.PathLike[str] = "manifest") -> dict[str, Entry]:
    """Entries by path; ``InputError`` naming the line when the text is not a manifest or names a
    path outside the dataset (``outside_reason``: the dataset is then refused as corrupt)."""
    entries: dict[str, Entry] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line or line.startswith("#"):
            continue
        fields = line.split("\t")
        try:
            if len(fields) != _COLUMNS:
                raise ValueError(f"{len(fields)} fields, expected {_COLUMNS}")
            entry = _parse_entry(fields)
        except ValueError as error:
            raise InputError(f"line {number} is not a manifest line ({error})", path) from None
        reason = outside_reason(entry.path)
        if reason is not None:
            raise InputError(f"corrupt dataset store: line {number} names {entry.path[:100]!r}, {reason} that "
                             "leads outside the dataset", path)
        if entry.path in entries:
            raise InputError(f"line {number}: {entry.path} is listed twice", path)
        entries[entry.path] = entry
    return entries


def diff(old: Mapping[str, Entry], new: Mapping[str, Entry]) -> Changes:
    """What changed from ``old`` to ``new``; a removed and an added file of equal content are a move."""
    added = [new[p] for p in sorted(new.keys() - old.keys())]
    removed = [old[p] for p in sorted(old.keys() - new.keys())]
    changed = [(old[p], new[p]) for p in sorted(old.keys() & new.keys()) if old[p] != new[p]]
    moved: list[tuple[Entry, Entry]] = []
    by_hash = {e.sha256: e for e in reversed(removed)}
    for entry in list(added):
        source = by_hash.pop(entry.sha256, None)
        if source is not None:
            moved.append((source, entry))
            added.remove(entry)
            removed.remove(source)
    return Changes(added, removed, changed, moved)


# --- the dataset -----------------------------------------------------------------------------


class Dataset:
    """A folder of recordings and its ``.handreplay`` store (which may not exist yet)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        root = Path(os.path.abspath(root))
        if not root.is_dir():
            raise InputError("no such directory" if not root.exists() else "not a directory", root)
        self.root = root
        self.store = root / STORE
        _check_store_inside(root, self.store)

    @property
    def exists(self) -> bool:
        return self.store.is_dir()

    # -- reading the store
    def head(self) -> str | None:
        """The current version's id, or None before the first commit."""
        return self._read_ref(self.store / "HEAD")

    def tags(self) -> dict[str, str]:
        """Tag name -> version id, sorted by name."""
        folder = self.store / "tags"
        if not folder.is_dir():
            return {}
        return {p.name: ref for p in sorted(folder.iterdir()) if _TAG.match(p.name) and (ref := self._read_ref(p))}

    def tags_of(self, version_id: str) -> list[str]:
        return [name for name, ref in self.tags().items() if ref == version_id]

    def version(self, version_id: str) -> Version:
        """The version record, checked against its id."""
        path = self.store / "versions" / f"{version_id}.json"
        data = _read_checked(path, version_id)
        from handreplay.common import json_limits  # (as in _parse_entry)

        try:
            record = json_limits.loads_object(data, "version record", path)
            if record.get("format") != VERSION_FORMAT or record.get("format_version") != FORMAT_VERSION:
                raise ValueError(f"format is not {VERSION_FORMAT} {FORMAT_VERSION}")
            parent = record["parent"]
            if parent is not None and not _ID.match(parent):
                raise ValueError("bad parent id")
            return Version(version_id, parent, str(record["message"]), str(record["time"]), str(record["manifest"]),
                           int(record["files"]), int(record["bytes"]))
        except (ValueError, KeyError, TypeError, AttributeError) as error:
            raise InputError(f"corrupt dataset store: not a version record ({error})", path) from None

    def manifest(self, version: Version | str | None) -> dict[str, Entry]:
        """A version's entries by path (empty for None: before the first commit)."""
        if version is None:
            return {}
        if isinstance(version, str):
            version = self.version(version)
        return dict(_load_manifest(str(self.store / "manifests" / f"{version.manifest}.tsv"), version.manifest))

    def resolve(self, ref: str) -> str:
        """A version id from ``HEAD``, ``HEAD~N``, a tag, a full id or a unique id prefix (4+ digits)."""
        match = re.fullmatch(r"HEAD(?:~(\d+))?", ref)
        if match:
            current = self.head()
            if current is None:
                raise InputError("the dataset has no version yet (`recorder dataset commit -m MSG`)", self.root)
            for _ in range(int(match.group(1) or 0)):
                parent = self.version(current).parent
                if parent is None:
                    raise InputError(f"{ref}: the history is shorter than that", self.root)
                current = parent
            return current
        tags = self.tags()
        if ref in tags:
            return tags[ref]
        if re.fullmatch(r"[0-9a-f]{4,64}", ref):
            folder = self.store / "versions"
            found = sorted(p.stem for p in folder.glob(f"{ref}*.json")) if folder.is_dir() else []
            if len(found) == 1:
                return found[0]
            if len(found) > 1:
                raise InputError(f"version prefix {ref} is ambiguous ({len(found)} versions)", self.root)
        raise InputError(f"no version or tag named {ref!r} (see `recorder dataset log`)", self.root)

    def log(self, ref: str = "HEAD") -> list[Version]:
        """Versions from ``ref`` back to the first."""
        if ref == "HEAD" and self.head() is None:
            return []
        versions: list[Version] = []
        current: str | None = self.resolve(ref)
        seen: set[str] = set()
        while current is not None:
            if current in seen:  # only a forged store could loop: ids hash their parents
                raise InputError(f"corrupt dataset store: version {current} is its own ancestor", self.store)
            seen.add(current)
            version = self.version(current)
            versions.append(version)
            current = version.parent
        return versions

    # -- the folder
    def recording_paths(self) -> list[str]:
        """Relative POSIX paths of the dataset's recordings, sorted."""
        patterns = self._ignore_patterns()
        found: list[str] = []
        for dirpath, dirnames, filenames in os.walk(self.root, followlinks=False):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            for name in filenames:
                if name.startswith(".") or not name.endswith(".mcap"):
                    continue
                full = Path(dirpath) / name
                rel = full.relative_to(self.root).as_posix()
                _check_utf8_name(full, rel)
                if full.is_file() and not any(fnmatch.fnmatchcase(rel, p) for p in patterns):
                    found.append(rel)
        return sorted(found)

    def scan(self, *, jobs: int | None = None, progress: bool = False, use_cache: bool = True) -> Scan:
        """Hash and describe every recording; files unchanged since the cached scan are not re-read."""
        paths = self.recording_paths()
        cache = self._read_cache() if use_cache else {}
        entries: dict[str, Entry] = {}
        stats: dict[str, tuple[int, int]] = {}
        todo: list[str] = []
        for rel in paths:
            try:
                st = (self.root / rel).stat()
            except OSError as error:
                raise InputError(f"cannot read: {error.strerror}", self.root / rel) from None
            stats[rel] = (st.st_size, st.st_mtime_ns)
            cached = cache.get(rel)
            if cached is not None and (cached[0].size, cached[1]) == stats[rel]:
                entries[rel] = cached[0]
            else:
                todo.append(rel)
        unreadable: dict[str, str] = {}
        total = sum(stats[rel][0] for rel in todo)
        with _progress_bar(total, "hashing", progress) as bar:
            results = _map_threads(lambda rel: _describe(self.root, rel, bar.update), todo, jobs)
        for rel, result in zip(todo, results):
            if isinstance(result, Entry):
                entries[rel] = result
            else:
                unreadable[rel] = result
        scan = Scan(dict(sorted(entries.items())), unreadable, total, {rel: stats[rel][1] for rel in entries})
        if self.exists and (todo or cache.keys() != entries.keys()):
            self._write_cache(scan)
        return scan

    def status(self, scan: Scan) -> Changes:
        """Changes from HEAD to ``scan``; an unreadable file is reported as such, not as removed."""
        changes = diff(self.manifest(self.head()), scan.entries)
        changes.removed[:] = [e for e in changes.removed if e.path not in scan.unreadable]
        return changes

    # -- writing the store
    def commit(self, message: str, scan: Scan) -> Version:
        """Record ``scan`` as a new version whose parent is HEAD, and move HEAD to it."""
        if not message.strip():
            raise InputError("the commit message is empty (give -m MESSAGE)")
        if scan.unreadable:
            path, reason = next(iter(scan.unreadable.items()))
            others = f" and {len(scan.unreadable) - 1} more" if len(scan.unreadable) > 1 else ""
            raise InputError(f"{path}{others}: not a readable recording ({reason}); fix or `replay recover` it, "
                             f"or list it in {STORE}/ignore", self.root)
        if not scan.entries:
            raise InputError("holds no .mcap recordings: nothing to commit", self.root)
        parent = self.head()
        if parent is not None and self.manifest(parent) == scan.entries:
            raise InputError(f"nothing to commit: the recordings match version {parent[:12]}", self.root)
        text = manifest_text(scan.entries.values())
        manifest_sha = hashlib.sha256(text.encode()).hexdigest()
        record = {
            "format": VERSION_FORMAT,
            "format_version": FORMAT_VERSION,
            "parent": parent,
            "message": message,
            "time": _commit_time(),
            "manifest": manifest_sha,
            "files": len(scan.entries),
            "bytes": sum(e.size for e in scan.entries.values()),
        }
        data = (json.dumps(record, indent=2, sort_keys=True, ensure_ascii=False) + "\n").encode()
        version_id = hashlib.sha256(data).hexdigest()
        for folder in ("versions", "manifests", "tags"):
            with write_errors(self.store / folder):
                (self.store / folder).mkdir(parents=True, exist_ok=True)
        self._write_new(self.store / ".gitignore", b"cache.tsv\n")
        self._write_new(self.store / "manifests" / f"{manifest_sha}.tsv", text.encode())
        self._write_new(self.store / "versions" / f"{version_id}.json", data)
        _write(self.store / "manifest.tsv", text.encode())
        _write(self.store / "HEAD", f"{version_id}\n".encode())  # last: the commit happens here
        if scan.mtimes:
            self._write_cache(scan)
        return self.version(version_id)

    def tag(self, name: str, version_id: str, *, force: bool = False) -> None:
        """Point tag ``name`` at a version; an existing tag moves only with ``force``."""
        if not _TAG.match(name) or _ID.match(name) or name.startswith("HEAD"):
            raise InputError(f"bad tag name {name!r} (letters, digits, '.', '_', '-'; not HEAD or an id)")
        self.version(version_id)
        path = self.store / "tags" / name
        old = self._read_ref(path)
        if old is not None and old != version_id and not force:
            raise InputError(f"tag {name} exists already, on version {old[:12]} (use --force to move it)", path)
        with write_errors(path.parent):
            path.parent.mkdir(parents=True, exist_ok=True)
        _write(path, f"{version_id}\n".encode())

    def verify(self, ref: str = "HEAD", *, jobs: int | None = None, progress: bool = False) -> Verification:
        """Re-hash every file of a version (no cache) and check the store's records on the way."""
        start = time.perf_counter()
        version = self.log(self.resolve(ref))[0]  # checks the ids of the whole chain
        expected = self.manifest(version)
        for rel in expected:
            self.inside(rel)
        present = [rel for rel in expected if (self.root / rel).is_file()]
        total = sum((self.root / rel).stat().st_size for rel in present)
        with _progress_bar(total, "verifying", progress) as bar:
            found = _map_threads(lambda rel: sha256_file(self.root / rel, bar.update), present, jobs)
        actual = dict(zip(present, found))
        ok = [rel for rel in expected if actual.get(rel) == expected[rel].sha256]
        changed = [(rel, actual[rel]) for rel in expected if rel in actual and actual[rel] != expected[rel].sha256]
        missing = [rel for rel in expected if rel not in actual]
        extra = [rel for rel in self.recording_paths() if rel not in expected]
        return Verification(version, ok, missing, changed, extra, total, time.perf_counter() - start)

    def inside(self, rel: str) -> Path:
        """``root / rel``, refused (``InputError``) unless it lies inside the root: a manifest path that
        climbs out, or a folder on the way that is a symbolic link out of the dataset (the file itself
        may be a link, as DVC makes them)."""
        reason = outside_reason(rel)
        full = self.root / rel
        root, folder = os.path.realpath(self.root), os.path.realpath(full.parent)
        if reason is None and folder != root and not folder.startswith(root + os.sep):
            reason = "a folder that is a link out of it"
        if reason is not None:
            raise InputError(f"corrupt dataset store: the manifest names {rel[:100]!r}, {reason} (outside the "
                             "dataset)", self.root)
        return full

    # -- interrupted commands
    def leftovers(self) -> list[tuple[str, int | None, bool]]:
        """Temporary files that commands left below the root (store included): ``(path, pid, running)``.

        ``atomic_path`` names them ``.NAME.PID.HEX.tmp``; a process killed with SIGKILL (or a
        crash of the machine) cannot remove its own. ``running`` tells whether that PID is alive.
        """
        found: list[tuple[str, int | None, bool]] = []
        for dirpath, dirnames, filenames in os.walk(self.root, followlinks=False):
            dirnames.sort()
            for name in sorted(filenames):
                match = TEMP_PATTERN.match(name)
                if match:
                    pid = int(match.group("pid"))
                    rel = (Path(dirpath) / name).relative_to(self.root).as_posix()
                    found.append((rel, pid, _alive(pid)))
        return found

    def interrupted_commit(self) -> bool:
        """Whether ``manifest.tsv`` differs from HEAD's manifest: a commit stopped before it moved HEAD."""
        head = self.head()
        path = self.store / "manifest.tsv"
        if head is None or not path.is_file():
            return head is None and path.is_file()
        try:
            current = path.read_bytes()
        except OSError:
            return True
        return current != manifest_text(self.manifest(head).values()).encode()

    def clean(self, *, dry_run: bool = False) -> tuple[list[str], bool]:
        """Remove the temporary files of commands that no longer run, and restore ``manifest.tsv`` from
        HEAD after an interrupted commit. Returns (paths removed, whether manifest.tsv was restored)."""
        removed = []
        for rel, _pid, running in self.leftovers():
            if running:
                continue
            if not dry_run:
                try:
                    os.unlink(self.root / rel)
                except FileNotFoundError:
                    continue
                except OSError as error:
                    raise InputError(f"cannot remove: {error.strerror}", self.root / rel) from None
            removed.append(rel)
        restored = self.interrupted_commit()
        if restored and not dry_run:
            head = self.head()
            text = manifest_text(self.manifest(head).values()) if head is not None else ""
            if head is None:
                try:
                    os.unlink(self.store / "manifest.tsv")
                except OSError as error:
                    raise InputError(f"cannot remove: {error.strerror}", self.store / "manifest.tsv") from None
            else:
                _write(self.store / "manifest.tsv", text.encode())
        return removed, restored

    # -- helpers
    def _read_ref(self, path: Path) -> str | None:
        if not path.is_file():
            return None
        try:
            text = path.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as error:
            raise InputError(f"corrupt dataset store: cannot read ({error})", path) from None
        if not _ID.match(text):
            raise InputError("corrupt dataset store: does not hold a version id", path)
        return text

    def _write_new(self, path: Path, data: bytes) -> None:
        """Write a file the store never changes (content-addressed), unless it is there already."""
        if not path.exists():
            _write(path, data)

    def _ignore_patterns(self) -> list[str]:
        path = self.store / "ignore"
        if not path.is_file():
            return []
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as error:
            raise InputError(f"cannot read ({error})", path) from None
        return [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]

    def _read_cache(self) -> dict[str, tuple[Entry, int]]:
        """The last scan's entries and mtimes; an unreadable cache is an empty one."""
        path = self.store / "cache.tsv"
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
            cache: dict[str, tuple[Entry, int]] = {}
            for line in lines:
                if line and not line.startswith("#"):
                    fields = line.split("\t")
                    if len(fields) != _COLUMNS + 1:
                        return {}
                    entry = _parse_entry(fields[:_COLUMNS])
                    cache[entry.path] = (entry, int(fields[_COLUMNS]))
            return cache
        except (OSError, UnicodeDecodeError, ValueError):
            return {}

    def _write_cache(self, scan: Scan) -> None:
        lines = ["\t".join([*_entry_fields(e), str(scan.mtimes[rel])]) + "\n" for rel, e in scan.entries.items()]
        try:
            _write(self.store / "cache.tsv", (_CACHE_HEADER + "".join(lines)).encode())
        except InputError:
            pass  # a read-only store still scans; it only re-hashes next time


@functools.lru_cache(maxsize=64)
def _load_manifest(path: str, digest: str) -> dict[str, Entry]:
    """A manifest object, checked against its name (immutable, so caching by digest is safe)."""
    data = _read_checked(Path(path), digest)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError("corrupt dataset store: not UTF-8 text", path) from None
    return parse_manifest(text, path)


def _read_checked(path: Path, digest: str) -> bytes:
    """A content-addressed store file's bytes, refused unless they hash to ``digest``."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError("corrupt dataset store: file is missing", path) from None
    except OSError as error:
        raise InputError(f"corrupt dataset store: cannot read ({error.strerror})", path) from None
    if hashlib.sha256(data).hexdigest() != digest:
        raise InputError("corrupt dataset store: contents do not hash to the file's name", path)
    return data


def _check_utf8_name(full: Path, rel: str) -> None:
    """A recording's path must be UTF-8 (the manifest's): a name that is not (``os.walk`` hands it over
    with surrogate escapes) is refused naming it, bytes escaped, rather than a ``UnicodeEncodeError``."""
    try:
        rel.encode("utf-8")
    except UnicodeEncodeError:
        shown = os.fsencode(full).decode("utf-8", "backslashreplace")
        raise InputError("the file name is not valid UTF-8 (a dataset's manifest holds UTF-8 paths): rename it, "
                         "or move it out of the dataset", shown) from None


def _check_store_inside(root: Path, store: Path) -> None:
    """The ``.handreplay`` store is a folder inside the root: a link that leads out of it (to another
    dataset's store, or anywhere) would have commits written there; refused."""
    if not store.is_symlink():
        return
    target = store.resolve()
    if not target.is_relative_to(root.resolve()) or target == root.resolve():
        raise InputError(f"the dataset store is a symbolic link to {target}, outside the dataset root: refused "
                         f"(make {STORE} a folder of this root)", store)


def _write(path: Path, data: bytes) -> None:
    write_file(path, data, overwrite=True, what="dataset store file")


def _commit_time() -> str:
    """Now in UTC (seconds), or ``SOURCE_DATE_EPOCH`` when set, for reproducible stores."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    try:
        seconds = int(epoch) if epoch else int(time.time())
    except ValueError:
        raise InputError(f"SOURCE_DATE_EPOCH is not an integer: {epoch!r}") from None
    return datetime.fromtimestamp(seconds, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _describe(root: Path, rel: str, progress: Callable[[int], object]) -> Entry | str:
    """The manifest entry of one file, or why it is not a readable recording."""
    # imported here: the dataset API is used by `replay` before it needs the MCAP stack
    from handreplay.formats.recording_io import RecordingReader

    path = root / rel
    try:  # one pass: the hash and the CRC check read each byte once
        with RecordingReader(path, sha256=True, progress=progress) as reader:
            info = reader.info
            assert reader.sha256 is not None
            return Entry(rel, reader.sha256, reader.size, reader.n_frames, info.subject, info.source,
                         reader.schema_version, tuple(info.actions))
    except InputError as error:
        return error.message


def _alive(pid: int) -> bool:
    """Whether a process with this id runs (on this machine)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:
        return False
    return True


def _map_threads(func: Callable[[str], Any], items: list[str], jobs: int | None) -> list[Any]:
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {jobs}")
    if jobs == 1 or len(items) <= 1:
        return [func(item) for item in items]
    pool = ThreadPoolExecutor(max_workers=jobs)
    try:
        return list(pool.map(func, items))
    except BaseException:  # Ctrl-C, SIGTERM: do not hash the files still queued first
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)


def _progress_bar(total: int, desc: str, enabled: bool) -> Any:
    """Bytes hashed, on stderr (``common.progress``); nothing where not ``enabled`` or nothing is to be read."""
    return progress_display(total, desc, "B", unit_scale=True, show=enabled and total > 0)


# --- lineage API -----------------------------------------------------------------------------


def find_dataset(path: str | os.PathLike[str]) -> Dataset | None:
    """The dataset whose root holds ``path`` (a file or folder), walking up; None outside any."""
    start = Path(os.path.abspath(path))
    if not start.is_dir():
        start = start.parent
    for folder in (start, *start.parents):
        if (folder / STORE).is_dir():
            return Dataset(folder)
    return None


def claimed_version(recording: str | os.PathLike[str]) -> dict[str, Any] | None:
    """Which dataset version a recording belongs to (see the module docstring), or None."""
    dataset = find_dataset(recording)
    if dataset is None:
        return None
    rel = Path(os.path.abspath(recording)).relative_to(dataset.root).as_posix()
    head = dataset.head()
    entry = dataset.manifest(head).get(rel) if head is not None else None
    version = head if entry is not None else None
    tags = dataset.tags_of(version) if version is not None else []
    return {
        "root": str(dataset.root),
        "version": version,
        "tag": tags[0] if tags else None,
        "path": rel,
        "sha256_expected": entry.sha256 if entry is not None else None,
    }


def check_membership(recording: str | os.PathLike[str], sha256: str | None = None) -> tuple[dict[str, Any] | None, bool]:
    """``(claimed_version(recording), matches)``: whether the file still has the hash its version holds.

    ``sha256`` is the file's hash when the caller has it already (else it is computed, only
    when the recording claims a version).
    """
    ref = claimed_version(recording)
    if ref is None or ref["sha256_expected"] is None:
        return ref, True
    actual = sha256 if sha256 is not None else sha256_file(recording)
    return ref, actual == ref["sha256_expected"]
