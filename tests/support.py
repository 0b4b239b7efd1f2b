"""Helpers shared by several test files (imported as ``support``; pytest puts tests/ on the path)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rc


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    """The CLI's stderr, asserted to be a single line and no traceback."""
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in captured.err
    return err


def rrd_columns(path: Path) -> dict[str, dict[str, list]]:
    """Entity -> column name -> values, rows sorted by frame, row ids dropped."""
    out: dict[str, dict[str, list]] = {}
    for chunk in rc.RrdReader(path).store().stream().to_chunks():
        record_batch = chunk.to_record_batch()
        batch = {
            name: (record_batch.column(i).cast("int64") if name == "time" else record_batch.column(i)).to_pylist()
            for i, name in enumerate(record_batch.schema.names)
            if name != "rerun.controls.RowId"
        }
        # Static rows (no timeline) are kept apart, so each entity's columns stay aligned row by row.
        entity = out.setdefault(chunk.entity_path if "frame" in batch else f"{chunk.entity_path} (static)", {})
        for name, values in batch.items():
            entity.setdefault(name, []).extend(values)
    for entity in out.values():
        if "frame" in entity:
            order = np.argsort(entity["frame"], kind="stable")
            for name in entity:
                entity[name] = [entity[name][i] for i in order]
    return out


def build_wheel(root: Path, tmp_path: Path) -> Path:
    """The wheel of the checkout at ``root``, built (pip, no dependencies) from a copy of its tracked tree.

    Skips the calling test where git or the build backend is missing.
    """
    try:
        tracked = subprocess.run(["git", "-C", str(root), "ls-files", "-co", "--exclude-standard"],
                                 capture_output=True, text=True, check=True, timeout=30).stdout.split()
    except (OSError, subprocess.SubprocessError):
        pytest.skip("needs git to list the tracked files")
    src = tmp_path / "src"
    for name in tracked:
        if (root / name).is_symlink():  # handreplay/NAME -> ../NAME: the links are the package's layout
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            (src / name).symlink_to((root / name).readlink())
        elif (root / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / name, src / name)
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(src)],
                         capture_output=True, text=True, timeout=300)
    if out.returncode != 0 and "No matching distribution" in out.stderr:
        pytest.skip("the build backend (setuptools) cannot be installed here")
    assert out.returncode == 0, out.stderr
    (wheel,) = (tmp_path / "dist").glob("handreplay-*.whl")
    return wheel


def random_poses(n: int, seed: int = 0, unit: bool = False, beyond: float = 0.0) -> np.ndarray:
    """(n, 27) poses in view (0.4-0.8 m deep), random quaternions (unit or not), angles uniform within
    the joint limits widened by ``beyond`` radians."""
    from handreplay.tracking.hand_model import POSE_LOWER, POSE_UPPER

    rng = np.random.default_rng(seed)
    poses = np.empty((n, 27))
    poses[:, 0:2] = rng.uniform(-0.1, 0.1, (n, 2))
    poses[:, 2] = rng.uniform(0.4, 0.8, n)
    q = rng.normal(size=(n, 4))
    poses[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True) if unit else q
    poses[:, 7:] = rng.uniform(POSE_LOWER[7:] - beyond, POSE_UPPER[7:] + beyond, (n, 20))
    return poses
