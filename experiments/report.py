"""Regenerate docs/RESULTS.md: ``python experiments/report.py experiments/results.toml [--quick]``.

One command prepares what the experiments need (imports DexYCB and STB into a cache folder
outside the checkout and trains the DexYCB subjects 01-07 priors, each step skipped when its
output exists from the same inputs: ``experiment_data``), runs one resumable sweep over all
experiments (``experiment_grid`` plans it, ``replay.sweep`` runs it), and writes ``docs/RESULTS.md``
with the tables, the figures against the targets, the data and code versions, the command and
the wall time, plus ``docs/results/*.csv`` and ``docs/figures/results_*.png``
(``results_markdown``).

This is the repository's research tooling, not part of the installed package: the report's
targets, its ablation of the thesis's variants and its ``docs/`` layout are this repository's.
What a user of the package needs for a grid of runs with tables and plots is ``replay sweep``.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from experiment_data import DEFAULT_CACHE, DEFAULT_DATA, ROOT, prepare_experiment, prepare_views
from experiment_grid import experiment_jobs, load_config, pooled_rows, results_of, unique_jobs
from results_markdown import Report

from handreplay.common import signals
from handreplay.common.atomic import make_folder
from handreplay.common.cli import run_cli
from handreplay.common.errors import InputError
from handreplay.common.provenance import code_version
from handreplay.replay.sweep import Job, JobResult, sweep_with_bar

PROG = "experiments/report.py"


@dataclass(frozen=True)
class ExperimentsSpec:
    """The experiment file and where things go.

    Parameters
    ----------
    file : path
        Experiment definition (.toml, e.g. ``experiments/results.toml``).
    quick : bool
        Smoke test: the file's ``[quick]`` sizes; the report goes to ``CACHE/quick-docs`` unless ``docs`` is given.
    data : path, optional
        Real data folder (default: ``$HANDREPLAY_DATA`` or ``DEFAULT_DATA``).
    cache : path, optional
        Imports, priors and runs (default: ``DEFAULT_CACHE``).
    docs : path, optional
        Report folder (default: ``docs/`` of the checkout).
    jobs : int
        Local worker processes.
    scheduler : str, optional
        A Dask scheduler address to run the sweep on instead (``replay.sweep``).
    force : bool
        Rerun every run (imports and priors are still reused).
    """

    file: Path
    quick: bool = False
    data: Path | None = None
    cache: Path | None = None
    docs: Path | None = None
    jobs: int = 1
    scheduler: str | None = None
    force: bool = False

    def command(self) -> str:
        """The command line the report names."""
        return shlex.join(["python", PROG, str(self.file)] + (["--quick"] if self.quick else []))


@dataclass(frozen=True)
class ExperimentsResult:
    report: Path
    runs: int
    ran: int
    sweep_seconds: float


def run_experiments(spec: ExperimentsSpec, log: Callable[[str], None] = lambda text: None) -> ExperimentsResult:
    """Prepare the data, train the priors, sweep every experiment and write the report.

    ``log`` receives progress lines (what is imported, trained, run, and failed runs).
    """
    t0 = time.perf_counter()
    # Before anything is written: the CSVs this command rewrites are tracked files, and would
    # otherwise mark the checkout dirty in its own report.
    code = code_version()
    config = load_config(spec.file, quick=spec.quick)
    data = spec.data or Path(os.environ.get("HANDREPLAY_DATA") or DEFAULT_DATA)
    cache = spec.cache or DEFAULT_CACHE
    docs = spec.docs or (cache / "quick-docs" if spec.quick else ROOT / "docs")
    if spec.jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {spec.jobs}")
    make_folder(cache, "cache folder")
    make_folder(docs, "report folder")  # now, not after the hours of runs
    prepared = [prepare_experiment(exp, config, data, cache, jobs=spec.jobs, log=log) for exp in config["experiment"]]
    for exp in prepared:  # the N-camera copies of [views], once every experiment's own recordings are there
        prepare_views(exp, config, data, cache, jobs=spec.jobs, log=log)
    jobs: list[Job] = []
    for exp in prepared:
        if exp.skipped is not None:
            continue
        jobs += experiment_jobs(exp, config)
    where = f"on {spec.scheduler}" if spec.scheduler else f"{spec.jobs} workers"
    log(f"{len(unique_jobs(jobs))} runs over {sum(len(e.recordings) for e in prepared if e.skipped is None)} recordings, {where}")
    t_sweep = time.perf_counter()
    unique = unique_jobs(jobs)
    ran_results = sweep_with_bar(unique, cache / "runs", workers=spec.jobs, scheduler=spec.scheduler,
                                 force=spec.force, desc="experiments")
    results = results_of(jobs, ran_results)
    sweep_seconds = time.perf_counter() - t_sweep
    rows = pooled_rows(results)
    failed = [r for r in ran_results if r.metrics is None]
    for r in failed:
        log(f"run failed: {_failure(r)}")
    ran = sum(r.ran for r in ran_results)
    report = Report(config, prepared, rows, docs, code=code, quick=spec.quick, command=spec.command(),
                    sweep_seconds=sweep_seconds, runs_ran=ran, failed=[_failure(r) for r in failed])
    report.write(total_seconds=time.perf_counter() - t0)
    return ExperimentsResult(docs / "RESULTS.md", len(ran_results), ran, sweep_seconds)


def _failure(result: JobResult) -> str:
    j = result.job.spec
    return (f"{result.job.group}: {j.tracker} on {j.recording.name}, occlusion {j.occlusion}, seed {j.seed}: "
            f"{result.error}")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Run the experiments of FILE (experiments/results.toml): import the real data sets into "
        "--cache if absent, train their priors, run every tracker x occlusion x seed (reusing finished runs) "
        "and write RESULTS.md, CSV tables and PNG figures into --docs.",
    )
    p.add_argument("file", type=Path, help="experiment definition (.toml)")
    p.add_argument("--quick", action="store_true",
                   help="smoke test: the file's [quick] sizes (few frames, one seed); writes into CACHE/quick-docs "
                        "unless --docs is given")
    p.add_argument("--data", type=Path, help=f"real data folder (default: $HANDREPLAY_DATA or {DEFAULT_DATA})")
    p.add_argument("--cache", type=Path, help=f"imports, priors and runs (default: {DEFAULT_CACHE})")
    p.add_argument("--docs", type=Path, help="report folder (default: docs/ of the checkout)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                   help="worker processes (default: the CPU count)")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="run the sweep on this Dask distributed scheduler instead (extra 'cluster'; see docs/API.md)")
    p.add_argument("--force", action="store_true", help="rerun every run (imports and priors are still reused)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    spec = ExperimentsSpec(args.file, quick=args.quick, data=args.data, cache=args.cache, docs=args.docs,
                           jobs=args.jobs, scheduler=args.scheduler, force=args.force)
    result = run_experiments(spec, log=_log)
    _log(f"{result.runs} runs ({result.ran} run now, {result.runs - result.ran} reused) in "
         f"{result.sweep_seconds:.0f} s; wrote {result.report}")
    return 0


def _log(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """The command: user errors are one line and exit 2, Ctrl-C one line and exit 130 (``common.cli``)."""
    signals.install()
    try:
        code = run_cli(parser(), argv)
    finally:
        signals.restore()
    # As the console scripts do (common.cli): a process pool stopped mid-run leaves a thread that never ends.
    if argv is None and signals.hard_exit_requested():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
