"""experiments/report.py, the repository's report (docs/RESULTS.md): the tables and figures it writes,
the runs it plans, the rows it pools. Its code is not part of the package; it imports its siblings
from its own folder, as `python experiments/report.py` does."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from support import DEMO

from handreplay.replay.sweep import Job, JobResult, grid

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import report  # noqa: E402 - from the folder just put on the path
from experiment_grid import Experiment, experiment_jobs, load_config, pooled_rows  # noqa: E402


def _synthetic_experiment(recording: Path | None = None) -> str:
    """The one experiment these report tests run: 20 frames of ``recording`` (the demo by default)."""
    name = DEMO.relative_to(ROOT) if recording is None else recording
    return f"""
[[experiment]]
name = "synthetic"
recordings = ["{name}"]
priors = "recordings/priors.npz"
frames = "0:20"
"""


@pytest.mark.slow
def test_experiments_write_the_report_tables_and_figures(tmp_path: Path, fake: None) -> None:
    toml = tmp_path / "e.toml"
    toml.write_text(f"""
title = "test"
trackers = ["pf", "lm-free"]
seeds = [0]
occlusions = ["none", "drop=0.4", "fingers=0.6:10"]
persistent = ["fingers=0.6:10"]

[ablation]
trackers = ["pf-free"]
occlusions = ["none", "fingers=0.6:10"]

[[experiment]]
name = "synthetic"
recordings = ["{DEMO.relative_to(ROOT)}"]
priors = "recordings/priors.npz"
frames = "0:20"
recognition_target = 0.9
plot_occlusion = "fingers=0.6:10"
targets = [{{occlusion = "fingers=0.6:10", metric = "occ_wa_mpjpe_mm", kind = "reduction", pf = 0.35}}]

[[experiment]]
name = "real"
data = "nowhere"
""")
    docs = tmp_path / "docs"
    argv = [str(toml), "--cache", str(tmp_path / "cache"), "--docs", str(docs), "--jobs", "1",
            "--data", str(tmp_path)]
    assert report.main(argv) == 0
    text = (docs / "RESULTS.md").read_text()
    assert "## Figures against the target" in text
    assert "| synthetic | `fingers=0.6:10`: occluded keypoints' WA error vs lm-free" in text
    assert "### Ablation: synthetic" in text and "| pf-free |" in text and "| floor plus the TRUE hand rotation |" in text
    assert "Not run: data not found" in text and "python experiments/report.py" in text
    for name in ("results/synthetic_summary.csv", "results/synthetic_runs.csv",
                 "figures/results_synthetic_error_vs_occlusion.png", "figures/results_synthetic_error_over_time.png",
                 "figures/results_synthetic_confusion.png"):
        assert (docs / name).is_file(), name
    csv = (docs / "results" / "synthetic_runs.csv").read_bytes()
    assert report.main(argv) == 0
    assert (docs / "results" / "synthetic_runs.csv").read_bytes() == csv


def test_experiments_with_two_hand_shapes_judge_the_first_and_compare_them(tmp_path: Path, fake: None) -> None:
    toml = tmp_path / "e.toml"
    toml.write_text("""
title = "shapes"
trackers = ["lm-free"]
seeds = [0]
occlusions = ["none"]
shapes = ["estimate", "recording"]

