"""`replay diff`: two runs compared frame by frame, against independent computations of the same figures."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from support import one_line_error, rrd_columns

from handreplay.formats.recording_io import read_recording
from handreplay.formats.run_file import read_run
from handreplay.replay.cli import main as replay_main
from handreplay.replay.diff import diff_runs, lineage_changes
from handreplay.replay.evaluate import evaluate_file

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("diff")
    out = {}
    for name, args in (("pf", ["--tracker", "pf", "--particles", "48", "--frames", "50:110"]),
                       ("lm", ["--tracker", "lm-free", "--frames", "60:120", "--occlude", "drop=0.3"])):
        out[name] = tmp / f"{name}.run.mcap"
        assert replay_main(["run", str(DEMO), *args, "--no-rrd", "--no-timings", "--out", str(out[name])]) == 0
    return out


def test_a_run_against_a_copy_of_itself_differs_nowhere(runs, tmp_path: Path, capsys) -> None:
    copy = tmp_path / "copy.run.mcap"
    shutil.copy(runs["pf"], copy)
    diff = diff_runs(runs["pf"], copy)
    assert not diff.difference_mm.any() and not diff.decisions_differ.any()
    assert diff.summary()["first_divergence"] is None and diff.lineage_changes == {}
    capsys.readouterr()
    assert replay_main(["diff", str(runs["pf"]), str(copy), "--fail-above", "0"]) == 0
    assert "none: estimates within 10 mm" in capsys.readouterr().out


def test_per_frame_figures_match_independent_computations(runs) -> None:
    diff = diff_runs(runs["pf"], runs["lm"], tolerance_mm=4.0)
    a, b = read_run(runs["pf"]), read_run(runs["lm"])
    assert list(diff.frames) == list(range(60, 110))  # the frames both hold
    ja = a.joints[np.isin(a.frames, diff.frames)]
    jb = b.joints[np.isin(b.frames, diff.frames)]
    expected = np.array([np.mean([np.linalg.norm(p - q) for p, q in zip(x, y, strict=True)]) for x, y in zip(ja, jb, strict=True)])
    assert np.allclose(diff.difference_mm, 1000 * expected)
    # Errors: the per-frame wrist-aligned error replay eval computes for each run.
    for series, run_path in ((diff.error_a_mm, runs["pf"]), (diff.error_b_mm, runs["lm"])):
        s = evaluate_file(run_path).series
        assert np.allclose(series, s.wa_mm[np.isin(s.frames, diff.frames)])
    first = int(diff.frames[np.argmax(diff.difference_mm > 4.0)]) if (diff.difference_mm > 4.0).any() else None
    assert diff.summary()["first_estimate_divergence"] == first
    labels = read_recording(DEMO).labels
    assert diff.labels == [labels[i] for i in diff.frames]
    assert diff.regression("error") == pytest.approx(np.mean(diff.error_b_mm - diff.error_a_mm))


def test_lineage_changes_name_what_made_the_runs_differ() -> None:
    a = {"tracker": "pf", "seed": 1, "run_id": "x", "input": {"path": "a/demo.mcap", "sha256": "s"},
         "settings": {"sigma": 1.0, "n": 5}}
    b = {"tracker": "pf", "seed": 2, "run_id": "y", "input": {"path": "b/demo.mcap", "sha256": "s"},
         "settings": {"sigma": 2.0, "n": 5}}
    assert lineage_changes(a, b) == {"seed": (1, 2), "settings.sigma": (1.0, 2.0)}


def test_cli_json_png_rrd_and_the_regression_exit_code(runs, tmp_path: Path, capsys) -> None:
    png, rrd = tmp_path / "d.png", tmp_path / "d.rrd"
    rc = replay_main(["diff", str(runs["pf"]), str(runs["lm"]), "--json", "--png", str(png), "--rrd", str(rrd),
                      "--fail-above", "0.001"])
    assert rc == 1  # the estimates differ by far more than 1 um
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["common_frames"] == 50 and len(report["per_frame"]["difference_mm"]) == 50
    assert report["lineage_changes"]["tracker"] == ["pf", "lm-free"]
    assert "exceeds --fail-above" in captured.err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    entities = rrd_columns(rrd)
    for entity in ("/world/diff/a", "/world/diff/b", "/world/diff/ground_truth", "/world/camera/a",
                   "/diff/error/a", "/diff/error/b", "/diff/distance/estimates", "/diff/decisions"):
        assert entity in entities, entity
    assert entities["/diff/distance/estimates"]["frame"] == list(range(60, 110))
    # B is the prior-free lm under occlusion, A the pf: "error" compares B's mean error with A's.
    value = float(np.mean(np.array(report["per_frame"]["error_b_mm"]) - np.array(report["per_frame"]["error_a_mm"])))
    threshold = value + 0.5
    assert replay_main(["diff", str(runs["pf"]), str(runs["lm"]), "--fail-on", "error",
                        "--fail-above", str(threshold)]) == 0


def test_runs_of_different_recordings_are_refused(runs, tmp_path: Path, capsys) -> None:
    other = tmp_path / "other.run.mcap"
    train = ROOT / "recordings" / "train" / "synth-s00.mcap"
    assert replay_main(["run", str(train), "--tracker", "lm-free", "--frames", "0:5", "--no-rrd", "--out",
                        str(other)]) == 0
    capsys.readouterr()
    assert replay_main(["diff", str(runs["pf"]), str(other)]) == 2
    assert "different recordings" in one_line_error(capsys)
    assert replay_main(["diff", str(runs["pf"]), str(DEMO)]) == 2  # a recording is not a run
    assert "not a handreplay run" in one_line_error(capsys)
