"""``recorder dataset``: version a folder of recordings (status, commit, log, diff, tag, verify).

The logic and the store layout are in ``recorder/dataset.py``; the git / DVC workflow in
``docs/DATASETS.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from handreplay.recorder.dataset import (
    STORE,
    Changes,
    Dataset,
    Entry,
    Scan,
    Version,
    default_jobs,
    diff,
    find_dataset,
)

EXIT_VERIFY_FAILED = 1


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "dataset",
        help="version a folder of recordings: status, commit, log, diff, tag, verify, clean",
        description=(
            "Version the .mcap recordings below a folder (the dataset root, default: the dataset that "
            "holds the current directory, else the current directory). Versions live in ROOT/.handreplay/ "
            "as small text files for git: a manifest (path, sha256, size, frames, subject, source, schema "
            "version, actions) and content-addressed version records. Recordings themselves belong in "
            "DVC or git-lfs (docs/DATASETS.md)."
        ),
    )
    p.set_defaults(func=lambda args: p.print_help(sys.stderr) or 2)
    commands = p.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--root", type=Path, metavar="DIR",
                        help="dataset root (default: the dataset holding the current directory, else it)")
    common.add_argument("--json", action="store_true", help="print the result as one JSON object")
    hashing = argparse.ArgumentParser(add_help=False)
    hashing.add_argument("--jobs", type=int, default=None, metavar="N",
                         help=f"hashing threads (default {default_jobs()})")

    s = commands.add_parser("status", parents=[common, hashing], help="what was added, removed or changed since HEAD",
                            description="List recordings added, removed, changed or moved since the last version. "
                            "Files whose size and modification time match the last scan are not re-hashed.")
    s.set_defaults(func=_status)

    c = commands.add_parser("commit", parents=[common, hashing], help="record the folder as a new version",
                            description="Hash every recording and record a new immutable version whose parent is "
                            "HEAD; its id is the sha256 of the version record. Refuses unreadable recordings.")
    c.add_argument("-m", "--message", required=True, help="what this version is")
    c.set_defaults(func=_commit)

    lg = commands.add_parser("log", parents=[common], help="the versions from HEAD back to the first",
                             description="List versions, newest first, with their tags and changes.")
    lg.add_argument("version", nargs="?", default="HEAD", help="start here (default HEAD)")
    lg.set_defaults(func=_log)

    d = commands.add_parser("diff", parents=[common, hashing], help="differences between two versions",
                            description="Recordings added, removed, changed or moved from version A to B "
                            "(default B: the folder as it is now). A version is HEAD, HEAD~N, a tag, an id "
                            "or an id prefix.")
    d.add_argument("a", metavar="A")
    d.add_argument("b", metavar="B", nargs="?")
    d.set_defaults(func=_diff)

    t = commands.add_parser("tag", parents=[common], help="name a version (without NAME: list the tags)",
                            description="Point tag NAME at VERSION (default HEAD). Without NAME, list the tags.")
    t.add_argument("name", nargs="?", metavar="NAME")
    t.add_argument("version", nargs="?", default="HEAD", metavar="VERSION")
    t.add_argument("--force", action="store_true", help="move an existing tag")
    t.set_defaults(func=_tag)

    v = commands.add_parser("verify", parents=[common, hashing], help="re-hash every file of a version",
                            description="Re-hash every recording of VERSION (default HEAD), ignoring the cache, "
                            "and check the store's records. Exit 1 naming every missing or changed file, or "
                            "when a commit was interrupted (manifest.tsv does not match HEAD).")
    v.add_argument("version", nargs="?", default="HEAD", metavar="VERSION")
    v.set_defaults(func=_verify)

    k = commands.add_parser("clean", parents=[common], help="remove what killed commands left behind",
                            description="Remove the temporary files (.NAME.PID.HEX.tmp) that commands killed "
                            "before they could clean up left below the root, the store included (only those whose "
                            "process no longer runs), and restore .handreplay/manifest.tsv from HEAD when a commit "
                            "was interrupted before it moved HEAD. `recorder dataset status` lists both.")
    k.add_argument("--dry-run", action="store_true", help="only list what would be removed or restored")
    k.set_defaults(func=_clean)


def _dataset(args: argparse.Namespace) -> Dataset:
    if args.root is not None:
        return Dataset(args.root)
    return find_dataset(Path.cwd()) or Dataset(Path.cwd())


def _progress(args: argparse.Namespace) -> bool:
    return not args.json


def _print_json(value: Any) -> None:
    print(json.dumps(value, indent=2, ensure_ascii=False))


def _short(version_id: str | None) -> str:
    return "none" if version_id is None else version_id[:12]


def _mb(size: int) -> str:
    return f"{size / 1e6:.2f} MB"


def _change_lines(changes: Changes) -> list[str]:
    lines = [f"added:    {e.path}  ({_facts(e)})" for e in changes.added]
    lines += [f"removed:  {e.path}" for e in changes.removed]
    lines += [f"changed:  {b.path}  ({_what_changed(a, b)})" for a, b in changes.changed]
    lines += [f"moved:    {a.path} -> {b.path}" for a, b in changes.moved]
    return lines


def _facts(entry: Entry) -> str:
    return f"{entry.frames} frames, {entry.subject}, {entry.source}, {_mb(entry.size)}"


def _what_changed(a: Entry, b: Entry) -> str:
    parts = [f"sha256 {a.sha256[:12]} -> {b.sha256[:12]}"] if a.sha256 != b.sha256 else []
    for name in ("frames", "subject", "source", "schema_version", "actions"):
        old, new = getattr(a, name), getattr(b, name)
        if old != new:
            parts.append(f"{name} {old} -> {new}")
    return ", ".join(parts)


def _scan(dataset: Dataset, args: argparse.Namespace) -> Scan:
    return dataset.scan(jobs=args.jobs, progress=_progress(args))


def _status(args: argparse.Namespace) -> int:
    dataset = _dataset(args)
    scan = _scan(dataset, args)
    head = dataset.head()
    changes = dataset.status(scan)
    if args.json:
        _print_json({"root": str(dataset.root), "version": head, "tags": dataset.tags_of(head) if head else [],
                     "recordings": len(scan.entries), "bytes": sum(e.size for e in scan.entries.values()),
                     "changes": changes.to_dict(), "unreadable": scan.unreadable,
                     "temporary_files": [{"path": rel, "pid": pid, "running": running}
                                         for rel, pid, running in dataset.leftovers()],
                     "interrupted_commit": dataset.interrupted_commit()})
        return 0
    tags = dataset.tags_of(head) if head else []
    where = f"version {_short(head)}" + (f" (tag {', '.join(tags)})" if tags else "") if head else "no version yet"
    print(f"dataset {dataset.root}: {where}; {len(scan.entries)} recordings, "
          f"{_mb(sum(e.size for e in scan.entries.values()))}")
    for line in _change_lines(changes):
        print(line)
    for rel, reason in scan.unreadable.items():
        print(f"unreadable: {rel}: {reason}")
    for line in _leftover_lines(dataset):
        print(line)
    if changes.count:
        since = f"since version {_short(head)}" if head else "(no version yet)"
        print(f"{changes.count} change(s) {since}; `recorder dataset commit -m MESSAGE` records them")
    elif not scan.unreadable:
        print("no changes" + (f" since version {_short(head)}" if head else ""))
    return 0


def _commit(args: argparse.Namespace) -> int:
    dataset = _dataset(args)
    scan = _scan(dataset, args)
    changes = dataset.status(scan)
    version = dataset.commit(args.message, scan)
    if args.json:
        _print_json({"root": str(dataset.root), **_version_dict(version), "changes": changes.to_dict()})
        return 0
    print(f"committed version {version.id}")
    print(f"  parent {_short(version.parent)}; {version.files} recordings, {_mb(version.bytes)}; {_counts(changes)}")
    return 0


def _counts(changes: Changes) -> str:
    return (f"{len(changes.added)} added, {len(changes.removed)} removed, {len(changes.changed)} changed, "
            f"{len(changes.moved)} moved")


def _version_dict(version: Version) -> dict[str, Any]:
    return {"id": version.id, "parent": version.parent, "message": version.message, "time": version.time,
            "manifest": version.manifest, "files": version.files, "bytes": version.bytes}


def _log(args: argparse.Namespace) -> int:
    dataset = _dataset(args)
    versions = dataset.log(args.version)
    tags: dict[str, list[str]] = {}
    for name, ref in dataset.tags().items():
        tags.setdefault(ref, []).append(name)
    rows = []
    for version in versions:
        changes = diff(dataset.manifest(version.parent), dataset.manifest(version))
        rows.append((version, changes))
    if args.json:
        _print_json({"root": str(dataset.root), "versions": [
            {**_version_dict(v), "tags": tags.get(v.id, []), "added": len(c.added), "removed": len(c.removed),
             "changed": len(c.changed), "moved": len(c.moved)} for v, c in rows]})
        return 0
    if not rows:
        print(f"dataset {dataset.root}: no version yet")
    for version, changes in rows:
        named = f"  (tags: {', '.join(tags[version.id])})" if version.id in tags else ""
        print(f"version {version.id}{named}")
        print(f"  {version.time}  {version.files} recordings, {_mb(version.bytes)}; {_counts(changes)}")
        for line in version.message.splitlines() or [""]:
            print(f"    {line}")
    return 0


def _diff(args: argparse.Namespace) -> int:
    dataset = _dataset(args)
    a = dataset.resolve(args.a)
    if args.b is None:
        b, new = None, _scan(dataset, args).entries
    else:
        b = dataset.resolve(args.b)
        new = dataset.manifest(b)
    changes = diff(dataset.manifest(a), new)
    if args.json:
        _print_json({"root": str(dataset.root), "a": a, "b": b, "changes": changes.to_dict()})
        return 0
    print(f"{_short(a)} -> {_short(b) if b else 'folder'}: {changes.count} change(s)")
    for line in _change_lines(changes):
        print(line)
    return 0


def _tag(args: argparse.Namespace) -> int:
    dataset = _dataset(args)
    if args.name is not None:
        version_id = dataset.resolve(args.version)
        dataset.tag(args.name, version_id, force=args.force)
        if not args.json:
            print(f"tag {args.name} -> {version_id}")
    tags = dataset.tags()
    if args.json:
        _print_json({"root": str(dataset.root), "tags": tags})
    elif args.name is None:
        for name, ref in tags.items():
            print(f"{name}\t{ref}")
    return 0


def _leftover_lines(dataset: Dataset) -> list[str]:
    """What killed commands left: their temporary files, an interrupted commit."""
    lines = []
    for rel, pid, running in dataset.leftovers():
        state = "still running" if running else "no longer running"
        lines.append(f"temporary file of an interrupted command (pid {pid}, {state}): {rel}")
    if dataset.interrupted_commit():
        lines.append(f"store: {STORE}/manifest.tsv does not match HEAD (a commit was interrupted before it "
                     "moved HEAD)")
    if lines:
        lines.append("`recorder dataset clean` removes the temporary files of commands that no longer run and "
                     "restores manifest.tsv")
    return lines


def _clean(args: argparse.Namespace) -> int:
    dataset = _dataset(args)
    removed, restored = dataset.clean(dry_run=args.dry_run)
    if args.json:
        _print_json({"root": str(dataset.root), "dry_run": args.dry_run, "removed": removed,
                     "manifest_restored": restored})
        return 0
    verb = "would remove" if args.dry_run else "removed"
    for rel in removed:
        print(f"{verb}: {rel}")
    if restored:
        print(f"{'would restore' if args.dry_run else 'restored'}: {STORE}/manifest.tsv from HEAD")
    if not removed and not restored:
        print(f"dataset {dataset.root}: nothing to clean")
    return 0


def _verify(args: argparse.Namespace) -> int:
    dataset = _dataset(args)
    result = dataset.verify(args.version, jobs=args.jobs, progress=_progress(args))
    interrupted = dataset.interrupted_commit()
    passed = result.passed and not interrupted
    if args.json:
        _print_json({"root": str(dataset.root), "version": result.version.id, "passed": passed,
                     "ok": len(result.ok), "missing": result.missing,
                     "changed": [{"path": p, "sha256": s} for p, s in result.changed], "extra": result.extra,
                     "bytes": result.hashed_bytes, "seconds": result.seconds, "interrupted_commit": interrupted})
        return 0 if passed else EXIT_VERIFY_FAILED
    expected = dataset.manifest(result.version)
    for rel in result.missing:
        print(f"MISSING  {rel}")
    for rel, sha in result.changed:
        print(f"CHANGED  {rel}  (sha256 {sha[:12]}, version holds {expected[rel].sha256[:12]})")
    rate = result.hashed_bytes / result.seconds / 1e6 if result.seconds > 0 else 0.0
    verdict = "OK" if result.passed else "FAILED"
    print(f"{verdict}: version {_short(result.version.id)}: {len(result.ok)} of {len(expected)} recordings match, "
          f"{len(result.missing)} missing, {len(result.changed)} changed ({_mb(result.hashed_bytes)} hashed, "
          f"{rate:.0f} MB/s)")
    if result.extra:
        print(f"note: {len(result.extra)} recording(s) on disk are not in this version (`recorder dataset status`)")
    if interrupted:
        print(f"FAILED: store: {STORE}/manifest.tsv does not match HEAD (a commit was interrupted before it moved "
              "HEAD); `recorder dataset clean` restores it")
    return 0 if passed else EXIT_VERIFY_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `recorder dataset`")
