"""replay.sweep and `replay sweep`: resumable, deterministic, the same for any worker count."""

from __future__ import annotations

from pathlib import Path

import pytest
from support import DEMO, one_line_error

from handreplay.common.errors import InputError
from handreplay.formats.run_file import read_lineage
from handreplay.replay.cli import main as replay_main
from handreplay.replay.sweep import find_run, grid, planned_lineage, run_file_name, sweep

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
    # Names a person reads (recording, tracker, seed, occlusion), ended by the run id's first digits
    lineages = {p.name: read_lineage(p) for p in runs}
    assert all(name.startswith(("demo-pf-s", "demo-lm-free-s")) and name.endswith(f"-{lin['run_id'][:8]}.mcap")
               for name, lin in lineages.items())
    assert sum("-drop0.4-" in name for name in lineages) == 4
    assert {find_run(out / "runs", lin["run_id"]) for lin in lineages.values()} == set(runs)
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


def test_run_file_names_read_and_keep_the_identity() -> None:
    from handreplay.replay.pipeline import RunSpec

    spec = RunSpec(Path("data/clip 3.mcap"), "lm-free", seed=2, occlusion="drop=0.4,burst=8",
                   corruption="outliers=0.05:30-80")
    assert run_file_name(spec, "019ec19b9c6d2f7a") == "clip 3-lm-free-s2-drop0.4_burst8-outliers0.05_30_80-019ec19b.mcap"
    assert run_file_name(RunSpec(DEMO, "pf"), "0123456789abcdef") == "demo-pf-s0-01234567.mcap"


def test_an_older_sweeps_hash_named_runs_are_found_and_reused(tmp_path: Path, fake: None,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s"
    argv = ["sweep", str(DEMO), "--out", str(out), "--trackers", "lm-free", "--occlude", "none", "--seeds", "0",
            "--frames", "0:12",
            "--no-timings"]
    assert replay_main(argv) == 0
    (named,) = (out / "runs").glob("*.mcap")
    run_id = read_lineage(named)["run_id"]
    old = named.rename(out / "runs" / f"{run_id}.mcap")  # what sweeps wrote before readable names
    stamp = old.stat().st_mtime_ns
    assert find_run(out / "runs", run_id) == old
    capsys.readouterr()
    assert replay_main(argv) == 0
    assert "(0 run now, 1 reused)" in capsys.readouterr().err
    assert sorted((out / "runs").glob("*.mcap")) == [old] and old.stat().st_mtime_ns == stamp
    assert find_run(out / "runs", "f" * 16) is None


def test_a_sweep_compiles_each_trackers_kernels_once_before_its_workers(tmp_path: Path, fake: None,
                                                                         monkeypatch: pytest.MonkeyPatch,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """Forked workers inherit what the parent compiled: one announced compile, not one silent one a worker."""
    from handreplay.replay import pipeline
    from handreplay.replay import sweep as sweep_module
    from handreplay.tracking.kernels import jit

    compiled: list[str] = []

    def compile_now(self: pipeline.Prepared, *, announce: object = None) -> float:
        compiled.append(self.spec.tracker)
        if callable(announce):
            announce("compiling the tracking kernels (first use only, about 5 s)")
        self.compile_seconds = 2.0
        return 2.0

    monkeypatch.setattr(pipeline.Prepared, "compile", compile_now)
    jobs = grid([DEMO], ["pf", "lm-free"], ["none", "drop=0.4"], [0, 1], priors=ROOT / "recordings" / "priors.npz",
                frames="0:6")
    lines: list[str] = []
    monkeypatch.setattr(jit, "uncached_kernels", lambda: 0)
    assert sweep_module.compile_kernels(jobs, tmp_path / "runs", lines.append) == 0.0 and compiled == []
    monkeypatch.setattr(jit, "uncached_kernels", lambda: 7)
    assert sweep_module.compile_kernels(jobs, tmp_path / "runs", lines.append) == 4.0
    assert sorted(compiled) == ["lm-free", "pf"] and len(lines) == 1  # a tracker once; one line for all
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())  # nothing written
    compiled.clear()
    capsys.readouterr()
    results = sweep_module.sweep_with_bar(jobs[:2], tmp_path / "runs", workers=1, timings=False, desc="sweep")
    assert all(r.metrics is not None for r in results)
    err = capsys.readouterr().err
    assert err.count("sweep: compiling the tracking kernels (first use only, about 5 s)") == 1
