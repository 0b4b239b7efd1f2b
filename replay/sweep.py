"""Run a grid of trackers x occlusion specs x seeds over recordings, resumably, on worker processes or Dask.

Each job is a :class:`~handreplay.replay.pipeline.RunSpec` run through
``replay.pipeline`` into ``RUNS/<recording>-<tracker>-s<seed>[-<occlusion>][-<corruption>]-<hash8>.mcap``
(``run_file_name``: a name a person reads; no Rerun output, no particle clouds). The identity is the
run id, the lineage's content hash (``replay.run_lineage.run_id``): its first 8 digits end the name, the
whole id is in the file's lineage, and ``find_run`` finds a run by it (older sweeps' ``RUNS/<run_id>.mcap``
included). The run id is known once the run is prepared, so a job whose file exists with that run id and
the current code version is skipped: an interrupted sweep resumes where it stopped, and a finished one reruns nothing,
whichever executor ran it before. Every job is then evaluated (``replay.evaluate``);
results come back in grid order whatever the number of workers, so the tables are the
same for any ``jobs``. Executors: this process, a local process pool, or a Dask
``distributed`` scheduler (``scheduler="tcp://HOST:8786"``; docs/API.md says what each
worker needs).
"""

from __future__ import annotations

import asyncio
import ctypes
import multiprocessing
import re
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.atomic import make_folder
from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.common.progress import progress
from handreplay.common.provenance import same_code
from handreplay.common.signals import exit_hard_after_main, in_worker, stop_workers, worker_signals
from handreplay.formats.run_file import read_lineage
from handreplay.replay.evaluate import RecordingCache, RunMetrics, evaluate_file_all
from handreplay.replay.pipeline import Prepared, RunSpec, check_spec, execute, prepare
from handreplay.replay.runner import uncached_kernels
from handreplay.tracking.corruption import parse_corruption
from handreplay.tracking.occlusion import parse_occlusion
from handreplay.tracking.registry import describe, uses_priors

COST = {"lm": 6.0, "pf": 1.5, "pf-free": 1.2, "lm-free": 1.0}
"""Rough relative cost of a frame per tracker: the slowest jobs are handed out first."""
SCHEDULER_TIMEOUT_S = 10
"""How long to wait for a Dask scheduler before giving up with one line."""
_SCHEDULER_ADDRESS = re.compile(r"^tcp://(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252}))"
                                r":(?P<port>[0-9]{1,5})$")


def check_scheduler(address: str, *, in_process: bool = False) -> tuple[str, int] | None:
    """(host, port) of a ``--scheduler`` address of the form ``tcp://HOST:PORT``, else ``InputError`` at once.

    ``in_process``: also take an ``inproc://`` address (a ``LocalCluster(processes=False)`` of
    this process, given through the Python API), for which there is nothing to return."""
    if in_process and address.startswith("inproc://"):
        return None
    match = _SCHEDULER_ADDRESS.match(address)
    if match is None or not 1 <= int(match.group("port")) <= 65535:
        raise InputError(f"--scheduler {address!r}: expected a Dask scheduler address tcp://HOST:PORT "
                         "(e.g. tcp://10.0.0.5:8786), PORT 1 to 65535")
    return match.group("host").strip("[]"), int(match.group("port"))