""" + _synthetic_experiment())
    docs = tmp_path / "docs"
    argv = [str(toml), "--cache", str(tmp_path / "cache"), "--docs", str(docs), "--jobs", "1"]
    assert report.main(argv) == 0
    text = (docs / "RESULTS.md").read_text()
    assert "## Hand shape estimated from the keypoints, and lost tracks" in text
    assert "## Figures against the target, hand shape `recording`" in text  # the targets again, other shape
    assert "| synthetic | lm-free |" in text
    assert "| lm-free | estimate | none |" in text and "| lm-free | recording | none |" in text
    runs = (docs / "results" / "synthetic_runs.csv").read_text().splitlines()
    assert len(runs) == 1 + 2 and "shape" in runs[0].split(",")
    toml.write_text(toml.read_text().replace('shapes = ["estimate", "recording"]', 'shapes = ["guess"]'))
    assert report.main(argv) == 2


def test_experiment_jobs_plan_the_main_ablation_and_smoothing_grids(tmp_path: Path) -> None:
    recs = [tmp_path / f"subject-0{s}_{o}_{k:04d}.mcap" for s in (8, 9) for o in ("a", "b") for k in (1, 2)]
    exp = Experiment("x", "x", "", recs, ROOT / "recordings" / "priors.npz", None, None, {})
    config = {"trackers": ["lm", "lm-free"], "occlusions": ["none", "drop=0.4"], "seeds": [0, 1], "particles": 10,
              "shapes": ["estimate", "recording"], "secondary_shape_occlusions": ["none"],
              "ablation": {"trackers": ["lm-thesis"], "occlusions": ["drop=0.4"], "per_pair": 1},
              "smoothing": {"smooth": {"lm": ["interval", "lag=5"], "pf": ["interval"]}, "occlusions": ["none"],
                            "per_pair": 1}}
    jobs = experiment_jobs(exp, config)
    main = [j for j in jobs if j.spec.tracker in ("lm", "lm-free") and j.spec.smooth is None]
    assert len(main) == 8 * (2 * 2 + 1 * 2) * 2  # recordings x (occlusions of the first shape + of the second) x trackers
    assert {j.spec.occlusion for j in main if j.spec.shape == "recording"} == {"none"}
    ablation = [j for j in jobs if j.spec.tracker == "lm-thesis"]
    assert len(ablation) == 4 * 2 and {j.spec.recording.name[-9:] for j in ablation} == {"0001.mcap"}
    smoothed = [j for j in jobs if j.spec.smooth is not None]
    assert sorted({(j.spec.tracker, j.spec.smooth) for j in smoothed}) == [("lm", "interval"), ("lm", "lag=5"),
                                                                         ("pf", "interval")]
    assert len(smoothed) == 3 * 4 * 2 and all(j.spec.shape == "estimate" for j in smoothed)


def test_a_smoothed_runs_filtered_row_is_pooled_once() -> None:
    # The filter does not depend on the smoothing: a smoothed run's filtered row equals its unsmoothed twin's,
    # and pooling both would weigh the smoothing grid's recordings twice in every filtered figure.
    def result(smooth: str | None, seed: int, name: str) -> JobResult:
        job = grid([DEMO], ["lm"], ["none"], [seed], frames="0:6", smooth=smooth, group="g")[0]
        return JobResult(Job(job.spec, "g"), Path(name), True, f"{name}-filtered",  # type: ignore[arg-type]
                         smoothed=f"{name}-smoothed" if smooth else None)  # type: ignore[arg-type]

    results = [result(None, 0, "plain0"), result("interval", 0, "rts0"), result("lag=5", 0, "lag0"),
               result("interval", 1, "rts1")]  # seed 1 has no unsmoothed twin: its filtered row stays
    assert pooled_rows(results) == ["plain0-filtered", "rts1-filtered", "rts0-smoothed", "lag0-smoothed",
                                    "rts1-smoothed"]


def test_a_cached_import_is_redone_when_the_code_that_wrote_it_changed(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    # Issue 27 item 8: a cache keyed by the command alone kept recordings that older code wrote.
    import experiment_data

    out, marker, calls = tmp_path / "out.mcap", tmp_path / "out.imported.json", []

    def action() -> None:
        calls.append(1)
        out.write_bytes(b"x")

    digest = experiment_data.code_digest(experiment_data.IMPORT_CODE)
    assert digest == experiment_data.code_digest(list(experiment_data.IMPORT_CODE)) and len(digest) == 12
    assert digest != experiment_data.code_digest(experiment_data.TRAIN_CODE)
    argv = ["import", "stb", "somewhere"]
    experiment_data._import(argv, out, marker, lambda line: None, action)
    experiment_data._import(argv, out, marker, lambda line: None, action)
    assert len(calls) == 1  # same command, same code: reused
    monkeypatch.setattr(experiment_data, "code_digest", lambda parts: "changed")
    experiment_data._import(argv, out, marker, lambda line: None, action)
    assert len(calls) == 2  # the importer's code changed: imported again


def test_an_experiment_file_that_is_a_fifo_is_refused_at_once(tmp_path: Path) -> None:
    import os

    from handreplay.common.errors import InputError

    fifo = tmp_path / "results.toml"
    os.mkfifo(fifo)  # a plain open() would wait for a writer forever
    with pytest.raises(InputError, match="FIFO"):
        load_config(fifo)
    with pytest.raises(InputError, match="no such file"):
        load_config(tmp_path / "missing.toml")


def _detector_config() -> dict:
    return {"trackers": ["lm", "lm-free"], "occlusions": ["none", "drop=0.4"], "seeds": [0, 1], "particles": 10,
            "shapes": ["recording", "estimate"],
            "detectors": {"corruptions": ["outliers=0.05:30-80", "swap=0.1", "jitter=3"],
                          "secondary_shape_corruptions": ["swap=0.1"],
                          "smooth": {"trackers": ["lm"], "corruptions": ["jitter=3"]},
                          "ablation": {"corruptions": ["swap=0.1"], "variants": ["lm-no-aside"], "per_pair": 1}}}


def test_the_detector_grid_runs_whole_recordings_in_its_own_group_and_shares_clean_runs(tmp_path: Path) -> None:
    from experiment_grid import detector_group, results_of, unique_jobs

    recs = [tmp_path / f"subject-0{s}_{o}_{k:04d}.mcap" for s in (8, 9) for o in ("a",) for k in (1, 2)]
    exp = Experiment("x", "x", "", recs, ROOT / "recordings" / "priors.npz", None, None, {},
                     spans={r.name: (3, 50) for r in recs})
    jobs = experiment_jobs(exp, _detector_config())
    det = [j for j in jobs if j.group == detector_group("x")]
    plain = [j for j in det if j.spec.outliers and j.spec.smooth is None and j.spec.tracker in ("lm", "lm-free")]
    # recordings x seeds x trackers x (clean + 3 models for the first shape, clean + 1 for the second)
    assert len(plain) == 4 * 2 * 2 * (4 + 2)
    assert {j.spec.frames for j in det} == {"3:"}  # from the first whole-hand frame to the end
    assert {j.spec.corruption for j in plain if j.spec.shape == "estimate"} == {"none", "swap=0.1"}
    smoothed = [j for j in det if j.spec.smooth is not None]
    assert {(j.spec.tracker, j.spec.corruption) for j in smoothed} == {("lm", "none"), ("lm", "jitter=3")}
    ungated = [j for j in det if not j.spec.outliers]
    assert {j.spec.tracker for j in ungated} == {"lm", "lm-free"} and len(ungated) == 2 * 2 * 2 * 2  # per_pair 1
    assert {j.spec.tracker for j in det if j.spec.tracker.endswith("-no-aside")} == {"lm-no-aside"}
    # The main grid's clean runs over the same frames are the detector grid's: swept once, reported in both.
    unique = unique_jobs(jobs)
    shared = {j.spec for j in jobs if j.group == "x"} & {j.spec for j in det}
    assert shared and len(unique) == len(jobs) - len(shared)
    fake_results = [JobResult(j, Path("run.mcap"), True, None) for j in unique]
    regrouped = results_of(jobs, fake_results)
    assert [r.job for r in regrouped] == jobs


def test_runs_without_the_gate_are_named_apart_in_the_pooled_rows() -> None:
    from handreplay.replay.evaluate import FrameSeries, RunMetrics

    def result(outliers: bool) -> JobResult:
        job = grid([DEMO], ["lm"], ["none"], [0], frames="0:6", outliers=outliers, group="g")[0]
        metrics = RunMetrics({"tracker": "lm", "group": "g"}, {}, {}, None)  # type: ignore[arg-type]
        return JobResult(job, Path("r.mcap"), True, metrics)

    rows = pooled_rows([result(True), result(False)])
    assert [r.info["tracker"] for r in rows] == ["lm", "lm/no-gate"]
    assert [r.info["tracker"] for r in pooled_rows([result(False)] * 2)][0] == "lm/no-gate"  # named once
    assert FrameSeries  # the rows' series type, left out of this test


def test_a_ratio_cell_reads_as_ratio_interval_and_seed_spread() -> None:
    from results_detectors import format_ratio

    assert format_ratio({"change": 0.07, "low": 0.03, "high": 0.12, "seed_std": 0.02}) == "x1.07 [1.03, 1.12] ±0.02"
    assert format_ratio({"change": -0.1, "low": float("nan"), "high": float("nan"), "seed_std": 0.0}) == "x0.90"
    assert format_ratio({"change": float("nan")}) == "-"


def test_the_report_has_a_detector_section_and_keeps_its_runs_out_of_the_main_tables(tmp_path: Path,
                                                                                      fake: None) -> None:
    toml = tmp_path / "e.toml"
    toml.write_text("""
