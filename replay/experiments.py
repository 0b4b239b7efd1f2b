"""The occlusion experiments of docs/RESULTS.md, from the data to the report (``replay experiments``).

One command prepares what the experiments need (imports DexYCB and STB into a cache folder
outside the checkout and trains the DexYCB subjects 01-07 priors, each step skipped when
its output exists from the same inputs), runs one resumable sweep over all experiments
(``replay.sweep``), and writes ``docs/RESULTS.md`` with the tables, the figures against the
targets, the data and code versions, the command and the wall time, plus
``docs/results/*.csv`` and ``docs/figures/results_*.png``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import shlex
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.atomic import make_folder
from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.common.provenance import code_version
from handreplay.formats.priors_file import FORMAT_VERSION as PRIORS_FORMAT_VERSION
from handreplay.replay.evaluate import (
    BLOCK_FRAMES,
    COLUMN_LABELS,
    TABLE_COLUMNS,
    RunMetrics,
    aggregate,
    change_with_spread,
    format_change,
    format_value,
    markdown_table,
    runs_csv,
    table_csv,
    write_plots,
)
from handreplay.replay.pipeline import TrainSpec, train
from handreplay.replay.plots import lag_curve
from handreplay.replay.sweep import Job, JobResult, grid, sweep_with_bar
from handreplay.tracking.registry import DEFAULT_PARTICLES, MAIN_TRACKERS
from handreplay.tracking.supervisor import SHAPE_SOURCES

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data"
"""Where CI keeps the real data beside the checkout (``$HANDREPLAY_DATA`` overrides)."""
DEFAULT_CACHE = Path.home() / ".cache" / "handreplay" / "experiments"
CHECKOUT_DOCS = ROOT / "docs" if (ROOT / "pyproject.toml").is_file() else None
"""The report's default folder: ``docs/`` of the checkout this code runs from; None when it is installed
(from a wheel: the report then goes to ``CACHE/docs``, never into site-packages)."""


@dataclass
class Experiment:
    """One experiment ready to sweep."""

    name: str
    title: str
    about: str
    recordings: list[Path]
    priors: Path | None
    frames: str | None
    plot_occlusion: str | None
    spec: Mapping[str, Any] = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)
    """What the experiment read: name -> sha256 (the data version)."""
    skipped: str | None = None
    spans: dict[str, tuple[int, int]] = field(default_factory=dict)
    """Recording name -> (first frame showing the whole hand, frame count)."""

    def shapes(self, config: Mapping[str, Any]) -> list[str]:
        """The hand shapes this experiment runs (the experiment's ``shapes``, else the file's); the first is the
        one its targets are judged on."""
        return list(self.spec.get("shapes", config["shapes"]))

    def frames_of(self, recording: Path) -> str | None:
        """``--frames`` of one recording: the experiment's length of frames from the first whole-hand frame.

        Trackers start from a visible hand; the experiment's ``frames`` ``A:B`` keeps B - A frames.
        """
        start, n = self.spans.get(recording.name, (0, 0))
        if self.frames is None:
            return f"{start}:" if start else None
        a, _, b = self.frames.partition(":")
        first = max(int(a or 0), start)
        stop = min(first + int(b) - int(a or 0), n) if b else n
        return f"{first}:{stop}"


@dataclass(frozen=True)
class ExperimentsSpec:
    """``replay experiments``: the experiment file and where things go.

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
        Report folder (default: ``docs/`` of the checkout; installed, ``CACHE/docs``).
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
        return shlex.join(["replay", "experiments", str(self.file)] + (["--quick"] if self.quick else []))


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
    docs = spec.docs or (cache / "quick-docs" if spec.quick else CHECKOUT_DOCS or cache / "docs")
    if spec.jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {spec.jobs}")
    make_folder(cache, "cache folder")
    make_folder(docs, "report folder")  # now, not after the hours of runs
    prepared = [prepare_experiment(exp, config, data, cache, jobs=spec.jobs, log=log) for exp in config["experiment"]]
    jobs: list[Job] = []
    for exp in prepared:
        if exp.skipped is not None:
            continue
        jobs += experiment_jobs(exp, config)
    where = f"on {spec.scheduler}" if spec.scheduler else f"{spec.jobs} workers"
    log(f"{len(jobs)} runs over {sum(len(e.recordings) for e in prepared if e.skipped is None)} recordings, {where}")
    t_sweep = time.perf_counter()
    results = sweep_with_bar(jobs, cache / "runs", workers=spec.jobs, scheduler=spec.scheduler, force=spec.force,
                             desc="experiments")
    sweep_seconds = time.perf_counter() - t_sweep
    rows = pooled_rows(results)
    failed = [r for r in results if r.metrics is None]
    for r in failed:
        log(f"run failed: {_failure(r)}")
    ran = sum(r.ran for r in results)
    report = Report(config, prepared, rows, docs, code=code, quick=spec.quick, command=spec.command(),
                    sweep_seconds=sweep_seconds, runs_ran=ran, failed=[_failure(r) for r in failed])
    report.write(total_seconds=time.perf_counter() - t0)
    return ExperimentsResult(docs / "RESULTS.md", len(results), ran, sweep_seconds)


