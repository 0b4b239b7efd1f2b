"""`replay export` and ``Run.to_pandas``: a run as a table that reads back equal to the run file, bit for bit."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from support import one_line_error

from handreplay.formats.run_file import Run, read_run
from handreplay.formats.run_table import FORMATS, SUFFIXES, mediapipe_landmarks, run_table
from handreplay.replay.cli import main as replay_main
from handreplay.schemas import KEYPOINT_NAMES
from handreplay.tracking.camera import Camera

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


@pytest.fixture(scope="module")
def run_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short pf run on the demo (ground truth, actions, a fixed-lag smoother): every optional column."""
    out = tmp_path_factory.mktemp("export") / "pf.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "pf", "--frames", "40:90", "--particles", "64",
                        "--smooth", "lag=3", "--out", str(out), "--no-rrd", "--no-timings"]) == 0
    return out


def _export(run_path: Path, fmt: str, out: Path) -> Path:
    assert replay_main(["export", str(run_path), "--format", fmt, "-o", str(out)]) == 0
    return out


def _assert_columns_equal(got: dict[str, list], run: Run) -> None:
    """Every column of ``run_table(run)`` read back exactly (NaN as NaN or None)."""
    table = run_table(run)
    assert list(got) == list(table)
    for name, expected in table.items():
        values = got[name]
        if expected.dtype.kind == "f":
            back = np.array([np.nan if v is None else float(v) for v in values])  # JSON: "-Infinity", null
            np.testing.assert_array_equal(back, expected, err_msg=name)  # NaN == NaN here, else bit-equal
        else:
            assert list(values) == expected.tolist(), name


def test_the_table_has_every_documented_column(run_path: Path) -> None:
    run = read_run(run_path)
    table = run_table(run)
    assert all(len(c) == len(run.frames) for c in table.values())
    assert [f"pose_{i}" for i in ("tx", "qw")] == [n for n in table if n in ("pose_tx", "pose_qw")]
    assert sum(n.startswith("pose_") for n in table) == 27
    assert sum(n.startswith("joint_") for n in table) == 63
    assert sum(n.startswith("keypoint_") for n in table) == 42
    assert sum(n.startswith("smoothed_pose_") for n in table) == 27
    assert {f"posterior_{m}" for m in run.model_names} <= set(table)
    assert {"latent_0", "error_mm", "wrist_aligned_error_mm", "pixel_error", "ess", "decision"} <= set(table)
    # the joints' columns are the run's joints, keypoint by keypoint
    np.testing.assert_array_equal(table["joint_index_tip_y"], run.joints[:, KEYPOINT_NAMES.index("index_tip"), 1])
    # latents: a free frame has none, an action frame its model's
    free = np.array(run.models) == "free"
    assert np.isnan(table["latent_0"][free]).all() and np.isfinite(table["latent_0"][~free]).all()
    assert np.isfinite(table["error_mm"]).all() and run.scalars is not None


def test_csv_round_trips_to_the_float(run_path: Path, tmp_path: Path) -> None:
    run = read_run(run_path)
    frame = pd.read_csv(_export(run_path, "csv", tmp_path / "run.csv"))
    _assert_columns_equal({c: frame[c].tolist() for c in frame.columns}, run)


def test_parquet_and_json_round_trip_and_to_pandas_matches(run_path: Path, tmp_path: Path) -> None:
    run = read_run(run_path)
    table = pq.read_table(_export(run_path, "parquet", tmp_path / "run.parquet"))
    _assert_columns_equal(table.to_pydict(), run)
    assert json.loads(table.schema.metadata[b"lineage"])["run_id"] == run.lineage["run_id"]
    document = json.loads(_export(run_path, "json", tmp_path / "run.json").read_text())
    assert document["columns"] == list(run_table(run)) and document["lineage"] == run.lineage
    _assert_columns_equal({c: [row[c] for row in document["rows"]] for c in document["columns"]}, run)
    pd.testing.assert_frame_equal(run.to_pandas(), table.to_pandas())


