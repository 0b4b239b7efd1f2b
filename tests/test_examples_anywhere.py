"""The examples a user copies run from any folder (issue 27 item 2): the README's Python snippet and the
example of ``help(handreplay)``, each in a fresh interpreter whose current folder is empty."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import handreplay

ROOT = Path(__file__).resolve().parents[1]


def _readme_python() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## From Python"):]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match is not None, "README's 'From Python' section has no python block"
    return match.group(1)


def _module_example() -> str:
    doc = handreplay.__doc__ or ""
    block = doc.split("::\n", 1)[1].split("\n\n", 2)
    return "\n".join(line[4:] for line in (block[0] + "\n\n" + block[1]).splitlines())


@pytest.mark.parametrize("source", ["README", "help(handreplay)"])
def test_the_example_runs_in_an_empty_folder(tmp_path: Path, source: str) -> None:
    code = _readme_python() if source == "README" else _module_example()
    assert "recordings/" not in code  # a checkout's path would fail outside it
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert list(tmp_path.glob("*.run.mcap")), "the example wrote no run file"


def test_demo_recording_is_the_bundled_file() -> None:
    path = handreplay.demo_recording()
    assert path.name == "demo.mcap" and path.is_file()
    assert path.resolve() == (ROOT / "recordings" / "demo.mcap").resolve()
