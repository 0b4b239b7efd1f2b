"""The experiment file (experiments/results.toml) read, and the runs it asks for planned.

An experiment file names its trackers, occlusion specs, detector error models (``corruptions``),
seeds and hand shapes once, and each
``[[experiment]]`` its recordings (or a real data set to import) and priors; ``[ablation]`` and
``[smoothing]`` add secondary grids on a subset of the recordings, and ``[detectors]`` a grid of
detector error models over every recording's whole length, with its own ablation of the
trackers' defences, and ``[views]`` the same trackers on N-camera copies of the recordings
(``view_jobs``). This module turns that into ``replay.sweep`` jobs and, once they have run,
into the rows the report pools.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from handreplay.common.errors import InputError
from handreplay.common.inputs import open_input
from handreplay.replay.evaluate import RunMetrics
from handreplay.replay.sweep import Job, JobResult, grid
from handreplay.tracking.registry import DEFAULT_PARTICLES, MAIN_TRACKERS
from handreplay.tracking.supervisor import SHAPE_SOURCES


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
    views: dict[int, list[Path]] = field(default_factory=dict)
    """``[views]``: camera count -> the recordings its runs fuse (1: the experiment's own; N > 1: copies in N
    cameras, each named as the recording whose camera 0 it repeats, so that runs pair by name)."""
    view_checks: dict[int, tuple[int, int, float]] = field(default_factory=dict)
    """Camera count N > 1 -> (copies whose camera 0 has the one-camera recording's keypoints, copies, the
    largest difference of their ground-truth joints in metres): ``experiment_data.prepare_views``'s check."""

    def shapes(self, config: Mapping[str, Any]) -> list[str]:
        """The hand shapes this experiment runs (the experiment's ``shapes``, else the file's); the first is the
        one its targets are judged on."""
        return list(self.spec.get("shapes", config["shapes"]))

    def corruptions(self, config: Mapping[str, Any]) -> list[str]:
        """The detector error models (``tracking/corruption.py``) this experiment's grids run: the experiment's
        ``corruptions``, else the file's (default ``["none"]``, the keypoints as recorded)."""
        return list(self.spec.get("corruptions", config.get("corruptions", ["none"])))

    def frames_of(self, recording: Path, *, whole: bool = False) -> str | None:
        """``--frames`` of one recording: the experiment's length of frames from the first whole-hand frame.

        Trackers start from a visible hand; the experiment's ``frames`` ``A:B`` keeps B - A frames;
        ``whole``: every frame from the first whole-hand frame to the end, whatever ``frames`` says.
        """
        start, n = self.spans.get(recording.name, (0, 0))
        if self.frames is None or whole:
            return f"{start}:" if start else None
        a, _, b = self.frames.partition(":")
        first = max(int(a or 0), start)
        stop = min(first + int(b) - int(a or 0), n) if b else n
        return f"{first}:{stop}"


def load_config(path: Path, *, quick: bool = False) -> dict[str, Any]:
    """The experiment file with defaults filled in (and its [quick] sizes applied when ``quick``)."""
    try:
        with open_input(path, "experiment file") as f:  # a FIFO is refused, not waited on
            config = tomllib.load(f)
    except tomllib.TOMLDecodeError as error:
        raise InputError(f"not valid TOML ({error})", path) from None
    config.setdefault("trackers", list(MAIN_TRACKERS))
    config.setdefault("seeds", [0])
    config.setdefault("particles", DEFAULT_PARTICLES)
    config.setdefault("occlusions", ["none"])
    config.setdefault("corruptions", ["none"])
    config.setdefault("persistent", [])
    config.setdefault("title", "Experiments")
    config.setdefault("shapes", ["recording"])
    for shapes in [config["shapes"], *(e["shapes"] for e in config.get("experiment", []) if "shapes" in e)]:
        if not shapes or any(s not in SHAPE_SOURCES for s in shapes):
            raise InputError(f"shapes must be a non-empty list of {', '.join(SHAPE_SOURCES)}, got {shapes!r}", path)
    detectors = config.get("detectors", {})
    if not isinstance(detectors, Mapping):
        raise InputError(f"[detectors] must be a table, got {detectors!r}", path)
    for corruptions in [config["corruptions"], *(e["corruptions"] for e in config.get("experiment", [])
                                                 if "corruptions" in e),
                        *(d["corruptions"] for d in (detectors, detectors.get("ablation", {})) if "corruptions" in d)]:
        if not isinstance(corruptions, list) or not corruptions or not all(isinstance(c, str) for c in corruptions):
            raise InputError(f"corruptions must be a non-empty list of specs, got {corruptions!r}", path)
    if not config.get("experiment"):
        raise InputError("no [[experiment]] tables", path)
    names = [e.get("name") for e in config["experiment"]]
    if None in names or len(set(names)) != len(names):
        raise InputError("every [[experiment]] needs a distinct name", path)
    for name in names:  # names become file names in the cache and --docs: never a path
        if not isinstance(name, str) or not name.isidentifier() or not name.isascii():
            raise InputError(f"experiment name {name!r} is not a plain identifier (letters, digits, _; "
                             "it names files)", path)
    _check_views(config, path)
    if quick:
        q = config.get("quick", {})
        for key in ("seeds", "occlusions", "corruptions", "persistent"):
            if key in q:
                config[key] = q[key]
        if "detectors" in q and "detectors" in config:
            config["detectors"] = {**config["detectors"], **q["detectors"]}
        if "views" in q and "views" in config:
            config["views"] = {**config["views"], **q["views"]}
        for exp in config["experiment"]:
            if "frames" in q:
                exp["frames"] = f"0:{int(q['frames'])}"
            if "sequences" in q:
                exp["max_sequences"] = int(q["sequences"])
            if "train_per_pair" in q:
                exp["train_per_pair"] = int(q["train_per_pair"])
    return config