def probe_scheduler(address: str, timeout: float = SCHEDULER_TIMEOUT_S) -> None:
    """``InputError`` (one line, within about ``timeout`` seconds) unless a Dask scheduler answers at ``address``.

    Three steps, each bounded: the address's form (``check_scheduler``); a TCP connection (an
    unknown host, a refused port, no answer); then Dask's handshake and an ``identity`` request,
    answered by a scheduler only: a silent listener, an HTTP server or a Dask worker on the port is
    refused, where ``distributed.Client`` retried or waited for ever."""
    checked = check_scheduler(address, in_process=True)
    if checked is None:
        return  # in this process: nothing on the network to probe
    host, port = checked
    where = f"--scheduler {address}: cannot reach the Dask scheduler"
    start = time.monotonic()
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except socket.gaierror:
        raise InputError(f"{where}: cannot resolve the host {host!r}") from None
    except ConnectionRefusedError:
        raise InputError(f"{where}: nothing listens there (connection refused)") from None
    except TimeoutError:
        raise InputError(f"{where}: no answer within {timeout:g} s (host down or port filtered?)") from None
    except OSError as error:
        raise InputError(f"{where}: cannot connect ({error.strerror or error})") from None
    left = max(1.0, timeout - (time.monotonic() - start))
    outcome: list[str | None] = []

    async def identify() -> str | None:
        from distributed.comm import connect

        comm = await connect(address, timeout=left)
        try:
            await comm.write({"op": "identity", "reply": True})
            reply = await comm.read()
        finally:
            comm.abort()
        kind = reply.get("type") if isinstance(reply, dict) else None
        return None if kind == "Scheduler" else f"answers, but as {kind or 'something else'}, not a Dask scheduler"

    def attempt() -> None:
        try:
            outcome.append(asyncio.run(asyncio.wait_for(identify(), left)))
        except TimeoutError:
            outcome.append(f"something listens there but no Dask scheduler answered within {timeout:g} s "
                           "(not a Dask scheduler?)")
        except MemoryError:  # a peer that is not Dask: its first bytes read as a frame length of exabytes
            outcome.append("something answers there, but not in Dask's protocol (not a Dask scheduler?)")
        except Exception as error:  # noqa: BLE001 - any failure of the handshake is the same answer to the user
            first = str(error).splitlines()[0] if str(error) else type(error).__name__
            outcome.append(f"no Dask scheduler answered ({first})")

    thread = threading.Thread(target=attempt, name="scheduler-probe", daemon=True)
    thread.start()
    thread.join(left + 3.0)
    if not outcome:
        exit_hard_after_main("a Dask handshake that never ended")
        raise InputError(f"{where}: something listens there but no Dask scheduler answered within {timeout:g} s "
                         "(not a Dask scheduler?)")
    if outcome[0] is not None:
        raise InputError(f"{where}: {outcome[0]}")


@dataclass(frozen=True)
class Job:
    """One cell of the grid: the run, and which experiment it belongs to."""

    spec: RunSpec
    group: str = ""
    """Which experiment the job belongs to (carried into the metrics' ``info``)."""
    priors_sha256: str | None = None
    """The priors' content hash where the grid was made: a worker whose file differs refuses the job."""


@dataclass(frozen=True)
class JobResult:
    job: Job
    path: Path
    ran: bool
    """False when an existing run file was reused."""
    metrics: RunMetrics | None
    """None when the run failed (``error`` says why)."""
    error: str | None = None
    notes: list[str] = field(default_factory=list)
    """The run's notes for the user (e.g. a recording that left its dataset version)."""
    smoothed: RunMetrics | None = None
    """The smoothed estimates' metrics (a run with ``smooth``), tracker named ``TRACKER+rts`` / ``+lagN``."""


def grid(recordings: Sequence[Path], trackers: Sequence[str], occlusions: Sequence[str], seeds: Sequence[int], *,
         priors: Path | None = None, group: str = "", corruptions: Sequence[str] = ("none",),
         **options: Any) -> list[Job]:
    """Every (recording, occlusion, corruption, seed, tracker) combination, in that nesting order.

    Parameters
    ----------
    recordings : sequence of path
        Recordings (.mcap).
    trackers, occlusions, seeds : sequence
        Tracker names, occlusion specs and seeds to combine.
    priors : path, optional
        Priors for the trackers that use them (hashed here: workers with another file refuse).
    group : str
        Experiment name carried into the metrics.
    corruptions : sequence of str
        Detector error models (``tracking/corruption.py``) to combine; default: the keypoints as recorded.
    **options
        Further ``RunSpec`` fields shared by every job (``particles``, ``frames``, ...).

    Returns
    -------
    list of Job
        For ``sweep``.
    """
    for tracker in trackers:
        try:
            describe(tracker)
        except ValueError as error:
            raise InputError(str(error)) from None
    for spec in occlusions:
        try:
            parse_occlusion(spec)
        except ValueError as error:
            raise InputError(f"occlusion {spec!r}: {error}") from None
    for spec in corruptions:
        try:
            parse_corruption(spec)
        except ValueError as error:
            raise InputError(f"corruption {spec!r}: {error}") from None
    unknown = set(options) - set(RunSpec.__dataclass_fields__)
    if unknown:
        raise TypeError(f"grid() got options that RunSpec lacks: {', '.join(sorted(unknown))}")
    digest = sha256_file(priors) if priors is not None and any(uses_priors(t) for t in trackers) else None
    jobs = []
    for r in recordings:
        for o in occlusions:
            for c in corruptions:
                for s in seeds:
                    for t in trackers:
                        run = RunSpec(Path(r), t, priors=priors if uses_priors(t) else None, seed=int(s),
                                      occlusion=o, corruption=c, **options)
                        check_spec(run)  # a bad --seeds or --particles is one line before any run starts
                        jobs.append(Job(run, group, digest if uses_priors(t) else None))
    return jobs


