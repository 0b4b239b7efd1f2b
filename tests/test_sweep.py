"""replay.sweep, `replay sweep` and `replay experiments`: resumable, deterministic, the same for any worker count."""

from __future__ import annotations

from pathlib import Path

import pytest
from support import DEMO, one_line_error

from handreplay.common.errors import InputError
from handreplay.formats.run_file import read_lineage
from handreplay.replay.cli import main as replay_main
from handreplay.replay.sweep import grid, planned_lineage, sweep

ROOT = Path(__file__).resolve().parents[1]


def _sweep_argv(out: Path, *extra: str) -> list[str]:
    return ["sweep", str(DEMO), "--out", str(out), "--trackers", "pf,lm-free", "--occlude", "none",
            "--occlude", "drop=0.4", "--seeds", "0,1", "--frames", "0:24", "--no-timings", *extra]


@pytest.mark.slow
def test_a_second_sweep_runs_nothing_and_gives_the_same_tables(tmp_path: Path, fake: None,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s"
    assert replay_main(_sweep_argv(out)) == 0
    first = {name: (out / name).read_bytes() for name in ("summary.md", "summary.csv", "runs.csv")}
    runs = sorted((out / "runs").glob("*.mcap"))
    assert len(runs) == 2 * 2 * 2
    assert {p.stem for p in runs} == {read_lineage(p)["run_id"] for p in runs}
    stamps = {p: p.stat().st_mtime_ns for p in runs}
    capsys.readouterr()
    assert replay_main(_sweep_argv(out)) == 0
    assert "(0 run now, 8 reused)" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in runs} == stamps
    assert {name: (out / name).read_bytes() for name in first} == first


def test_workers_change_nothing_and_reruns_are_bit_identical(tmp_path: Path, fake: None) -> None:
    jobs = grid([DEMO], ["pf", "lm-free"], ["drop=0.3,burst=4"], [0, 3], priors=ROOT / "recordings" / "priors.npz",
                frames="5:25")
    one = sweep(jobs, tmp_path / "one", workers=1, timings=False)
    two = sweep(jobs, tmp_path / "two", workers=2, timings=False)
    assert [r.job for r in one] == jobs and [r.job for r in two] == jobs
    for a, b in zip(one, two, strict=True):
        assert a.path.name == b.path.name and a.path.read_bytes() == b.path.read_bytes()
        assert a.metrics is not None and b.metrics is not None and a.metrics.values.keys() == b.metrics.values.keys()
        assert all(a.metrics.values[k] == b.metrics.values[k] or a.metrics.counts[k] == 0 for k in a.metrics.values)


def test_the_planned_run_id_is_the_one_replay_run_writes(tmp_path: Path, fake: None) -> None:
    (job,) = grid([DEMO], ["pf"], ["fingers=0.5:10"], [4], priors=ROOT / "recordings" / "priors.npz", frames="0:12",
                  particles=77)
    out = tmp_path / "r.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "pf", "--particles", "77", "--seed", "4", "--occlude",
                        "fingers=0.5:10", "--frames", "0:12", "--no-rrd", "--out", str(out)]) == 0
    assert planned_lineage(job)["run_id"] == read_lineage(out)["run_id"]


def test_bad_grids_are_refused() -> None:
    with pytest.raises(InputError, match="unknown tracker"):
        grid([DEMO], ["kalman"], ["none"], [0])
    with pytest.raises(InputError, match="occlusion 'drop=2'"):
        grid([DEMO], ["pf"], ["drop=2"], [0])