def test_exports_are_byte_identical_and_named_after_the_run(run_path: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        replay_main(["export", "--help"])
    assert "{" + ",".join(FORMATS) + "}" in capsys.readouterr().out  # the command offers every format
    for fmt in FORMATS:
        a = _export(run_path, fmt, tmp_path / f"a{SUFFIXES[fmt]}")
        # the default name: the run's, with the format's ending
        assert replay_main(["export", str(run_path), "--format", fmt, "--force"]) == 0
        assert a.read_bytes() == run_path.with_suffix(SUFFIXES[fmt]).read_bytes(), fmt


def test_mediapipe_normalisation_known_answer() -> None:
    camera = Camera(fx=600.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    joints = np.zeros((1, 21, 3))
    joints[0, :, 2] = 0.5
    joints[0, 0] = (0.0, 0.0, 0.5)  # the wrist on the optical axis
    joints[0, 8] = (0.1, -0.05, 0.6)  # index tip: 10 cm deeper
    keypoints = camera.project(joints)
    got = mediapipe_landmarks(joints, keypoints, camera)
    # x = u / width, y = v / height: the wrist at the principal point is the image's centre
    np.testing.assert_allclose(got[0, 0], (0.5, 0.5, 0.0))
    u, v = 600.0 * 0.1 / 0.6 + 320.0, 500.0 * -0.05 / 0.6 + 240.0
    # z: 0.1 m deeper at 0.5 m, on x's scale: fx * dZ / (Z_wrist * width) = 600 * 0.1 / (0.5 * 640)
    np.testing.assert_allclose(got[0, 8], (u / 640, v / 480, 0.1875))
    # nearer the camera than the wrist is negative, as MediaPipe's z
    joints[0, 8, 2] = 0.4
    assert mediapipe_landmarks(joints, camera.project(joints), camera)[0, 8, 2] < 0


def test_mediapipe_export_is_the_runs_reprojection(run_path: Path, tmp_path: Path) -> None:
    run = read_run(run_path)
    document = json.loads(_export(run_path, "mediapipe", tmp_path / "run.mediapipe.json").read_text())
    assert (document["image_width"], document["image_height"]) == (640, 480)
    first = document["frames"][0]
    assert first["frame"] == int(run.frames[0]) and len(first["hand_landmarks"]) == 1
    landmarks = np.array([[[p["x"], p["y"], p["z"]] for p in f["hand_landmarks"][0]] for f in document["frames"]])
    np.testing.assert_allclose(landmarks[..., :2] * (640, 480), run.keypoints, rtol=1e-15)
    assert (landmarks[:, 0, 2] == 0).all() and math.isclose(first["timestamp_ms"], run.timestamps_ns[0] / 1e6)


def test_bad_inputs_are_one_line_errors(run_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert replay_main(["export", str(DEMO), "--format", "csv", "-o", str(tmp_path / "x.csv")]) == 2
    assert "not a handreplay run" in one_line_error(capsys)
    junk = tmp_path / "junk.run.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"x" * 100)
    assert replay_main(["export", str(junk), "--format", "json"]) == 2
    assert "junk.run.mcap" in one_line_error(capsys)
    assert not (tmp_path / "junk.run.json").exists() and not (tmp_path / "x.csv").exists()
    out = _export(run_path, "csv", tmp_path / "y.csv")
    assert replay_main(["export", str(run_path), "--format", "csv", "-o", str(out)]) == 2
    assert "exists" in one_line_error(capsys)
    assert replay_main(["export", str(tmp_path / "missing.mcap"), "--format", "csv"]) == 2
    assert "missing.mcap" in one_line_error(capsys)


def test_a_run_without_scalars_has_no_error_columns(sample: Path, tmp_path: Path, fake: None) -> None:
    out = tmp_path / "plain.run.mcap"
    assert replay_main(["run", str(sample), "--frames", "0:10", "--no-foxglove", "--no-rrd", "--out", str(out)]) == 0
    run = read_run(out)
    assert run.scalars is None and run.smoothed is None and run.camera is not None
    table = run_table(run)
    assert not {"error_mm", "pixel_error", "ess"} & set(table) and not any(n.startswith("smoothed_") for n in table)
    frame = pd.read_csv(_export(out, "csv", tmp_path / "plain.csv"))
    _assert_columns_equal({c: frame[c].tolist() for c in frame.columns}, run)