def pooled_rows(results: Sequence[JobResult]) -> list[RunMetrics]:
    """The rows the report pools: every run's, and each smoothed run's smoothed row.

    A smoothed run's filtered row is left out where the same run without smoothing is among
    ``results``: the filter does not depend on the smoothing, so it is the same row, and keeping it
    would weigh the smoothing grid's recordings twice (or five times) in every filtered figure.
    A run without the outlier gate (the ``[detectors]`` ablation) is named ``TRACKER/no-gate`` in the rows,
    so that tables keep it apart from the same tracker with its gate.
    """
    plain = {(r.job.group, r.job.spec) for r in results if r.metrics is not None and r.job.spec.smooth is None}
    rows = [r.metrics for r in results if r.metrics is not None
            and (r.job.spec.smooth is None or (r.job.group, replace(r.job.spec, smooth=None)) not in plain)]
    rows += [r.smoothed for r in results if r.smoothed is not None]
    ungated = {id(m) for r in results if not r.job.spec.outliers for m in (r.metrics, r.smoothed) if m is not None}
    for row in rows:
        if id(row) in ungated and not row.info["tracker"].endswith(f"/{NO_GATE}"):
            row.info["tracker"] = f"{row.info['tracker']}/{NO_GATE}"
    return rows


NO_GATE = "no-gate"
"""The suffix of a tracker's name in the rows of its runs without the outlier gate (``RunSpec(outliers=False)``)."""


def subset(exp: Experiment, section: Mapping[str, Any]) -> list[Path]:
    """The recordings a secondary grid (``[ablation]``, ``[smoothing]``) runs on: ``per_pair`` sequences of
    each (subject, object) pair where given, else all of the experiment's."""
    per_pair = section.get("per_pair")
    return first_of_each_pair(exp.recordings, per_pair) if per_pair else list(exp.recordings)


def experiment_jobs(exp: Experiment, config: Mapping[str, Any]) -> list[Job]:
    """Every run of one experiment: the main grid for each hand shape (shapes after the first only under
    ``secondary_shape_occlusions`` when given), then the ablation and the smoothing grids (first shape)."""
    jobs: list[Job] = []
    shapes = exp.shapes(config)
    common = dict(priors=exp.priors, particles=config["particles"], group=exp.name,
                  corruptions=exp.corruptions(config))
    for i, shape in enumerate(shapes):
        occlusions = config["occlusions"] if i == 0 else config.get("secondary_shape_occlusions", config["occlusions"])
        for recording in exp.recordings:
            jobs += grid([recording], config["trackers"], occlusions, config["seeds"], frames=exp.frames_of(recording),
                         shape=shape, **common)
    jobs += detector_jobs(exp, config)
    jobs += view_jobs(exp, config)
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


