"""What names the code behind an output: the package source digest, and when two recorded versions are the same code."""

from __future__ import annotations

from pathlib import Path

import pytest

import handreplay.common.provenance as provenance


def _digest(root: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setattr(provenance, "_ROOT", root)
    provenance.source_digest.cache_clear()
    try:
        return provenance.source_digest()
    finally:
        provenance.source_digest.cache_clear()


def test_the_source_digest_follows_the_package_code_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "tracking" / "kernels").mkdir(parents=True)
    (tmp_path / "docs").mkdir()
    (tmp_path / "recordings").mkdir()
    (tmp_path / "tracking" / "kernels" / "step.py").write_text("x = 1\n")
    (tmp_path / "docs" / "RESULTS.md").write_text("figures\n")
    (tmp_path / "recordings" / "priors.npz").write_bytes(b"\0model")
    first = _digest(tmp_path, monkeypatch)
    (tmp_path / "docs" / "RESULTS.md").write_text("other figures\n")  # documentation: the same code runs
    (tmp_path / "tracking" / "notes.txt").write_text("not code\n")
    assert _digest(tmp_path, monkeypatch) == first
    (tmp_path / "tracking" / "kernels" / "step.py").write_text("x = 2\n")
    changed = _digest(tmp_path, monkeypatch)
    assert changed != first
    (tmp_path / "tracking" / "kernels" / "step.py").write_text("x = 1\n")
    (tmp_path / "recordings" / "priors.npz").write_bytes(b"\0other model")  # a bundled model is code too
    assert _digest(tmp_path, monkeypatch) not in (first, changed)
    # the file's path is part of the digest: the same bytes moved elsewhere are other code
    (tmp_path / "recordings" / "priors.npz").write_bytes(b"\0model")
    (tmp_path / "tracking" / "kernels" / "step.py").rename(tmp_path / "tracking" / "step.py")
    assert _digest(tmp_path, monkeypatch) != first


def test_same_code_compares_source_digests_and_else_the_whole_version() -> None:
    a = {"handreplay": "0.3.0", "source_sha256": "ab" * 32, "git_commit": "1" * 40, "git_dirty": False}
    assert provenance.same_code(a, {**a, "git_commit": "2" * 40, "git_dirty": True})  # a docs-only commit
    assert not provenance.same_code(a, {**a, "source_sha256": "cd" * 32})
    assert not provenance.same_code(a, {**a, "handreplay": "0.4.0"})
    old = {"handreplay": "0.3.0", "git_commit": "1" * 40, "git_dirty": False}  # written before the digest existed
    assert provenance.same_code(old, dict(old)) and not provenance.same_code(old, a)
    assert not provenance.same_code(None, a) and not provenance.same_code(a, ["not", "a", "dict"])  # type: ignore[arg-type]
