"""Helpers shared by several test files (imported as ``support``; pytest puts tests/ on the path)."""

from __future__ import annotations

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
