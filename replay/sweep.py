"""Run a grid of trackers x occlusion specs x seeds over recordings, resumably, in worker processes.

Each job runs in-process exactly what ``replay run REC --tracker T --occlude SPEC --seed S
--no-rrd --no-particles`` runs (``replay.commands.run.run``) into ``RUNS/<run_id>.mcap``.
The run id is the lineage's content hash (``replay.runner.run_id``), known before the run,
so a job whose file exists with that run id and the current code version is skipped: an
interrupted sweep resumes where it stopped, and a finished one reruns nothing. Every job is
then evaluated (``replay.evaluate``); results come back in grid order whatever the number
of workers, so the tables are the same for any ``jobs``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import io
import multiprocessing
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from handreplay.recorder.errors import InputError
from handreplay.recorder.mcap_io import RecordingReader
from handreplay.replay.commands import run as run_command
from handreplay.replay.evaluate import RecordingCache, RunMetrics, evaluate_file
from handreplay.replay.run_io import read_lineage
from handreplay.replay.runner import rngs
from handreplay.tracking.occlusion import parse_occlusion
from handreplay.tracking.trackers import DEFAULT_PARTICLES, TRACKERS, uses_priors

COST = {"lm": 6.0, "pf": 1.5, "pf-free": 1.2, "lm-free": 1.0}
"""Rough relative cost of a frame per tracker: the slowest jobs are handed out first."""


@dataclass(frozen=True)
class Job:
    """One cell of the grid: what ``replay run`` gets."""

    recording: Path
    tracker: str
    occlusion: str = "none"
    seed: int = 0
    priors: Path | None = None
    particles: int = DEFAULT_PARTICLES
    frames: str | None = None
    """``A:B`` as ``replay run --frames`` takes it, or None for every frame."""
    group: str = ""
    """Which experiment the job belongs to (carried into the metrics' ``info``)."""


@dataclass(frozen=True)
class JobResult:
    job: Job
    path: Path
    ran: bool
    """False when an existing run file was reused."""
    metrics: RunMetrics | None
    """None when the run failed (``error`` says why)."""
    error: str | None = None


def grid(recordings: Sequence[Path], trackers: Sequence[str], occlusions: Sequence[str], seeds: Sequence[int], *,
         priors: Path | None = None, particles: int = DEFAULT_PARTICLES, frames: str | None = None,
         group: str = "") -> list[Job]:
    """Every (recording, occlusion, seed, tracker) combination, in that nesting order."""
    for tracker in trackers:
        if tracker not in TRACKERS:
            raise InputError(f"unknown tracker {tracker!r} (one of {', '.join(TRACKERS)})")
    for spec in occlusions:
        try:
            parse_occlusion(spec)
        except ValueError as error:
            raise InputError(f"occlusion {spec!r}: {error}") from None
    return [Job(Path(r), t, o, int(s), priors if uses_priors(t) else None, particles, frames, group)
            for r in recordings for o in occlusions for s in seeds for t in trackers]


def run_args(job: Job, out: Path, *, timings: bool = True) -> argparse.Namespace:
    """The arguments ``replay run`` parses for ``job`` (no Rerun output, no particle clouds)."""
    return argparse.Namespace(
        recording=job.recording, tracker=job.tracker, priors=job.priors, particles=job.particles, seed=job.seed,
        occlude=job.occlusion, frames=job.frames, out=out, rrd=None, spawn=False, connect=None, no_rrd=True,
        no_particles=True, no_timings=not timings, force=True)


def planned_lineage(job: Job) -> dict[str, Any]:
    """The lineage ``replay run`` will record for ``job`` (its run id included), without running it."""
    args = run_args(job, Path("unused.run.mcap"))
    occlusion = parse_occlusion(job.occlusion)
    priors_path = run_command.priors_path_of(args)
    priors = run_command.load_priors(priors_path) if priors_path else None
    with RecordingReader(job.recording) as reader:
        frame_range = run_command.parse_frame_range(job.frames, reader.n_frames, job.recording)
        tracker = run_command.make_tracker(job.tracker, reader.camera, reader.shape,
                                           priors.models() if priors else None, rngs(job.seed)[0],
                                           n_particles=job.particles)
        return run_command.run_lineage(args, reader, priors_path, tracker.settings(), str(occlusion),
                                    occlusion.to_dict(), frame_range)


def _is_done(path: Path, lineage: dict[str, Any]) -> bool:
    if not path.is_file():
        return False
    try:
        existing = read_lineage(path)
    except InputError:
        return False
    return existing.get("run_id") == lineage["run_id"] and existing.get("code_version") == lineage["code_version"]


_CACHE = RecordingCache()
"""Per worker process: recordings are read once however many runs evaluate against them."""


def run_job(job: Job, runs_dir: Path, *, timings: bool = True, force: bool = False) -> JobResult:
    """Run ``job`` into ``runs_dir/<run_id>.mcap`` unless that run exists already; evaluate it."""
    lineage = planned_lineage(job)
    path = runs_dir / f"{lineage['run_id']}.mcap"
    ran = force or not _is_done(path, lineage)
    if ran:
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                run_command.run(run_args(job, path, timings=timings))
        except (InputError, ValueError, FloatingPointError, np.linalg.LinAlgError) as error:
            # A tracker that cannot handle one recording must not cost the rest of the sweep.
            return JobResult(job, path, ran, None, f"{type(error).__name__}: {error}")
        written = read_lineage(path)["run_id"]
        if written != lineage["run_id"]:
            raise RuntimeError(f"run id {written} differs from the planned {lineage['run_id']} ({job})")
    metrics = evaluate_file(path, cache=_CACHE)
    metrics.info["group"] = job.group
    return JobResult(job, path, ran, metrics)


_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                 "openblas_set_num_threads")