HASH_DIGITS = 8
"""Digits of the run id that end a sweep's file names: enough to tell a folder's runs apart (the whole id is
in each file's lineage, and ``find_run`` checks it)."""
_SLUG_CHARS = 32
"""Most characters of an occlusion or corruption spec in a file name (the lineage has the whole spec)."""


def _slug(spec: str) -> str:
    """A spec as file-name characters: ``drop=0.4,burst=8`` -> ``drop0.4_burst8``."""
    return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9.]+", "_", spec.replace("=", ""))).strip("_.")[:_SLUG_CHARS]


def run_file_name(spec: RunSpec, run_id: str) -> str:
    """A sweep run's file name: ``<recording stem>-<tracker>-s<seed>[-<occlusion>][-<corruption>]-<hash8>.mcap``,
    the occlusion and corruption only where the run has one, e.g. ``demo-pf-s1-drop0.4-019ec19b.mcap``."""
    parts = [Path(str(spec.recording)).stem if spec.recording is not None else "demo", spec.tracker, f"s{spec.seed}"]
    parts += [_slug(str(x)) for x in (spec.occlusion, spec.corruption) if x and x != "none"]
    return "-".join([*parts, run_id[:HASH_DIGITS]]) + ".mcap"


def find_run(runs_dir: Path, run_id: str) -> Path | None:
    """The run file of ``run_id`` in a sweep's runs folder (named ``run_file_name``, or ``<run_id>.mcap`` as
    sweeps before readable names wrote them), checked against the lineage's run id; None when absent."""
    candidates = sorted(runs_dir.glob(f"*-{run_id[:HASH_DIGITS]}.mcap")) + [runs_dir / f"{run_id}.mcap"]
    for path in candidates:
        try:
            if path.is_file() and read_lineage(path).get("run_id") == run_id:
                return path
        except InputError:
            continue
    return None


def job_spec(job: Job, runs_dir: Path, *, timings: bool = True, rrd: bool = False) -> RunSpec:
    """What a sweep runs for ``job``: into ``runs_dir`` (``run_file_name``), no particle clouds, and no Rerun
    output unless ``rrd`` (then the same name with .rrd beside it)."""
    return replace(job.spec, out=None, runs_dir=runs_dir, rerun="file" if rrd else "none", rrd=None,
                   save_particles=False, timings=timings, force=True)


def planned_lineage(job: Job) -> dict[str, Any]:
    """The lineage the run of ``job`` records (its run id included), without running it."""
    # Nothing is written: the runs folder only has to exist for the output check.
    with prepare(job_spec(job, Path(tempfile.gettempdir()))) as prepared:
        return prepared.lineage


def _is_done(path: Path, lineage: dict[str, Any]) -> bool:
    if not path.is_file():
        return False
    try:
        existing = read_lineage(path)
    except InputError:
        return False
    return existing.get("run_id") == lineage["run_id"] and same_code(existing.get("code_version"),
                                                                       lineage["code_version"])


_CACHE = RecordingCache()
"""Per worker process: recordings are read once however many runs evaluate against them."""