def pooled_rows(results: Sequence[JobResult]) -> list[RunMetrics]:
    """The rows the report pools: every run's, and each smoothed run's smoothed row.

    A smoothed run's filtered row is left out where the same run without smoothing is among
    ``results``: the filter does not depend on the smoothing, so it is the same row, and keeping it
    would weigh the smoothing grid's recordings twice (or five times) in every filtered figure.
    """
    plain = {(r.job.group, r.job.spec) for r in results if r.metrics is not None and r.job.spec.smooth is None}
    rows = [r.metrics for r in results if r.metrics is not None
            and (r.job.spec.smooth is None or (r.job.group, replace(r.job.spec, smooth=None)) not in plain)]
    return rows + [r.smoothed for r in results if r.smoothed is not None]


def subset(exp: Experiment, section: Mapping[str, Any]) -> list[Path]:
    """The recordings a secondary grid (``[ablation]``, ``[smoothing]``) runs on: ``per_pair`` sequences of
    each (subject, object) pair where given, else all of the experiment's."""
    return _pairs(exp.recordings, section.get("per_pair")) if section.get("per_pair") else list(exp.recordings)


def experiment_jobs(exp: Experiment, config: Mapping[str, Any]) -> list[Job]:
    """Every run of one experiment: the main grid for each hand shape (shapes after the first only under
    ``secondary_shape_occlusions`` when given), then the ablation and the smoothing grids (first shape)."""
    jobs: list[Job] = []
    shapes = exp.shapes(config)
    common = dict(priors=exp.priors, particles=config["particles"], group=exp.name)
    for i, shape in enumerate(shapes):
        occlusions = config["occlusions"] if i == 0 else config.get("secondary_shape_occlusions", config["occlusions"])
        for recording in exp.recordings:
            jobs += grid([recording], config["trackers"], occlusions, config["seeds"], frames=exp.frames_of(recording),
                         shape=shape, **common)
    if exp.spec.get("free_motion"):
        return jobs
    ablation, smoothing = config.get("ablation", {}), config.get("smoothing", {})
    for recording in subset(exp, ablation) if ablation.get("trackers") else []:
        jobs += grid([recording], ablation["trackers"], ablation.get("occlusions", config["occlusions"]),
                     config["seeds"], frames=exp.frames_of(recording), shape=shapes[0], **common)
    for recording in subset(exp, smoothing) if smoothing.get("smooth") else []:
        for tracker, smooths in smoothing_plan(smoothing):
            for smooth in smooths:
                jobs += grid([recording], [tracker], smoothing.get("occlusions", config["occlusions"]),
                             config["seeds"], frames=exp.frames_of(recording), shape=shapes[0], smooth=smooth,
                             **common)
    return jobs


