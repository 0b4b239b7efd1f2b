"""`replay eval` of a multi-camera recording (issue 24 item 4): the 2D error in every view, the 3D metrics
once, and one-camera tables, rows and CSV files as they were."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from support import tiny_run

from handreplay.formats.recording import Recording, View
from handreplay.formats.run_file import Run
from handreplay.recorder.cli import main as recorder_main
from handreplay.replay.cli import main as replay_main
from handreplay.replay.evaluate import (
    COLUMN_LABELS,
    METRICS,
    TABLE_COLUMNS,
    aggregate,
    evaluate_file,
    evaluate_run,
    markdown_table,
    runs_csv,
    table_columns,
    table_csv,
)
from handreplay.replay.evaluate_views import parse_view_key, view_key
from handreplay.tracking.camera import Camera
from handreplay.tracking.metrics import pixel_errors
from handreplay.tracking.rig import RigCamera


def _two_views() -> tuple[Recording, Run, RigCamera]:
    """``tiny_run``'s recording seen by a second camera from the side (keypoint 3 of frame 2 missing there)."""
    recording, run = tiny_run(["free", "free", "a", "a"])
    assert recording.joints is not None
    camera = RigCamera.looking_at(Camera(fx=500.0, fy=500.0), np.array([0.35, -0.05, 0.3]), np.array([0.0, 0.0, 0.5]))
    uv = camera.project(recording.joints)
    keypoints = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1).astype(np.float32)
    keypoints[2, 3, 2] = 0.0
    view = View(camera, keypoints, recording.timestamps_ns + 1)
    return dataclasses.replace(recording, views=[view]), run, camera


def test_each_view_gets_its_2d_error_and_the_3d_metrics_stay_once() -> None:
    recording, run, camera = _two_views()
    one = evaluate_run(run, dataclasses.replace(recording, views=[]))
    two = evaluate_run(run, recording)
    assert recording.joints is not None
    px = pixel_errors(camera.project(run.joints), camera.project(recording.joints))  # the estimate 3-4-0 mm off
    assert two.values["px_cam1"] == pytest.approx(px.mean()) and two.counts["px_cam1"] == 4 * 21
    seen = np.ones((4, 21), dtype=bool)
    seen[2, 3] = False
    assert two.values["obs_px_cam1"] == pytest.approx(px[seen].mean()) and two.counts["obs_px_cam1"] == 4 * 21 - 1
    assert px.mean() > 1.0  # a 5 mm offset seen from the side: not camera 0's figure
    # Camera 0's metrics and every 3D metric: the same as without the second camera.
    for key in METRICS:
        np.testing.assert_equal(two.values[key], one.values[key])
    assert set(one.values) == set(METRICS)  # no per-view key for one camera
    assert set(two.values) - set(METRICS) == {"px_cam1", "obs_px_cam1"}


def test_one_camera_tables_keep_their_columns_and_a_rig_adds_its_views() -> None:
    recording, run, _ = _two_views()
    one = evaluate_run(run, dataclasses.replace(recording, views=[]))
    two = dataclasses.replace(evaluate_run(run, recording), info={**one.info, "tracker": "lm2"})
    records = aggregate([one])
    assert table_columns(records) == TABLE_COLUMNS
    assert "cam" not in runs_csv([one]) and "cam" not in table_csv(records)
    mixed = aggregate([one, two])
    columns = table_columns(mixed)
    at = columns.index("occ_px")
    assert columns[at + 1] == "px_cam1" and len(columns) == len(TABLE_COLUMNS) + 1
    table = markdown_table(mixed, columns, COLUMN_LABELS)
    head, rule, lm, lm2 = table.splitlines()
    assert head.split(" | ")[at + 1] == "2D px camera 1" and rule.split("|")[at + 2] == "---:"
    assert lm.split(" | ")[at + 1] == "-"  # the one-camera run has no camera 1
    assert lm2.split(" | ")[at + 1] == f"{two.values['px_cam1']:.1f}"
    header = runs_csv([one, two]).splitlines()[0].split(",")
    assert header[-4:] == ["px_cam1", "px_cam1_n", "obs_px_cam1", "obs_px_cam1_n"]


def test_view_keys_parse_back() -> None:
    assert parse_view_key(view_key("obs_px", 12)) == ("obs_px", 12)
    assert parse_view_key("px") is None and parse_view_key("px_cam0") is None and parse_view_key("wa_cam1") is None


def test_replay_eval_of_a_two_camera_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recording, run_path = tmp_path / "two.mcap", tmp_path / "two-lm.mcap"
    assert recorder_main(["synth", "--actions", "tripod", "--free-frames", "5,8", "--seed", "4", "--cameras", "2",
                          "--out", str(recording)]) == 0
    assert replay_main(["run", str(recording), "--tracker", "lm", "--frames", "0:20", "--no-timings", "--no-rrd",
                        "--out", str(run_path)]) == 0
    capsys.readouterr()
    assert replay_main(["eval", str(run_path), "--out", str(tmp_path / "eval")]) == 0
    head = capsys.readouterr().out.splitlines()[0]
    assert "| 2D px camera 1 |" in head
    metrics = evaluate_file(run_path)
    assert np.isfinite(metrics.values["px_cam1"]) and np.isfinite(metrics.values["obs_px_cam1"])
    assert "px_cam1" in (tmp_path / "eval" / "summary.csv").read_text().splitlines()[0]