def run_job(job: Job, runs_dir: Path, *, timings: bool = True, force: bool = False, rrd: bool = False) -> JobResult:
    """Run ``job`` into ``runs_dir`` (``run_file_name``) unless that run exists already; evaluate it.

    ``rrd``: also its Rerun log (the run file's name with .rrd), logged as it runs, or rendered from the run file
    (``replay view``) for a reused run that has none."""
    prepared = _named(prepare(job_spec(job, runs_dir, timings=timings, rrd=rrd)), runs_dir, force)
    path, notes = prepared.out, prepared.notes
    recorded_priors = (prepared.lineage.get("priors") or {}).get("sha256")
    if job.priors_sha256 is not None and recorded_priors != job.priors_sha256:
        prepared.close()
        return JobResult(job, path, False, None, f"the priors file {job.spec.priors} here has sha256 "
                         f"{str(recorded_priors)[:12]}, the sweep was planned with {job.priors_sha256[:12]}", notes)
    ran = force or not _is_done(path, prepared.lineage)
    if ran:
        try:
            execute(prepared)
        except (InputError, ValueError, FloatingPointError, np.linalg.LinAlgError) as error:
            # A tracker that cannot handle one recording must not cost the rest of the sweep.
            return JobResult(job, path, ran, None, f"{type(error).__name__}: {error}", notes)
    else:
        prepared.close()
        if rrd and prepared.rrd is not None and not prepared.rrd.exists():
            from handreplay.replay.rerun_run import write_run_rrd  # Rerun only when asked for

            write_run_rrd(path, prepared.rrd)
    _CACHE.remember(prepared.reader.path, prepared.lineage["input"]["sha256"])  # hashed by prepare already
    metrics, *smoothed = evaluate_file_all(path, cache=_CACHE)
    for m in (metrics, *smoothed):
        m.info["group"] = job.group
    return JobResult(job, path, ran, metrics, None, notes, smoothed[0] if smoothed else None)


def _named(prepared: Prepared, runs_dir: Path, force: bool) -> Prepared:
    """``prepared`` with its outputs under their readable names; an older sweep's ``<run_id>.mcap`` of the same
    run is kept where it is (and reused unless ``force``)."""
    name = run_file_name(prepared.spec, prepared.run_id)
    old = runs_dir / f"{prepared.run_id}.mcap"
    out = old if not force and _is_done(old, prepared.lineage) else runs_dir / name
    rrd = None if prepared.rrd is None else out.with_suffix(".rrd")
    return replace(prepared, out=out, rrd=rrd)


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


def sweep(jobs: Sequence[Job], runs_dir: Path, *, workers: int = 1, scheduler: str | None = None,
          timings: bool = True, force: bool = False, rrd: bool = False,
          progress: Callable[[JobResult], None] | None = None) -> list[JobResult]:
    """Run (or reuse) and evaluate every job; results in the order of ``jobs``.

    Parameters
    ----------
    jobs : sequence of Job
        What ``grid`` made.
    runs_dir : path
        Where the run files go (``run_file_name``); on a cluster, a folder every worker reaches.
    workers : int
        Local worker processes when no ``scheduler`` is given (forked, so the parent's state,
        e.g. a test's fake tracker, reaches them); 1 runs in this process.
    scheduler : str, optional
        A Dask ``distributed`` scheduler address (``tcp://HOST:8786``) to run the jobs on instead.
    timings, force : bool
        Record compute times; rerun runs whose files exist.
    rrd : bool
        Also write each run's Rerun log, beside its run file (.rrd).
    progress : callable, optional
        Called with each ``JobResult`` as it arrives.

    Returns
    -------
    list of JobResult
        One per job, in the order of ``jobs``: its run file, whether it ran now or was reused,
        and its metrics (None with ``error`` when the run failed).
    """
    if scheduler is not None:
        check_scheduler(scheduler, in_process=True)
    make_folder(runs_dir, "runs folder")
    single_threaded_blas()
    results: list[JobResult | None] = [None] * len(jobs)
    order = sorted(range(len(jobs)), key=lambda i: -COST.get(jobs[i].spec.tracker, 1.0))

    def done(i: int, result: JobResult) -> None:
        results[i] = result
        if progress:
            progress(result)

    if scheduler is not None:
        _on_dask(scheduler, jobs, order, runs_dir, timings, force, done, rrd)
    elif workers <= 1:
        for i in order:
            done(i, run_job(jobs[i], runs_dir, timings=timings, force=force, rrd=rrd))
    else:
        context = multiprocessing.get_context("fork")
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_worker_init)
        try:
            futures = {pool.submit(_run_in_worker, jobs[i], runs_dir, timings=timings, force=force, rrd=rrd): i for i in order}
            for future in as_completed(futures):
                done(futures[future], future.result())
        except BaseException:
            _stop(pool)
            raise
        pool.shutdown(wait=True)
    return [r for r in results if r is not None]


