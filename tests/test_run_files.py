"""Runs are first-class files: `recorder info` summarises them, `replay view` renders them without rerunning,
and `iter_run_frames` gives back every frame's full state as the tracker reported it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from support import one_line_error, rrd_columns

from handreplay.formats.run_file import iter_run_frames, read_run
from handreplay.recorder.cli import main as recorder_main
from handreplay.replay.cli import main as replay_main

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path]]:
    tmp = tmp_path_factory.mktemp("runs")
    out = {}
    for tracker, extra in (("pf", ["--particles", "48"]), ("lm", [])):
        run, rrd = tmp / f"{tracker}.run.mcap", tmp / f"{tracker}.rrd"
        assert replay_main(["run", str(DEMO), "--tracker", tracker, *extra, "--frames", "30:60", "--seed", "4",
                            "--occlude", "drop=0.3", "--out", str(run), "--rrd", str(rrd)]) == 0
        out[tracker] = (run, rrd)
    return out


@pytest.mark.parametrize("tracker", ["pf", "lm"])
def test_view_of_a_run_file_is_the_log_replay_run_wrote(runs, tracker: str, tmp_path: Path) -> None:
    run, rrd = runs[tracker]
    again = tmp_path / "again.rrd"
    assert replay_main(["view", str(run), "--out", str(again)]) == 0
    # Same entities and values, timings (perf/step_ms from the stored compute times) included.
    assert rrd_columns(again) == rrd_columns(rrd)


def test_view_finds_a_moved_recording_with_recordings_dir(runs, tmp_path: Path, capsys) -> None:
    run, _ = runs["lm"]
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    shutil.copy(run, tmp_path / "lm.run.mcap")
    # The lineage names the original path, which still exists; a DIR with another file of that name is refused.
    (moved / DEMO.name).write_bytes(b"\x89MCAP0\r\n not the demo")
    assert replay_main(["view", str(tmp_path / "lm.run.mcap"), "--recordings", str(moved),
                        "--out", str(tmp_path / "x.rrd")]) == 0  # falls back to the lineage's path
    assert "not the one this run was made from" not in capsys.readouterr().err


def test_iter_run_frames_gives_back_what_the_tracker_reported(runs) -> None:
    run_path, _ = runs["pf"]
    run, frames = read_run(run_path), list(iter_run_frames(run_path))
    assert [f.frame for f in frames] == list(run.frames)
    assert np.array_equal(np.stack([f.estimate.pose for f in frames]), run.poses)
    assert [f.estimate.decision.model for f in frames] == run.decisions
    assert np.array_equal(np.stack([f.hidden for f in frames]), run.hidden)
    cloud = frames[3].estimate.particles
    assert cloud is not None and cloud.poses.shape == (48, 27) and cloud.weights.sum() == pytest.approx(1, abs=1e-5)
    lm = list(iter_run_frames(runs["lm"][0]))
    assert lm[0].estimate.particles is None and set(lm[0].estimate.fits) == set(read_run(runs["lm"][0]).model_names)


def test_recorder_info_summarises_a_run(runs, capsys) -> None:
    run_path, _ = runs["pf"]
    assert recorder_main(["info", str(run_path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    run = read_run(run_path)
    assert info["kind"] == "run" and info["tracker"] == "pf" and info["seed"] == 4
    assert info["occlusion"] == "drop=0.3" and info["frames"] == [30, 60] and info["frames_written"] == 30
    assert info["run_id"] == run.lineage["run_id"] and info["settings"]["n_particles"] == 48
    assert info["summary"] == run.summary
    assert {t["topic"] for t in info["topics"]} >= {"/run/estimate", "/run/decision", "/run/particles", "/run/scene"}
    assert recorder_main(["info", str(run_path)]) == 0
    text = capsys.readouterr().out
    assert "handreplay run" in text and "tracker:      pf" in text and "time in each" in text
    assert f"sha256 {run.lineage['input']['sha256'][:12]}" in text


def test_a_damaged_run_file_gets_one_line(runs, tmp_path: Path, capsys) -> None:
    run_path, _ = runs["lm"]
    broken = tmp_path / "broken.run.mcap"
    data = bytearray(run_path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    broken.write_bytes(bytes(data))
    assert recorder_main(["info", str(broken)]) == 2
    assert "broken.run.mcap" in one_line_error(capsys)
    assert replay_main(["view", str(broken), "--out", str(tmp_path / "b.rrd")]) == 2
    assert "broken.run.mcap" in one_line_error(capsys) and not (tmp_path / "b.rrd").exists()


def test_a_run_file_given_for_a_recording_is_named_as_one(runs, tmp_path: Path, capsys) -> None:
    run_path, _ = runs["lm"]
    for argv in (["run", str(run_path), "--tracker", "lm-free", "--out", str(tmp_path / "x.run.mcap")],
                 ["train", str(run_path), "--out", str(tmp_path / "p.npz")]):
        assert replay_main(argv) == 2
        assert "is a run file (written by replay run or sweep), not a recording" in one_line_error(capsys)
    assert not list(tmp_path.iterdir())


def test_sweep_rrd_keeps_a_rerun_log_of_every_run_and_renders_reused_ones(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sweep"
    argv = ["sweep", str(DEMO), "--trackers", "lm-free", "--occlude", "none", "--occlude", "drop=0.4",
            "--frames", "0:20", "--no-timings", "--rrd", "--out", str(out)]
    assert replay_main(argv) == 0
    runs = sorted((out / "runs").glob("*.mcap"))
    logs = {p.with_suffix(".rrd") for p in runs}
    assert len(runs) == 2 and all(p.is_file() for p in logs)
    live = {p: rrd_columns(p) for p in logs}
    for p in logs:
        p.unlink()
    assert replay_main(argv) == 0  # resumed: nothing reruns, the logs are rendered from the run files
    assert "2 runs (0 run now, 2 reused)" in capsys.readouterr().err
    assert {p: rrd_columns(p) for p in logs} == live