title = "detectors"
trackers = ["lm", "pf", "lm-free"]
seeds = [0]
particles = 20
occlusions = ["none"]

[detectors]
corruptions = ["outliers=0.05:30-80", "swap=0.1"]
whole = false  # the experiment's 20 frames, not the demo's 806
targets = [{corruption = "outliers=0.05:30-80", ratio = 1.3},
           {corruption = "swap=0.1", ratio = 1.1, no_worse_than = "lm-free"}]

[detectors.ablation]
corruptions = ["outliers=0.05:30-80"]

""" + _synthetic_experiment())
    docs = tmp_path / "docs"
    argv = [str(toml), "--cache", str(tmp_path / "cache"), "--docs", str(docs), "--jobs", "1"]
    assert report.main(argv) == 0
    text = (docs / "RESULTS.md").read_text()
    assert "## Detector-like errors" in text and "### Detector errors: synthetic" in text
    assert "| synthetic | `recording` | `outliers=0.05:30-80` | ≤ x1.3 |" in text
    assert "(vs lm-free: lm x" in text and "| lm/no-gate | without the outlier gate" in text
    assert "#### What each defence buys: synthetic" in text
    # The main tables pool only the main grid: one clean run per tracker, the experiment's 20 frames.
    runs = (docs / "results" / "synthetic_runs.csv").read_text().splitlines()
    assert len(runs) == 1 + 3


def _views_config() -> dict:
    return {"trackers": ["lm", "lm-free"], "occlusions": ["none", "fingers=0.6:15"], "seeds": [0, 1], "particles": 10,
            "shapes": ["recording", "estimate"], "secondary_shape_occlusions": ["none", "fingers=0.6:15"],
            "views": {"trackers": ["lm"], "occlusions": ["none", "fingers=0.6:15"],
                      "x": {"cameras": [1, 2, 4], "per_pair": 1}}}


def test_the_views_grid_fuses_the_copies_in_groups_of_their_own_and_reuses_the_one_camera_runs(tmp_path: Path) -> None:
    from experiment_grid import in_camera, unique_jobs, view_group

    from handreplay.tracking.occlusion import parse_occlusion

    recs = [tmp_path / f"subject-0{s}_a_{k:04d}.mcap" for s in (8, 9) for k in (1, 2)]
    base = [r for r in recs if r.name.endswith("0001.mcap")]
    copies = {n: [tmp_path / f"x-cameras{n}" / r.name for r in base] for n in (2, 4)}
    exp = Experiment("x", "x", "", recs, ROOT / "recordings" / "priors.npz", "0:30", None, {},
                     spans={r.name: (3, 50) for r in recs}, views={1: base, **copies})
    config = _views_config()
    jobs = experiment_jobs(exp, config)
    views = {n: [j for j in jobs if j.group == view_group("x", n)] for n in (1, 2, 4)}
    # per camera count: recordings x shapes x occlusions x seeds x trackers
    assert all(len(v) == 2 * 2 * 2 * 2 * 1 for v in views.values())
    assert {j.spec.cameras for j in views[1]} == {None} and {j.spec.cameras for j in views[4]} == {4}
    assert {j.spec.recording for j in views[2]} == set(copies[2])
    assert {j.spec.frames for j in jobs} == {"3:33"}  # the experiment's frames, from the first whole-hand frame
    # The finger occlusion: in the only view with one camera, in camera 1 alone with more.
    assert {j.spec.occlusion for j in views[1]} == {"none", "fingers=0.6:15"}
    assert {j.spec.occlusion for j in views[4]} == {"none", "cam1:fingers=0.6:15"}
    # The one-camera runs are the main grid's: the same RunSpecs, swept once.
    main = {j.spec for j in jobs if j.group == "x"}
    assert {j.spec for j in views[1]} <= main
    assert len(unique_jobs(jobs)) == len(jobs) - len(views[1])
    assert in_camera("drop=0.4,burst=10", 2) == "cam2:drop=0.4,cam2:burst=10" and in_camera("none", 1) == "none"
    assert str(parse_occlusion(in_camera("drop=0.4,burst=10", 2))) == "cam2:drop=0.4,cam2:burst=10"
    assert experiment_jobs(exp, {**config, "views": {}}) == [j for j in jobs if not j.group.startswith("x/")]


def test_a_views_table_that_names_no_experiment_or_a_missing_camera_is_refused(tmp_path: Path) -> None:
    from handreplay.common.errors import InputError

    toml = tmp_path / "e.toml"
    head = '[[experiment]]\nname = "synthetic"\nrecordings = ["recordings/demo.mcap"]\n'
    for views, message in (('[views.other]\ncameras = [1, 2]', "no experiment named 'other'"),
                           ('[views.synthetic]\ncameras = [1, 0]', "distinct counts >= 1"),
                           ('[views]\nhidden_camera = 2\n[views.synthetic]\ncameras = [1, 2]', "not a camera")):
        toml.write_text(head + views + "\n")
        with pytest.raises(InputError, match=message):
            load_config(toml)


def test_the_absolute_error_against_wa_pools_each_runs_sums() -> None:
    from results_views import metric_ratio

    from handreplay.replay.evaluate import RunMetrics

    def row(recording: str, seed: int, mpjpe: float, wa: float, frames: int) -> RunMetrics:
        return RunMetrics({"recording": recording, "seed": seed}, {"mpjpe_mm": mpjpe, "wa_mpjpe_mm": wa},
                          {"mpjpe_mm": 21 * frames, "wa_mpjpe_mm": 20 * frames}, None)  # type: ignore[arg-type]

    rows = [row("a", 0, 4.0, 2.0, 10), row("b", 0, 9.0, 3.0, 30), row("a", 1, 4.0, 2.0, 10), row("b", 1, 9.0, 3.0, 30)]
    r = metric_ratio(rows, "mpjpe_mm", "wa_mpjpe_mm", samples=200)
    assert r["change"] + 1 == pytest.approx((4 * 10 + 9 * 30) / 40 / ((2 * 10 + 3 * 30) / 40))
    assert r["seed_std"] == pytest.approx(0.0) and 2.0 - 1 <= r["low"] <= r["change"] <= r["high"] <= 3.0 - 1
    one = metric_ratio(rows[:1], "mpjpe_mm", "wa_mpjpe_mm")
    assert one["change"] == pytest.approx(1.0) and one["low"] != one["low"]  # one recording: no interval


def test_the_report_has_a_views_section_from_n_camera_copies_it_makes(tmp_path: Path, fake: None) -> None:
    import experiment_data

    synth = ["--actions", "tripod", "--free-frames", "12,14"]
    recording = tmp_path / "small.mcap"
    experiment_data._synth(["synth", *synth, "--out", str(recording)])
    toml = tmp_path / "e.toml"
    toml.write_text(f"""
