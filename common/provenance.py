"""What produced an output: the code version recorded in priors files and runs."""

from __future__ import annotations

import functools
import hashlib
import subprocess
from pathlib import Path
from typing import Any

from handreplay.common.cli import package_version

_ROOT = Path(__file__).resolve().parents[1]


SOURCE_FOLDERS = ("schemas", "tracking", "common", "formats", "recorder", "replay")
"""The package's code: what ``source_sha256`` digests (documentation, tests and experiments are not in it)."""


@functools.cache
def source_digest() -> str:
    """sha256 of the package's Python sources and the bundled models (``recordings/*.npz``): relative path and
    bytes of each file, in path order. Two trees with equal digests run the same code whatever their commits."""
    h = hashlib.sha256()
    files = [f for folder in SOURCE_FOLDERS for f in (_ROOT / folder).rglob("*.py")]
    files += list((_ROOT / "recordings").glob("*.npz"))
    for f in sorted(files, key=lambda f: f.relative_to(_ROOT).as_posix()):
        h.update(f.relative_to(_ROOT).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()


def same_code(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    """Whether two recorded ``code_version`` values name the same code: equal source digests where both have
    one (a commit that touches only documentation or experiments changes nothing that runs), else equal values."""
    if not isinstance(a, dict) or not isinstance(b, dict):
        return False
    if a.get("source_sha256") is not None and b.get("source_sha256") is not None:
        return bool(a["source_sha256"] == b["source_sha256"] and a.get("handreplay") == b.get("handreplay"))
    return a == b


def code_version(override: str | None = None) -> dict[str, Any]:
    """The code that produces an output: package version, the digest of its sources (``source_digest``), and
    git commit and dirty flag in a checkout.

    ``override`` replaces all of it (bundled files name a release, not a working tree)."""
    if override is not None:
        return {"handreplay": override}
    version: dict[str, Any] = {"handreplay": package_version(), "source_sha256": source_digest()}
    commit = _git_commit()
    if commit:
        version["git_commit"] = commit
        # A commit alone would misname code that was edited after it.
        version["git_dirty"] = _git_dirty()
    return version


def _git_dirty() -> bool:
    """Whether tracked files differ from HEAD. ``git diff --quiet`` only reads (``git status``
    may refresh and rewrite ``.git/index``); exit 1 means differences, anything else counts as dirty."""
    try:
        out = subprocess.run(["git", "-C", str(_ROOT), "diff", "--quiet", "HEAD", "--"],
                             capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return True
    return out.returncode != 0


def _git_commit() -> str | None:
    """HEAD's commit of the source tree (read-only), or None outside its own git checkout.

    An installed or unpacked copy may sit inside some unrelated repository, whose commit would
    misname the code: only a checkout whose top level is the package's parent counts.
    """
    try:
        top = subprocess.run(["git", "-C", str(_ROOT), "rev-parse", "--show-toplevel"],
                             capture_output=True, text=True, timeout=5, check=False)
        if top.returncode != 0 or not top.stdout.strip() or Path(top.stdout.strip()).resolve() != _ROOT:
            return None
        out = subprocess.run(["git", "-C", str(_ROOT), "rev-parse", "--verify", "-q", "HEAD"],
                             capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and commit else None