def compile_kernels(jobs: Sequence[Job], runs_dir: Path, announce: Callable[[str], None] | None = None) -> float:
    """Compile, in this process and before any worker starts, the kernels of every tracker ``jobs`` name, when
    numba's disk cache lacks some (nothing otherwise); ``announce`` gets the compile's line once.

    Local workers are forked from this process and inherit its compiled kernels: without this each worker
    compiled the same kernels at its first run, inside that run, silently (tens of seconds each on 2
    cores). A tracker that cannot be prepared or warmed up here compiles in its runs as before. Returns the
    seconds spent compiling."""
    if not uncached_kernels():
        return 0.0
    make_folder(runs_dir, "runs folder")  # what a prepared run's output must sit in (nothing is written there)
    said: list[str] = []

    def once(line: str) -> None:
        if not said and announce is not None:
            announce(line)
        said.append(line)

    seconds = 0.0
    first: dict[tuple[str, int | None], Job] = {}
    for job in jobs:
        first.setdefault((job.spec.tracker, job.spec.cameras), job)
    for job in first.values():
        try:
            with prepare(job_spec(job, runs_dir, timings=False)) as prepared:
                seconds += prepared.compile(announce=once)
        except (InputError, ValueError, OSError):  # the run itself reports what is wrong with it
            continue
    return seconds


def _stop(pool: ProcessPoolExecutor) -> None:
    """Ctrl-C or SIGTERM (``common.signals``): no queued run may start and the runs in flight stop now;
    the parent waits for its workers to remove their temporary files (``stop_workers``)."""
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    stop_workers(processes, "a process pool stopped mid-run")


def _worker_init() -> None:
    worker_signals()
    single_threaded_blas()


def _run_in_worker(job: Job, runs_dir: Path, **options: Any) -> JobResult:
    return in_worker(run_job, job, runs_dir, **options)


def _on_dask(address: str, jobs: Sequence[Job], order: Sequence[int], runs_dir: Path, timings: bool, force: bool,
             done: Callable[[int, JobResult], None], rrd: bool = False) -> None:
    """The jobs on the Dask scheduler at ``address``, the slowest first; ``done(i, result)`` as each finishes."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise InputError("--scheduler needs Dask distributed: pip install 'handreplay[cluster]'") from None
    probe_scheduler(address)
    try:
        client = Client(address, timeout=SCHEDULER_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as error:
        raise InputError(f"--scheduler {address}: cannot reach the Dask scheduler "
                         f"({str(error).splitlines()[0] if str(error) else type(error).__name__})") from None
    with client, client.as_current():
        client.run(single_threaded_blas)  # as the local pool's workers do, so runs compute alike
        futures = {client.submit(run_job, jobs[i], runs_dir, timings=timings, force=force, rrd=rrd, pure=False,
                                 priority=len(order) - rank): i
                   for rank, i in enumerate(order)}
        for future in dask_completed(list(futures)):
            done(futures[future], future.result())


def sweep_with_bar(jobs: Sequence[Job], runs_dir: Path, *, workers: int = 1, scheduler: str | None = None,
                   timings: bool = True, force: bool = False, rrd: bool = False, desc: str = "sweep") -> list[JobResult]:
    """``sweep`` with a progress bar on stderr (runs done / reused)."""
    if scheduler is None:  # a cluster's workers have their own caches
        compile_kernels(jobs, runs_dir, lambda line: print(f"{desc}: {line}", file=sys.stderr, flush=True))
    with progress(len(jobs), desc, "run") as bar:
        counts = {"ran": 0, "reused": 0}

        def tick(result: JobResult) -> None:
            counts["ran" if result.ran else "reused"] += 1
            bar.set_postfix(counts, refresh=False)
            bar.update(1)

        return sweep(jobs, runs_dir, workers=workers, scheduler=scheduler, timings=timings, force=force, rrd=rrd,
                     progress=tick)