def single_threaded_blas() -> bool:
    """Make the loaded OpenBLAS use one thread; whether it could (Linux, OpenBLAS) or not.

    Worker processes each running a tracker already use every core; BLAS threads on top of
    them oversubscribe the CPUs (measured: 2 workers on 2 cores went from 1.1x to 1.5x the
    speed of one). Applied to every sweep, one worker or many, so runs compute alike.
    """
    try:
        with open("/proc/self/maps") as maps:
            libraries = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line})
    except OSError:
        return False
    done = False
    for path in libraries:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_SETTERS:
            if hasattr(lib, name):
                getattr(lib, name)(1)
                done = True
                break
    return done


def sweep(jobs: Sequence[Job], runs_dir: Path, *, workers: int = 1, timings: bool = True, force: bool = False,
          progress: Callable[[JobResult], None] | None = None) -> list[JobResult]:
    """Run (or reuse) and evaluate every job; results in the order of ``jobs``.

    ``workers`` > 1 uses that many processes (forked, so the parent's state, e.g. a test's
    fake tracker, reaches them); 1 runs in this process.
    """
    runs_dir.mkdir(parents=True, exist_ok=True)
    single_threaded_blas()
    jobs = [replace(j, recording=Path(j.recording)) for j in jobs]
    results: list[JobResult | None] = [None] * len(jobs)
    order = sorted(range(len(jobs)), key=lambda i: -COST.get(jobs[i].tracker, 1.0))
    if workers <= 1:
        for i in order:
            results[i] = run_job(jobs[i], runs_dir, timings=timings, force=force)
            if progress:
                progress(results[i])  # type: ignore[arg-type]
    else:
        context = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=single_threaded_blas) as pool:
            futures = {pool.submit(run_job, jobs[i], runs_dir, timings=timings, force=force): i for i in order}
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                if progress:
                    progress(results[futures[future]])  # type: ignore[arg-type]
    return [r for r in results if r is not None]


def sweep_with_bar(jobs: Sequence[Job], runs_dir: Path, *, workers: int = 1, timings: bool = True,
                   force: bool = False, desc: str = "sweep") -> list[JobResult]:
    """``sweep`` with a progress bar on stderr (runs done / reused)."""
    with tqdm(total=len(jobs), unit="run", desc=desc, file=sys.stderr, disable=None, leave=False) as bar:
        counts = {"ran": 0, "reused": 0}

        def tick(result: JobResult) -> None:
            counts["ran" if result.ran else "reused"] += 1
            bar.set_postfix(counts, refresh=False)
            bar.update(1)

        return sweep(jobs, runs_dir, workers=workers, timings=timings, force=force, progress=tick)
