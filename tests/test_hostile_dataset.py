"""Issue 23, class 6: dataset roots with names that are not UTF-8 and stores that lead out of the root."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from support import load_fuzz, one_line_error

from handreplay.formats.recording_io import write_recording
from handreplay.recorder.cli import main as recorder_main

COMMANDS = [["status"], ["commit", "-m", "two"], ["verify"], ["log"], ["clean", "--dry-run"]]


@pytest.fixture
def root(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    fuzz = load_fuzz()

    root = tmp_path / "data"
    root.mkdir()
    write_recording(root / "a.mcap", fuzz.small_recording(), chunk_size=8192)
    assert recorder_main(["dataset", "commit", "--root", str(root), "-m", "first"]) == 0
    capsys.readouterr()
    return root


@pytest.mark.parametrize("name", [b"bad\xff.mcap", b"dir\xfe/x.mcap"])
def test_a_name_that_is_not_utf8_is_one_line_naming_it(root: Path, name: bytes,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    path = os.path.join(os.fsencode(root), name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    shutil.copyfile(os.fsencode(root / "a.mcap"), path)
    for command in (["status"], ["commit", "-m", "two"]):
        assert recorder_main(["dataset", *command, "--root", str(root)]) == 2, command
        err = one_line_error(capsys)
        assert "not valid UTF-8" in err and "\\x" in err, err
    os.unlink(path)  # gone: the dataset works again
    assert recorder_main(["dataset", "status", "--root", str(root)]) == 0


def test_a_store_linked_outside_the_root_is_refused_and_not_written(tmp_path: Path, root: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    elsewhere = tmp_path / "elsewhere"
    (root / ".handreplay").rename(elsewhere)
    (root / ".handreplay").symlink_to(elsewhere)
    (root / "b.mcap").write_bytes((root / "a.mcap").read_bytes())
    snapshot = {p: p.read_bytes() for p in elsewhere.rglob("*") if p.is_file()}
    for command in COMMANDS:
        assert recorder_main(["dataset", *command, "--root", str(root)]) == 2, command
        err = one_line_error(capsys)
        assert "symbolic link" in err and "outside the dataset root" in err, err
    assert {p: p.read_bytes() for p in elsewhere.rglob("*") if p.is_file()} == snapshot