def smoothing_plan(smoothing: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """(tracker, smoothings) of the ``[smoothing]`` grid: ``smooth`` for every tracker of ``trackers``, or
    per tracker where ``smooth`` is a table (``{lm = [...], pf = [...]}``)."""
    smooth = smoothing.get("smooth", [])
    if isinstance(smooth, Mapping):
        return [(t, list(v)) for t, v in smooth.items()]
    return [(t, list(smooth)) for t in smoothing.get("trackers", ["lm"])]


def _smooth_order(tracker: str) -> tuple[str, float]:
    base, _, tag = tracker.partition("+")
    return base, (float("inf") if tag == "rts" else float(tag[3:]) if tag.startswith("lag") else -1.0)


def _failure(result: JobResult) -> str:
    j = result.job.spec
    return (f"{result.job.group}: {j.tracker} on {j.recording.name}, occlusion {j.occlusion}, seed {j.seed}: "
            f"{result.error}")


def load_config(path: Path, *, quick: bool = False) -> dict[str, Any]:
    """The experiment file with defaults filled in (and its [quick] sizes applied when ``quick``)."""
    try:
        with open(path, "rb") as f:
            config = tomllib.load(f)
    except FileNotFoundError:
        raise InputError("no such experiment file", path) from None
    except tomllib.TOMLDecodeError as error:
        raise InputError(f"not valid TOML ({error})", path) from None
    config.setdefault("trackers", list(MAIN_TRACKERS))
    config.setdefault("seeds", [0])
    config.setdefault("particles", DEFAULT_PARTICLES)
    config.setdefault("occlusions", ["none"])
    config.setdefault("persistent", [])
    config.setdefault("title", "Experiments")
    config.setdefault("shapes", ["recording"])
    for shapes in [config["shapes"], *(e["shapes"] for e in config.get("experiment", []) if "shapes" in e)]:
        if not shapes or any(s not in SHAPE_SOURCES for s in shapes):
            raise InputError(f"shapes must be a non-empty list of {', '.join(SHAPE_SOURCES)}, got {shapes!r}", path)
    if not config.get("experiment"):
        raise InputError("no [[experiment]] tables", path)
    names = [e.get("name") for e in config["experiment"]]
    if None in names or len(set(names)) != len(names):
        raise InputError("every [[experiment]] needs a distinct name", path)
    if quick:
        q = config.get("quick", {})
        for key in ("seeds", "occlusions", "persistent"):
            if key in q:
                config[key] = q[key]
        for exp in config["experiment"]:
            if "frames" in q:
                exp["frames"] = f"0:{int(q['frames'])}"
            if "sequences" in q:
                exp["max_sequences"] = int(q["sequences"])
            if "train_per_pair" in q:
                exp["train_per_pair"] = int(q["train_per_pair"])
    return config


# -- preparing the data

def prepare_experiment(spec: Mapping[str, Any], config: Mapping[str, Any], data: Path, cache: Path, *, jobs: int,
            log: Callable[[str], None]) -> Experiment:
    """The recordings and priors of one experiment (importing and training into ``cache`` if needed)."""
    name = str(spec["name"])
    exp = Experiment(name, str(spec.get("title", name)), str(spec.get("about", "")), [], None, spec.get("frames"),
                   spec.get("plot_occlusion"), spec)
    if "data" not in spec:
        exp.recordings = [ROOT / p for p in spec["recordings"]]
    else:
        source = data / str(spec["data"])
        if not source.is_dir():
            exp.skipped = f"data not found at {source} (give --data or $HANDREPLAY_DATA)"
            log(f"skipping {name}: {exp.skipped}")
            return exp
        exp.inputs.update({f"{spec['data']}/{p.name}": sha256_file(p) for p in sorted(source.iterdir())
                           if p.suffix in (".npz", ".csv")})
        if spec["data"].startswith("dexycb"):
            _prepare_dexycb(exp, spec, source, cache, jobs, log)
        else:
            _prepare_stb(exp, spec, source, cache, log)
    priors = spec.get("priors")
    if isinstance(priors, str) and priors.startswith("@"):
        exp.priors = _trained_priors_path(cache, spec_named(config, priors[1:]))
        if not exp.priors.is_file():
            exp.skipped = f"needs the priors of experiment {priors[1:]}, which were not trained"
    elif priors:
        exp.priors = ROOT / priors
    if exp.priors is not None:
        exp.inputs[f"priors {exp.priors.name}"] = sha256_file(exp.priors)
    if exp.skipped is None:
        limit = spec.get("max_sequences")
        exp.recordings = exp.recordings[:limit] if limit else exp.recordings
        for p in exp.recordings:
            exp.inputs[p.name] = sha256_file(p)
            exp.spans[p.name] = _span(p)
    return exp


def spec_named(config: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    for spec in config["experiment"]:
        if spec["name"] == name:
            return spec
    raise InputError(f"no experiment named {name!r} (priors = '@{name}')")


def _trained_priors_path(cache: Path, spec: Mapping[str, Any]) -> Path:
    return cache / f"{spec['name']}-priors-{_digest(_train_argv_core(spec))}.npz"


def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:10]


def _train_argv_core(spec: Mapping[str, Any]) -> dict[str, Any]:
    core = {k: spec.get(k) for k in ("data", "objects", "train_subjects", "noise_px", "train_per_pair")}
    core["priors_format"] = PRIORS_FORMAT_VERSION  # a new format retrains
    return core


def _subjects(values: Sequence[str]) -> str:
    return ",".join(str(int(v)) for v in values)


def _import(argv: list[str], out: Path, marker: Path, log: Callable[[str], None],
            action: Callable[[], None]) -> None:
    """``action()`` (the import that ``recorder ARGV`` runs) unless ``marker`` says a finished import of the same
    command is in ``out``; the marker then records ``argv``."""
    if out.exists() and marker.is_file() and json.loads(marker.read_text()) == argv:
        return
    log(f"recorder {shlex.join(argv)}")
    action()
    marker.write_text(json.dumps(argv))


def _import_joints(source: Path, out: Path, *, subjects: str, objects: str, noise_px: float, jobs: int,
                   log: Callable[[str], None]) -> None:
    """``recorder import joints SOURCE --subject S --object O --noise-px N --out OUT --force``, as a library call."""
    from handreplay.recorder.importers import common, joints

    archive = joints.load_archive(source)
    seqs = joints.select(archive, subjects=common.parse_list([subjects]), objects=common.parse_list([objects]),
                         sides=[], limit=None)
    summary = joints.import_archive(archive, seqs, out, joints.JointsImportOptions(noise_px=noise_px), force=True,
                                    jobs=jobs)
    log(f"imported {sum(summary.sequences.values())} recordings ({sum(summary.frames.values())} frames) into {out}")


def _import_stb(source: Path, out: Path, *, noise_px: float) -> None:
    """``recorder import stb SOURCE --noise-px N --out OUT --force``, as a library call."""
    from handreplay.formats.recording_io import write_recording
    from handreplay.recorder.importers import stb

    recording = stb.stb_recording(stb.load_stb(source), stb.StbImportOptions(noise_px=noise_px))
    write_recording(out, recording, overwrite=True)


def _pairs(paths: Sequence[Path], per_pair: int | None) -> list[Path]:
    """The first ``per_pair`` recordings of each (subject, object), by name ``{subject}_{object}_{seq}.mcap``."""
    if not per_pair:
        return list(paths)
    kept: list[Path] = []
    count: dict[str, int] = {}
    for p in sorted(paths):
        pair = p.stem.rsplit("_", 1)[0]
        count[pair] = count.get(pair, 0) + 1
        if count[pair] <= per_pair:
            kept.append(p)
    return kept


def _prepare_dexycb(exp: Experiment, spec: Mapping[str, Any], source: Path, cache: Path, jobs: int,
                    log: Callable[[str], None]) -> None:
    objects = ",".join(spec["objects"])
    noise = str(spec.get("noise_px", 0))
    common = ["import", "joints", str(source), "--object", objects, "--noise-px", noise]
    train_dir, test_dir = cache / f"{exp.name}-train", cache / f"{exp.name}-test"
    for folder, subjects in ((train_dir, spec["train_subjects"]), (test_dir, spec["test_subjects"])):
        folder.mkdir(parents=True, exist_ok=True)
        _import([*common, "--subject", _subjects(subjects), "--out", str(folder)], folder, folder / ".imported.json",
                log, lambda folder=folder, subjects=subjects: _import_joints(
                    source, folder, subjects=_subjects(subjects), objects=objects, noise_px=float(noise), jobs=jobs,
                    log=log))
    priors = _trained_priors_path(cache, spec)
    if not priors.is_file():
        training = _pairs(sorted(train_dir.glob("*.mcap")), spec.get("train_per_pair"))
        log(f"replay train ({len(training)} recordings of subjects {_subjects(spec['train_subjects'])}) -> {priors}")
        trained = train(TrainSpec(tuple(training), priors, force=True))
        for note in trained.notes:
            log(note)
    exp.priors = priors
    exp.recordings = _pairs(sorted(test_dir.glob("*.mcap")), spec.get("test_per_pair"))


def _span(path: Path) -> tuple[int, int]:
    """(first frame with all 21 keypoints observed, frame count)."""
    from handreplay.formats.recording_io import read_recording

    keypoints = read_recording(path).keypoints
    visible = (keypoints[:, :, 2] > 0).all(axis=1)
    if not visible.any():
        raise InputError("no frame shows all 21 keypoints", path)
    return int(visible.argmax()), len(keypoints)


def _prepare_stb(exp: Experiment, spec: Mapping[str, Any], source: Path, cache: Path,
                 log: Callable[[str], None]) -> None:
    out = cache / f"{exp.name}.mcap"
    noise = str(spec.get("noise_px", 0))
    argv = ["import", "stb", str(source), "--noise-px", noise, "--out", str(out)]
    _import(argv, out, cache / f"{exp.name}.imported.json", log,
            lambda: _import_stb(source, out, noise_px=float(noise)))
    exp.recordings = [out]


# -- the report

DEFAULT_TARGETS = (
    {"occlusion": "fingers=0.6:15", "metric": "occ_wa_mpjpe_mm", "kind": "reduction", "lm": 0.35, "pf": 0.35},
    {"occlusion": "drop=0.4", "metric": "occ_wa_mpjpe_mm", "kind": "reduction", "lm": 0.15, "pf": 0.15},
    {"occlusion": "none", "metric": "wa_mpjpe_mm", "kind": "no_worse", "lm": 0.05, "pf": 0.05},
)
"""Targets of an experiment without its own ``targets`` (changes against lm-free under the same masks)."""
TARGET_TEXT = {
    ("occ_wa_mpjpe_mm", "reduction"): "occluded keypoints' WA error vs lm-free",
    ("wa_mpjpe_mm", "no_worse"): "WA error vs lm-free",
}
ABLATION_ORDER = ("lm-thesis", "lm-angles", "lm-angles+pose", "lm-angles+action", "lm", "pf-free", "pf-thesis", "pf")
ABLATION_TEXT = {
    "lm-thesis": "thesis as written: the decided action's prior, fused only while an action is decided",
    "lm-angles": "angle prior alone: pooled Gauss-Markov prior, full covariances, every frame",
    "lm-angles+pose": "angle prior + the global pose's random walk",
    "lm-angles+action": "angle prior + the regime refined by the switching posterior",
    "lm": "all together (angle prior, global pose, regime)",
    "pf-free": "particle filter without priors",
    "pf-thesis": "thesis as written: action particles on the model surface",
    "pf": "pf with the learnt prior's filter on its estimate",
}
FLOORS = (("floor_occ_wa_mpjpe_mm", "floor: lm-free with the TRUE angles of every finger with an occluded keypoint"),
          ("floor_rot_occ_wa_mpjpe_mm", "floor plus the TRUE hand rotation"))


class Report:
    """docs/RESULTS.md with its CSV tables and figures."""

    def __init__(self, config: Mapping[str, Any], prepared: Sequence[Experiment], rows: Sequence[RunMetrics],
                 docs: Path, *, code: Mapping[str, Any], quick: bool, command: str, sweep_seconds: float,
                 runs_ran: int, failed: Sequence[str] = ()) -> None:
        self.config = config
        self.code = dict(code)
        self.prepared = prepared
        self.rows = rows
        self.docs = docs
        self.quick = quick
        self.command = command
        self.sweep_seconds = sweep_seconds
        self.runs_ran = runs_ran
        self.failed = list(failed)

    def _group(self, name: str) -> list[RunMetrics]:
        return [r for r in self.rows if r.info["group"] == name]

    def write(self, *, total_seconds: float) -> None:
        results, figures = self.docs / "results", self.docs / "figures"
        results.mkdir(parents=True, exist_ok=True)
        figures.mkdir(parents=True, exist_ok=True)
        lines = self._header(total_seconds)
        lines += self._targets()
        lines += self._smoothing_targets()
        for exp in self.prepared:
            lines += self._experiment(exp, results, figures)
        if self.config.get("notes"):
            lines += ["## Notes", "", str(self.config["notes"]).strip(), ""]
        lines += self._versions()
        (self.docs / "RESULTS.md").write_text("\n".join(lines).rstrip() + "\n")

    def _header(self, total_seconds: float) -> list[str]:
        c = self.config
        n_runs = len(self.rows)
        return [
            f"# Results: {c['title']}" + (" (QUICK SMOKE TEST: the figures mean nothing)" if self.quick else ""),
            "",
            "Generated by the command below; do not edit by hand (metrics: docs/METRICS.md).",
            "",
            f"    {self.command}",
            "",
            (f"- Trackers: {', '.join(c['trackers'])} ({c['particles']} particles for pf and pf-free); seeds "
            f"{', '.join(map(str, c['seeds']))}; every tracker sees the same occlusion for a seed."),
            (f"- Hand shapes: {', '.join(f'`{x}`' for x in c['shapes'])} (`recording`: the recording's true shape, "
             "an oracle; `estimate`: from the keypoints, as a user without a measured hand gets it; the ablation "
             "and smoothing grids use the first; the targets table is given for each)."),
            (f"- Occlusion specs (tracking/occlusion.py): {', '.join(f'`{o}`' for o in c['occlusions'])}; persistent: "
            f"{', '.join(f'`{o}`' for o in c['persistent'])}."),
            (f"- {n_runs} runs ({self.runs_ran} run by this invocation, the others reused); sweep wall time "
            f"{self.sweep_seconds:.0f} s, whole command {total_seconds:.0f} s on {os.cpu_count()} CPU cores "
            f"({platform.machine()}, {platform.python_implementation()} {platform.python_version()})."),
            ("- Table values: per seed, runs pooled over recordings (count-weighted); then mean ± std over seeds. "
            "WA = wrist-aligned; 'occluded' = keypoints hidden by the occlusion spec."),
            "",
        ]

    def _primary_shape(self, group: str) -> str:
        return next(e for e in self.prepared if e.name == group).shapes(self.config)[0]

    def _value(self, group: str, tracker: str, occlusions: Sequence[str], metric: str, shape: str | None = None) -> float:
        """Mean over ``occlusions`` of the seed-averaged figure of ``tracker`` in experiment ``group``, with hand
        shape ``shape`` (default: the experiment's first, the one its targets are judged on)."""
        shape = shape or self._primary_shape(group)
        rows = [r for r in self._group(group) if r.info["tracker"] == tracker and r.info["occlusion"] in occlusions
                and r.info.get("shape", "recording") == shape]
        values = [rec[metric] for rec in aggregate(rows, ("occlusion",))]
        values = [v for v in values if math.isfinite(v)]
        return sum(values) / len(values) if values else float("nan")

    def _rows(self, group: str, tracker: str, occlusions: Sequence[str], shape: str | None = None
              ) -> list[RunMetrics]:
        """The runs of ``tracker`` under ``occlusions`` with the experiment's first hand shape."""
        shape = shape or self._primary_shape(group)
        return [r for r in self._group(group) if r.info["tracker"] == tracker and r.info["occlusion"] in occlusions
                and r.info.get("shape", "recording") == shape]

    def _units(self, exp: Experiment) -> str:
        return "recordings" if len(exp.recordings) > 1 else "blocks"

    def _change(self, exp: Experiment, tracker: str, occlusion: str, metric: str, shape: str | None = None
                ) -> dict[str, float]:
        return change_with_spread(self._rows(exp.name, tracker, [occlusion], shape),
                                  self._rows(exp.name, "lm-free", [occlusion], shape), metric, units=self._units(exp))

    def _targets(self) -> list[str]:
        """The targets table of each hand shape the file runs (the first as each experiment's own first), then
        issue 17's shape table."""
        with_truth = [e for e in self.prepared if e.skipped is None and not e.spec.get("free_motion")]
        lines: list[str] = []
        for i, shape in enumerate(self.config["shapes"]):
            lines += self._targets_table(None if i == 0 else shape, with_truth)
        return lines + self._shape_targets(with_truth)

    def _targets_table(self, shape: str | None, with_truth: Sequence[Experiment]) -> list[str]:
        title = "## Figures against the target"
        if shape is not None:
            title += f", hand shape `{shape}`" + (" (estimated from the keypoints)" if shape == "estimate" else "")
        lines = [title, ""]
        if shape is None and len(self.config["shapes"]) > 1:
            lines += [f"Hand shape `{self.config['shapes'][0]}` (the experiments' first); the same targets with "
                      "the other shapes follow.", ""]
        lines += ["| experiment | target | required | pf | lm | reached |", "|---|---|---|---|---|---|"]
        for exp in with_truth:
            for target in exp.spec.get("targets", DEFAULT_TARGETS):
                occl, metric, kind = target["occlusion"], target["metric"], target["kind"]
                if occl not in self.config["occlusions"]:
                    continue
                base = self._value(exp.name, "lm-free", [occl], metric, shape)
                cells, reached, required = [], [], []
                for tracker in ("pf", "lm"):
                    threshold = target.get(tracker)
                    value = self._value(exp.name, tracker, [occl], metric, shape)
                    change = self._change(exp, tracker, occl, metric, shape)
                    cells.append(f"{value:.1f} mm ({format_change(change)})" if math.isfinite(change["change"]) else "-")
                    if threshold is None:
                        continue
                    c = change["change"]
                    ok = c <= -threshold if kind == "reduction" else c <= threshold
                    required.append(f"{tracker} {'≤ ' + format(-100 * threshold, '.0f') if kind == 'reduction' else '≤ +' + format(100 * threshold, '.0f')} %")
                    reached.append(f"{tracker} {'yes' if ok else 'no'}" if math.isfinite(c) else f"{tracker} -")
                text = f"`{occl}`: {TARGET_TEXT.get((metric, kind), metric)} (lm-free {base:.1f} mm)"
                lines.append(f"| {exp.name} | {text} | {', '.join(required)} | {cells[0]} | {cells[1]} | "
                             f"{', '.join(reached)} |")
            lines.append(self._recognition_row(exp, shape))
        for exp in self.prepared:
            if exp.skipped is None and exp.spec.get("free_motion"):
                lines += self._free_motion_rows(exp, shape)
        which = f"`{shape}`" if shape else "each experiment's first"
        return lines + ["", ("Changes are relative to lm-free under the same occlusion masks, seeds and hand shape "
                        f"(the hand shape: {which}): the change pooled over recordings and seeds, [its 95 % "
                        f"bootstrap interval over sequences (over {BLOCK_FRAMES}-frame blocks where an experiment "
                        "has one recording)], ± its standard deviation over seeds."), ""]

    def _per_run(self, group: str, tracker: str, shape: str, metric: str) -> list[float]:
        """The metric of every run without occlusion of ``tracker`` with ``shape`` in ``group`` (all seeds)."""
        return [r.values[metric] for r in self._group(group) if r.info["tracker"] == tracker
                and r.info["occlusion"] == "none" and r.info.get("shape", "recording") == shape
                and math.isfinite(r.values[metric])]

    def _shape_targets(self, experiments: Sequence[Experiment]) -> list[str]:
        """Issue 17's targets: estimated against true shape (median over runs without occlusion), lost tracks."""
        lines = ["## Hand shape estimated from the keypoints, and lost tracks", "",
                 ("Runs without occlusion. Median over the runs (sequences and seeds) of each run's wrist-aligned "
                  "(WA) and Procrustes-aligned (PA) error; targets: estimated shape within 1.3x (WA) and 1.2x "
                  "(PA) of the true shape's, no lost track (WA above 30 mm for 10 frames or more, docs/METRICS.md). "
                  "The estimated shape's hand length is the shape model's prior median: one camera cannot see a "
                  "hand's size (tracking/shape_model.py), so its WA error carries the size error, PA does not."), "",
                 "| experiment | tracker | WA true | WA estimated | ratio | PA true | PA estimated | ratio | "
                 "lost true | lost estimated | reached |",
                 "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        shown = False
        for exp in experiments:
            if not {"estimate", "recording"} <= set(exp.shapes(self.config)):
                continue
            for tracker in self.config["trackers"]:
                cells, ok = [], []
                for metric, limit in (("wa_mpjpe_mm", 1.3), ("pa_mpjpe_mm", 1.2)):
                    true = self._per_run(exp.name, tracker, "recording", metric)
                    est = self._per_run(exp.name, tracker, "estimate", metric)
                    if not true or not est:
                        cells += ["-", "-", "-"]
                        continue
                    a, b = float(np.median(true)), float(np.median(est))
                    cells += [f"{a:.1f} mm", f"{b:.1f} mm", f"{b / a:.2f}x"]
                    ok.append(b / a <= limit)
                for shape in ("recording", "estimate"):
                    lost = self._per_run(exp.name, tracker, shape, "lost_tracks")
                    cells.append(f"{int(sum(lost))}/{len(lost)}" if lost else "-")
                    ok.append(bool(lost) and sum(lost) == 0)
                shown = True
                lines.append(f"| {exp.name} | {tracker} | " + " | ".join(cells)
                             + f" | {'yes' if all(ok) else 'no'} |")
        return lines + [""] if shown else []

    def _recognition_row(self, exp: Experiment, shape: str | None = None) -> str:
        required = float(exp.spec.get("recognition_target", 0.9))
        cells, reached = [], []
        for tracker in ("pf", "lm"):
            value = self._value(exp.name, tracker, ["none"], "execution_acc", shape)
            late = self._value(exp.name, tracker, ["none"], "late_action_acc", shape)
            frames = self._value(exp.name, tracker, ["none"], "action_acc", shape)
            cells.append(f"{format_value('execution_acc', value)} (frames {format_value('action_acc', frames)}, "
                         f"last two thirds {format_value('late_action_acc', late)})")
            reached.append(f"{tracker} {'yes' if value >= required else 'no'}" if math.isfinite(value) else f"{tracker} -")
        return (f"| {exp.name} | executions recognised (the action decided on most of an execution's frames; no "
                f"occlusion) | ≥ {100 * required:.0f} % | {cells[0]} | {cells[1]} | {', '.join(reached)} |")

    def _smoothing_rows(self, exp: Experiment) -> tuple[list[str], list[str], set[str]]:
        """The smoothed trackers present (``lm+rts``, ``lm+lag15``...), their filtered bases, and the
        recordings the smoothed runs cover (the comparisons are restricted to them, paired)."""
        rows = [r for r in self._group(exp.name) if r.info.get("estimate") == "smoothed"]
        smoothed = sorted({r.info["tracker"] for r in rows}, key=_smooth_order)
        bases = sorted({t.split("+", 1)[0] for t in smoothed}, key=lambda t: ("lm", "pf").index(t) if t in ("lm", "pf")
                       else 9)
        return smoothed, bases, {r.info["recording"] for r in rows}

    def _change_on(self, exp: Experiment, tracker: str, occlusion: str, metric: str, recordings: set[str]
                   ) -> dict[str, float]:
        def keep(rows: list[RunMetrics]) -> list[RunMetrics]:
            return [r for r in rows if r.info["recording"] in recordings]

        return change_with_spread(keep(self._rows(exp.name, tracker, [occlusion])),
                                  keep(self._rows(exp.name, "lm-free", [occlusion])), metric, units=self._units(exp))

    def _smoothing(self, exp: Experiment, figures: Path) -> list[str]:
        """Filtered against smoothed estimates (fixed-interval and fixed-lag), and the lag curve."""
        smoothed, bases, recordings = self._smoothing_rows(exp)
        if not smoothed:
            return []
        smoothing = self.config.get("smoothing", {})
        occlusions = [o for o in smoothing.get("occlusions", self.config["occlusions"]) if o in self.config["occlusions"]]
        metric = {o: ("wa_mpjpe_mm" if o == "none" else "occ_wa_mpjpe_mm") for o in occlusions}
        lines = [f"### Smoothing: {exp.name}", "",
                 (f"{len(recordings)} recording(s). Filtered: what a live tracker has (frame t from frames up to t); "
                  "`+lagN`: frame t from frames up to t + N (fixed-lag); `+rts`: every frame from the whole run "
                  "(fixed-interval Rauch-Tung-Striebel). Occluded keypoints' WA error against lm-free (no "
                  "occlusion: all keypoints) [95 % bootstrap interval] ± spread over seeds; in brackets after it, "
                  "points better than the filtered estimate."), "",
                 "| estimate | " + " | ".join(f"`{o}`" for o in occlusions) + " |", "|---|" + "---|" * len(occlusions)]
        curves: dict[str, dict[str, list[tuple[float, float, float, float]]]] = {}
        for base in bases:
            filtered = {o: self._change_on(exp, base, o, metric[o], recordings) for o in occlusions}
            lines.append(f"| {base} (filtered) | " + " | ".join(format_change(filtered[o]) for o in occlusions) + " |")
            for o in occlusions:
                curves.setdefault(base, {}).setdefault(o, []).append(
                    (0.0, filtered[o]["change"], filtered[o]["low"], filtered[o]["high"]))
            for t in [t for t in smoothed if t.split("+", 1)[0] == base]:
                cells = []
                for o in occlusions:
                    c = self._change_on(exp, t, o, metric[o], recordings)
                    gain = 100 * (filtered[o]["change"] - c["change"])
                    cells.append(f"{format_change(c)} ({gain:+.0f} points)" if math.isfinite(gain) else "-")
                    lag = float("inf") if t.endswith("+rts") else float(t.rsplit("lag", 1)[1])
                    curves[base][o].append((lag, c["change"], c["low"], c["high"]))
                lines.append(f"| {t} | " + " | ".join(cells) + " |")
        path = figures / f"results_{exp.name}_smoothing_lag.png"
        lag_curve(curves, path, title=f"{exp.name}: smoothing, error against the lag")
        return lines + ["", f"![{path.stem}](figures/{path.name})", ""]

    def _smoothing_targets(self) -> list[str]:
        """Issue 16's targets: smoothed against filtered lm, and against lm-free."""
        lines = ["## Smoothing against the targets", "",
                 "| experiment | target | required | figure | reached |", "|---|---|---|---|---|"]
        shown = False
        for exp in self.prepared:
            if exp.skipped is not None or exp.spec.get("free_motion"):
                continue
            smoothed, _, recordings = self._smoothing_rows(exp)
            for target in exp.spec.get("smoothing_targets", ()):
                t, occl = target.get("tracker", "lm+rts"), target["occlusion"]
                if t not in smoothed or occl not in self.config["occlusions"]:
                    continue
                metric = "wa_mpjpe_mm" if occl == "none" else "occ_wa_mpjpe_mm"
                c = self._change_on(exp, t, occl, metric, recordings)
                if "points" in target:
                    base = self._change_on(exp, t.split("+", 1)[0], occl, metric, recordings)
                    gain = 100 * (base["change"] - c["change"])
                    text = f"`{occl}`: {t} better than {t.split('+', 1)[0]} filtered"
                    required, ok = f"≥ {target['points']:g} points", gain >= target["points"]
                    figure = f"{gain:+.0f} points ({format_change(base)} -> {format_change(c)})"
                elif "reduction" in target:
                    text = f"`{occl}`: {t} vs lm-free"
                    required, ok = f"≤ -{100 * target['reduction']:.0f} %", c["change"] <= -target["reduction"]
                    figure = format_change(c)
                else:
                    text = f"`{occl}`: {t} vs lm-free"
                    required, ok = f"≤ +{100 * target['no_worse']:.0f} %", c["change"] <= target["no_worse"]
                    figure = format_change(c)
                shown = True
                lines.append(f"| {exp.name} | {text} | {required} | {figure} | {'yes' if ok else 'no'} |")
        return lines + [""] if shown else []

    def _ablation(self, exp: Experiment) -> list[str]:
        """What each part buys: every tracker's change against lm-free per occlusion, and the oracle floors."""
        ablation = self.config.get("ablation", {})
        occlusions = [o for o in ablation.get("occlusions", self.config["occlusions"]) if o in self.config["occlusions"]]
        present = {r.info["tracker"] for r in self._group(exp.name)}
        trackers = [t for t in (*self.config["trackers"], *ablation.get("trackers", ())) if t in present
                    and t != "lm-free"]
        order = {name: i for i, name in enumerate(ABLATION_ORDER)}
        trackers.sort(key=lambda t: order.get(t, len(order)))
        if not trackers or not occlusions:
            return []
        metric = {o: ("wa_mpjpe_mm" if o == "none" else "occ_wa_mpjpe_mm") for o in occlusions}
        lines = [f"### Ablation: {exp.name}", "",
                 "| tracker | what it is | " + " | ".join(f"`{o}`" for o in occlusions) + " |",
                 "|---|---|" + "---|" * len(occlusions)]
        base = [f"{self._value(exp.name, 'lm-free', [o], metric[o]):.1f} mm" for o in occlusions]
        lines.append("| lm-free | Panteleris et al. 2018 free fit (the baseline) | " + " | ".join(base) + " |")
        for t in trackers:
            cells = [format_change(self._change(exp, t, o, metric[o])) for o in occlusions]
            lines.append(f"| {t} | {ABLATION_TEXT.get(t, '')} | " + " | ".join(cells) + " |")
        for key, text in FLOORS if not exp.spec.get("free_motion") else ():
            cells = []
            for o in occlusions:
                if o == "none":
                    cells.append("-")
                    continue
                floor = self._value(exp.name, "lm-free", [o], key)
                base_value = self._value(exp.name, "lm-free", [o], "occ_wa_mpjpe_mm")
                cells.append(f"{100 * (floor / base_value - 1):+.0f} %" if base_value > 0 else "-")
            lines.append(f"| {text.split(':')[0]} | {text.split(': ', 1)[-1]} | " + " | ".join(cells) + " |")
        return lines + ["", ("Occluded keypoints' wrist-aligned error against lm-free (no occlusion: all keypoints), "
                        "pooled over recordings and seeds [95 % bootstrap interval] ± spread over seeds."), ""]

    def _free_motion_rows(self, exp: Experiment, shape: str | None = None) -> list[str]:
        occl = list(self.config["occlusions"])
        out = []
        cells, reached = [], []
        for tracker, free in (("pf", "pf-free"), ("lm", "lm-free")):
            value = self._value(exp.name, tracker, occl, "wa_mpjpe_mm", shape)
            base = self._value(exp.name, free, occl, "wa_mpjpe_mm", shape)
            change = value / base - 1.0 if math.isfinite(base) and base > 0 else float("nan")
            cells.append(f"{value:.1f} mm vs {free} {base:.1f} ({100 * change:+.0f} %)")
            reached.append(f"{tracker} {'yes' if change <= 0.05 else 'no'}")
        out.append(f"| {exp.name} | WA error vs its free tracker, all specs | ≤ +5 % | {cells[0]} | {cells[1]} | "
                   f"{', '.join(reached)} |")
        cells, reached = [], []
        for tracker in ("pf", "lm"):
            value = self._value(exp.name, tracker, occl, "action_decided", shape)
            cells.append(format_value("action_decided", value))
            reached.append(f"{tracker} {'yes' if value < 0.05 else 'no'}")
        out.append(f"| {exp.name} | frames switched into an action, all specs | < 5 % | {cells[0]} | {cells[1]} | "
                   f"{', '.join(reached)} |")
        return out

    def _experiment(self, exp: Experiment, results: Path, figures: Path) -> list[str]:
        lines = [f"## {exp.title}", ""]
        if exp.about:
            lines += [exp.about + ".", ""]
        if exp.skipped is not None:
            return lines + [f"Not run: {exp.skipped}.", ""]
        rows = self._group(exp.name)
        first = rows[0].info
        n_frames = sum(r.info["frames"] for r in rows if all(r.info.get(k) == first.get(k)
                                                            for k in ("tracker", "occlusion", "seed", "shape")))
        lines += [f"{len(exp.recordings)} recording(s), {n_frames} frames per configuration"
                  + (f" (frames {exp.frames})" if exp.frames else "") + f"; {len(rows)} runs.", ""]
        records = aggregate(rows)
        lines += self._ablation(exp)
        lines += self._smoothing(exp, figures)
        lines += [markdown_table(records, TABLE_COLUMNS, COLUMN_LABELS), ""]
        (results / f"{exp.name}_summary.csv").write_text(table_csv(records))
        (results / f"{exp.name}_runs.csv").write_text(runs_csv(rows))
        lines += [(f"CSV: `docs/results/{exp.name}_summary.csv` (this table, with std), "
                  f"`docs/results/{exp.name}_runs.csv` (every run)."), ""]
        plot_occlusion = exp.plot_occlusion if exp.plot_occlusion in self.config["occlusions"] else None
        for path in write_plots(rows, figures, sequence=exp.recordings[0].name, occlusion=plot_occlusion,
                                seed=self.config["seeds"][0], prefix=f"results_{exp.name}_", title=exp.title):
            lines += [f"![{path.stem}](figures/{path.name})", ""]
        return lines

    def _versions(self) -> list[str]:
        lines = ["## Versions", "", f"- Code: `{json.dumps(self.code, sort_keys=True)}`",
                 "- Data (sha256 of every input read):", ""]
        for exp in self.prepared:
            for name, digest in exp.inputs.items():
                lines.append(f"  - {exp.name}: `{name}` {digest[:16]}")
        return lines + [""]