title = "views"
trackers = ["lm", "lm-free"]
seeds = [0]
occlusions = ["none", "fingers=0.6:5"]
shapes = ["recording", "estimate"]

[views]
occlusions = ["none", "fingers=0.6:5"]

[views.synthetic]
cameras = [1, 2]
synth = {synth!r}
targets = {{shape = 1.15, absolute = 1.5, hidden = 1.2, lost = 0}}

""".replace("'", '"') + _synthetic_experiment(recording))
    docs, cache = tmp_path / "docs", tmp_path / "cache"
    argv = [str(toml), "--cache", str(cache), "--docs", str(docs), "--jobs", "1"]
    assert report.main(argv) == 0
    text = (docs / "RESULTS.md").read_text()
    assert "## One camera against two and four" in text and "### Cameras: synthetic" in text
    assert "| synthetic | 2 cameras, `estimate`: WA error against the `recording` shape's | ≤ x1.15 |" in text
    assert "| synthetic | 2 cameras, `recording`, `cam1:fingers=0.6:5`: WA error against the unoccluded" in text
    assert "2 cameras: 1/1 with the same keypoints" in text  # camera 0 of the copy is the recording
    assert "| synthetic | 2 cameras, `estimate`: runs with a lost track (no occlusion) | none |" in text
    assert "| lm | `estimate` | 2 |" in text and "| lm-free | `recording` | 1 |" in text
    assert (cache / "synthetic-cameras2" / "small.mcap").is_file()
    # The main tables pool the main grid only: trackers x occlusions x shapes, the copies' runs left out.
    runs = (docs / "results" / "synthetic_runs.csv").read_text().splitlines()
    assert len(runs) == 1 + 2 * 2 * 2