def detector_jobs(exp: Experiment, config: Mapping[str, Any]) -> list[Job]:
    """The ``[detectors]`` grid of one experiment: every tracker under no occlusion, the keypoints as recorded
    and under each detector error model, each hand shape, over every recording's whole length (from its first
    whole-hand frame; shapes after the first only under ``secondary_shape_corruptions`` when given); the
    smoothed runs of ``smooth``; and the ablation of the trackers' defences on a subset
    (``[detectors.ablation]``: the trackers without the outlier gate, and the ``variants``, e.g. priors that
    never step aside).
    """
    detectors = config.get("detectors")
    if not detectors:
        return []
    corruptions = ["none", *detectors["corruptions"]]
    common = dict(priors=exp.priors, particles=config["particles"], group=detector_group(exp.name))
    trackers = detectors.get("trackers", config["trackers"])
    whole = bool(detectors.get("whole", True))  # false: the experiment's frames (the quick smoke test)
    jobs: list[Job] = []
    for i, shape in enumerate(detector_shapes(exp, config)):
        kinds = corruptions if i == 0 else ["none", *detectors.get("secondary_shape_corruptions", corruptions[1:])]
        for recording in exp.recordings:
            jobs += grid([recording], trackers, ["none"], config["seeds"], frames=exp.frames_of(recording, whole=whole),
                         shape=shape, corruptions=kinds, **common)
    smoothing = detectors.get("smooth", {})
    shape = exp.shapes(config)[0]
    for recording in exp.recordings if smoothing else []:
        for tracker in smoothing.get("trackers", ["lm"]):
            jobs += grid([recording], [tracker], ["none"], config["seeds"], frames=exp.frames_of(recording, whole=whole),
                         shape=shape, corruptions=["none", *smoothing["corruptions"]],
                         smooth=smoothing.get("smooth", "interval"), **common)
    ablation = detectors.get("ablation", {})
    for recording in subset(exp, ablation) if ablation else []:
        frames = exp.frames_of(recording, whole=whole)
        ablated = ["none", *(c for c in ablation.get("corruptions", detectors["corruptions"])
                             if c in detectors["corruptions"])]  # the quick test's shorter list
        jobs += grid([recording], ablation.get("trackers", trackers), ["none"], config["seeds"], frames=frames,
                     shape=shape, corruptions=ablated, outliers=False, **common)
        if ablation.get("variants"):
            jobs += grid([recording], ablation["variants"], ["none"], config["seeds"], frames=frames, shape=shape,
                         corruptions=ablated, **common)
    return jobs


def detector_shapes(exp: Experiment, config: Mapping[str, Any]) -> list[str]:
    """The hand shapes the ``[detectors]`` grid runs: its ``shapes`` where given, else the experiment's."""
    shapes = exp.shapes(config)
    return [s for s in config.get("detectors", {}).get("shapes", shapes) if s in shapes]


def detector_group(name: str) -> str:
    """The group of experiment ``name``'s ``[detectors]`` runs: apart from its main grid's, whose tables they
    must not enter (other frames, corrupted keypoints), although their clean runs may be the same runs."""
    return f"{name}{DETECTORS_SUFFIX}"


DETECTORS_SUFFIX = "/detectors"


VIEWS_SUFFIX = "/cameras"


def view_group(name: str, cameras: int) -> str:
    """The group of experiment ``name``'s ``[views]`` runs fusing ``cameras`` cameras (``synthetic/cameras2``):
    apart from the main grid's, and one a camera count, since a run's metrics do not say how many it fused."""
    return f"{name}{VIEWS_SUFFIX}{cameras}"


def view_settings(config: Mapping[str, Any]) -> dict[str, Any]:
    """``[views]``'s settings with their defaults: the trackers, hand shapes and occlusions of the grid, the
    camera an occlusion is confined to with two cameras or more, and the camera count the targets judge."""
    views = config.get("views") or {}
    return {"trackers": list(views.get("trackers", config["trackers"])),
            "shapes": list(views.get("shapes", config["shapes"])),
            "occlusions": list(views.get("occlusions", ["none"])),
            "hidden_camera": int(views.get("hidden_camera", 1)),
            "target_cameras": int(views.get("target_cameras", 2))}


def in_camera(spec: str, camera: int) -> str:
    """Occlusion ``spec`` confined to one camera (``tracking/occlusion.py``): every item prefixed ``camC:``."""
    if spec.strip() in ("", "none"):
        return "none"
    return ",".join(f"cam{camera}:{item.strip()}" for item in spec.split(","))