def test_sweep_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert replay_main(["sweep", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in one_line_error(capsys)
    assert replay_main(["sweep", str(DEMO), "--out", str(tmp_path / "o"), "--seeds", "a"]) == 2
    assert "--seeds" in one_line_error(capsys)
    # An output folder that is a file, or lies below one: one line before any run.
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for out in (a_file, a_file / "sub"):
        assert replay_main(["sweep", str(DEMO), "--trackers", "lm-free", "--occlude", "none", "--frames", "0:3",
                            "--out", str(out)]) == 2
        error = one_line_error(capsys)
        assert "a_file" in error and "is a file, not a folder (the output folder)" in error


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
    argv = ["experiments", str(toml), "--cache", str(tmp_path / "cache"), "--docs", str(docs), "--jobs", "1",
            "--data", str(tmp_path)]
    assert replay_main(argv) == 0
    text = (docs / "RESULTS.md").read_text()
    assert "## Figures against the target" in text
    assert "| synthetic | `fingers=0.6:10`: occluded keypoints' WA error vs lm-free" in text
    assert "### Ablation: synthetic" in text and "| pf-free |" in text and "| floor plus the TRUE hand rotation |" in text
    assert "Not run: data not found" in text and "replay experiments" in text
    for name in ("results/synthetic_summary.csv", "results/synthetic_runs.csv",
                 "figures/results_synthetic_error_vs_occlusion.png", "figures/results_synthetic_error_over_time.png",
                 "figures/results_synthetic_confusion.png"):
        assert (docs / name).is_file(), name
    csv = (docs / "results" / "synthetic_runs.csv").read_bytes()
    assert replay_main(argv) == 0
    assert (docs / "results" / "synthetic_runs.csv").read_bytes() == csv


def test_experiments_with_two_hand_shapes_judge_the_first_and_compare_them(tmp_path: Path, fake: None) -> None:
    toml = tmp_path / "e.toml"
    toml.write_text(f"""
title = "shapes"
trackers = ["lm-free"]
seeds = [0]
occlusions = ["none"]
shapes = ["estimate", "recording"]

[[experiment]]
name = "synthetic"
recordings = ["{DEMO.relative_to(ROOT)}"]
priors = "recordings/priors.npz"
frames = "0:20"
""")
    docs = tmp_path / "docs"
    argv = ["experiments", str(toml), "--cache", str(tmp_path / "cache"), "--docs", str(docs), "--jobs", "1"]
    assert replay_main(argv) == 0
    text = (docs / "RESULTS.md").read_text()
    assert "## Hand shape estimated from the keypoints, and lost tracks" in text
    assert "## Figures against the target, hand shape `recording`" in text  # the targets again, other shape
    assert "| synthetic | lm-free |" in text
    assert "| lm-free | estimate | none |" in text and "| lm-free | recording | none |" in text
    runs = (docs / "results" / "synthetic_runs.csv").read_text().splitlines()
    assert len(runs) == 1 + 2 and "shape" in runs[0].split(",")
    toml.write_text(toml.read_text().replace('shapes = ["estimate", "recording"]', 'shapes = ["guess"]'))
    assert replay_main(argv) == 2


def test_a_worker_with_other_priors_at_the_planned_path_refuses_the_job(tmp_path: Path, fake: None) -> None:
    # Jobs name the priors by path and carry their sha256 from where the grid was made (docs/API.md):
    # a worker that finds another file at that path must not track with it.
    import dataclasses

    from handreplay.formats.priors_file import load_priors, save_priors

    priors = tmp_path / "p.npz"
    original = load_priors(ROOT / "recordings" / "priors.npz")
    save_priors(priors, original)
    jobs = grid([DEMO], ["pf", "lm-free"], ["none"], [0], priors=priors, frames="0:6")
    save_priors(priors, dataclasses.replace(original, code_version={"other": "build"}), overwrite=True)
    pf, free = sweep(jobs, tmp_path / "runs", timings=False)
    assert pf.metrics is None and not pf.ran and not pf.path.exists()
    assert "the sweep was planned with" in (pf.error or "")
    assert free.metrics is not None and free.ran  # a tracker without priors does not care


def test_experiment_jobs_plan_the_main_ablation_and_smoothing_grids(tmp_path: Path) -> None:
    from handreplay.replay.experiments import Experiment, experiment_jobs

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
    from handreplay.replay.experiments import pooled_rows
    from handreplay.replay.sweep import Job, JobResult

    def result(smooth: str | None, seed: int, name: str) -> JobResult:
        job = grid([DEMO], ["lm"], ["none"], [seed], frames="0:6", smooth=smooth, group="g")[0]
        return JobResult(Job(job.spec, "g"), Path(name), True, f"{name}-filtered",  # type: ignore[arg-type]
                         smoothed=f"{name}-smoothed" if smooth else None)  # type: ignore[arg-type]

    results = [result(None, 0, "plain0"), result("interval", 0, "rts0"), result("lag=5", 0, "lag0"),
               result("interval", 1, "rts1")]  # seed 1 has no unsmoothed twin: its filtered row stays
    assert pooled_rows(results) == ["plain0-filtered", "rts1-filtered", "rts0-smoothed", "lag0-smoothed",
                                    "rts1-smoothed"]
