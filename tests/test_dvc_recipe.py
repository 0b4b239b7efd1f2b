"""The DVC recipe of docs/DATASETS.md, run exactly as the document gives it (skipped without dvc or git)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "DATASETS.md"

pytestmark = pytest.mark.skipif(shutil.which("dvc") is None or shutil.which("git") is None,
                                reason="needs dvc and git on PATH (pip install dvc)")


def recipe() -> str:
    """The bash block that follows the ``<!-- dvc recipe -->`` marker."""
    match = re.search(r"<!-- dvc recipe -->\s*```bash\n(.*?)```", DOC.read_text(), re.S)
    assert match, "docs/DATASETS.md lost its dvc recipe block"
    return match.group(1)


@pytest.mark.slow
def test_the_dvc_recipe_runs_as_written(tmp_path: Path) -> None:
    repo = tmp_path / "project"
    data = repo / "data" / "recordings"
    (data / "subject-2").mkdir(parents=True)
    shutil.copy(ROOT / "recordings" / "train" / "synth-s00.mcap", data)
    shutil.copy(ROOT / "recordings" / "train" / "synth-s01.mcap", data / "subject-2")
    env = {**os.environ, "DVC_REMOTE": str(tmp_path / "remote"), "DVC_NO_ANALYTICS": "1",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.org",
           "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@example.org"}
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True, env=env)
    # Every command must succeed (set -e): the recipe is only right if each line of it is.
    out = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", recipe()], cwd=repo, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "up to date" in out.stdout.lower()
    # The store is in git and the recordings are not; the clone got the same bytes.
    tracked = subprocess.run(["git", "ls-files"], cwd=repo, capture_output=True, text=True, check=True).stdout.split()
    assert "data/recordings/.handreplay/HEAD" in tracked and not any(t.endswith(".mcap") for t in tracked)
    assert "data/recordings/subject-2/synth-s01.mcap.dvc" in tracked
    for rel in ("synth-s00.mcap", "subject-2/synth-s01.mcap"):
        assert (tmp_path / "elsewhere" / "data" / "recordings" / rel).read_bytes() == (data / rel).read_bytes()
    status = subprocess.run(["git", "status", "--porcelain"], cwd=repo, capture_output=True, text=True, check=True)
    assert status.stdout == ""