def view_occlusion(spec: str, cameras: int, hidden_camera: int) -> str:
    """What ``[views]`` runs for occlusion ``spec`` with ``cameras`` cameras: with one, the spec itself (the
    hand hidden from the only view: the main grid's run); with more, the spec in ``hidden_camera`` only."""
    return spec if cameras == 1 else in_camera(spec, hidden_camera)


def view_jobs(exp: Experiment, config: Mapping[str, Any]) -> list[Job]:
    """The ``[views]`` grid of one experiment: for each camera count of ``exp.views``, every tracker, hand shape,
    occlusion (``view_occlusion``) and seed on those recordings over the experiment's frames. The one-camera
    jobs are the main grid's own runs (the same ``RunSpec``: swept once), the others fuse every camera of their
    copies (``RunSpec.cameras``)."""
    if not exp.views or exp.name not in (config.get("views") or {}):
        return []
    s = view_settings(config)
    jobs: list[Job] = []
    for cameras, recordings in sorted(exp.views.items()):
        common: dict[str, Any] = dict(priors=exp.priors, particles=config["particles"],
                                      group=view_group(exp.name, cameras), corruptions=["none"])
        if cameras > 1:
            common["cameras"] = cameras
        occlusions = [view_occlusion(o, cameras, s["hidden_camera"]) for o in s["occlusions"]]
        for shape in s["shapes"]:
            for recording in recordings:
                jobs += grid([recording], s["trackers"], occlusions, config["seeds"], frames=exp.frames_of(recording),
                             shape=shape, **common)
    return jobs


def _check_views(config: Mapping[str, Any], path: Path) -> None:
    """``InputError`` for a ``[views]`` table no grid can run (before anything is imported)."""
    views = config.get("views")
    if views is None:
        return
    if not isinstance(views, Mapping):
        raise InputError(f"[views] must be a table, got {views!r}", path)
    names = {e.get("name") for e in config["experiment"]}
    for name, spec in views.items():
        if not isinstance(spec, Mapping):
            continue  # a setting of the grid (trackers, shapes, ...), not an experiment's table
        if name not in names:
            raise InputError(f"[views.{name}]: no experiment named {name!r}", path)
        cameras = spec.get("cameras")
        if (not isinstance(cameras, list) or not cameras or not all(isinstance(c, int) and c >= 1 for c in cameras)
                or len(set(cameras)) != len(cameras)):
            raise InputError(f"[views.{name}] cameras must be a list of distinct counts >= 1, got {cameras!r}", path)
    hidden = views.get("hidden_camera", 1)
    if not isinstance(hidden, int) or hidden < 1:
        raise InputError(f"[views] hidden_camera must be a camera index >= 1, got {hidden!r}", path)
    fewest = min((c for s in views.values() if isinstance(s, Mapping) for c in s["cameras"] if c > 1), default=None)
    if fewest is not None and hidden >= fewest:
        raise InputError(f"[views] hidden_camera {hidden} is not a camera of the {fewest}-camera copies", path)


def unique_jobs(jobs: Sequence[Job]) -> list[Job]:
    """``jobs`` with every run once (the first job of each ``RunSpec``): two grids may ask for the same run, and
    two workers must never write the same run file."""
    first: dict[Any, Job] = {}
    for job in jobs:
        first.setdefault(job.spec, job)
    return list(first.values())


def results_of(jobs: Sequence[Job], results: Sequence[JobResult]) -> list[JobResult]:
    """The result of every job of ``jobs`` (``results`` of their ``unique_jobs``), each in its own group."""
    by_spec = {r.job.spec: r for r in results}

    def regroup(m: RunMetrics | None, group: str) -> RunMetrics | None:
        return None if m is None else replace(m, info={**m.info, "group": group})

    out = []
    for job in jobs:
        r = by_spec[job.spec]
        out.append(r if r.job == job else replace(r, job=job, metrics=regroup(r.metrics, job.group),
                                                  smoothed=regroup(r.smoothed, job.group)))
    return out


def smoothing_plan(smoothing: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """(tracker, smoothings) of the ``[smoothing]`` grid: ``smooth`` for every tracker of ``trackers``, or
    per tracker where ``smooth`` is a table (``{lm = [...], pf = [...]}``)."""
    smooth = smoothing.get("smooth", [])
    if isinstance(smooth, Mapping):
        return [(t, list(v)) for t, v in smooth.items()]
    return [(t, list(smooth)) for t in smoothing.get("trackers", ["lm"])]


def first_of_each_pair(paths: Sequence[Path], per_pair: int | None) -> list[Path]:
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
