"""Metrics of finished runs against their recordings' ground truth, pooled into tables (docs/METRICS.md).

``evaluate_file`` reads a run, finds the recording it was made from (the lineage's path, or
a file of that name under ``recordings_dir``), checks the recording's sha256 against the
lineage and computes every metric of ``METRICS`` as a (mean, count) pair, so that runs pool
exactly: a pooled mean is ``sum(mean * count) / sum(count)``. ``aggregate`` pools runs over
recordings per seed and then averages over seeds.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.atomic import write_file
from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.formats.recording import Recording, wrist_is_measured
from handreplay.formats.recording_io import read_recording
from handreplay.formats.run_file import Run, check_finite_run, read_run
from handreplay.replay.evaluate_views import TABLE_VIEW_METRICS, parse_view_key, view_keys, view_label, view_metrics
from handreplay.tracking.hand_model import forward_kinematics
from handreplay.tracking.keypoint_fit import MIN_START_KEYPOINTS
from handreplay.tracking.metrics import (
    FREE,
    action_fraction,
    angle_errors,
    confusion_counts,
    decision_correct,
    execution_labels,
    joint_errors,
    late_execution_mask,
    lost_frames,
    masked_mean,
    pixel_errors,
    procrustes_errors,
    root_aligned_errors,
    scored_joints,
    scored_mask,
    switching_latencies,
)

METRICS: dict[str, str] = {
    "mpjpe_mm": "3D error, all 21 keypoints (mm)",
    "wa_mpjpe_mm": "wrist-aligned 3D error, keypoints 1-20 (mm)",
    "pa_mpjpe_mm": "Procrustes-aligned 3D error (scale, rotation, translation removed), all 21 keypoints (mm)",
    "lost_frames": "share of frames inside a lost track (WA error above 30 mm for 10 or more frames)",
    "lost_tracks": "share of runs (sequences) that lose the track at least once",
    "recoveries": "lost tracks detected and re-initialised, per run",
    "occ_mpjpe_mm": "3D error, occluded keypoints (mm)",
    "occ_wa_mpjpe_mm": "wrist-aligned 3D error, occluded keypoints 1-20 (mm)",
    "vis_wa_mpjpe_mm": "wrist-aligned 3D error, visible keypoints 1-20 (mm)",
    "px": "2D error, all keypoints, against the true projection (px)",
    "occ_px": "2D error, occluded keypoints, against the true projection (px)",
    "obs_px": "2D error against the visible observations (px)",
    "angle_deg": "finger-angle error (deg)",
    "decision_acc": "decision accuracy, all labelled frames",
    "action_acc": "decision accuracy, action frames",
    "free_acc": "decision accuracy, free frames",
    "action_decided": "share of frames decided for an action",
    "latency_frames": "switching latency (frames), detected executions",
    "detected": "share of executions whose action was decided",
    "floor_occ_wa_mpjpe_mm": "oracle floor: occluded WA error with the true angles of every finger that has an occluded keypoint",
    "floor_rot_occ_wa_mpjpe_mm": "oracle floor: the same with the true hand rotation too",
    "execution_acc": "executions recognised: the action decided on most of an execution's frames is its label",
    "late_action_acc": "decision accuracy, action frames in the last two thirds of each execution",
    "occluded_share": "share of keypoints occluded by the spec",
    "ms_per_frame": "tracking time per frame (ms)",
}
"""Metric key -> what it is (docs/METRICS.md defines each precisely)."""


@dataclass(frozen=True)
class FrameSeries:
    """Per-frame values of one run, for plots (T rows)."""

    frames: np.ndarray
    labels: list[str] | None
    decisions: list[str]
    wa_mm: np.ndarray
    """(T,) wrist-aligned error over keypoints 1-20 (NaN without ground truth)."""
    occ_wa_mm: np.ndarray
    """(T,) wrist-aligned error of the frame's occluded keypoints (NaN where none)."""
    model_names: tuple[str, ...] = ()
    """The run's models (free, then the actions in the priors' order)."""
    occ_count: np.ndarray | None = None
    """(T,) occluded keypoints 1-20 of each frame: with ``occ_wa_mm`` the per-frame sums that pool exactly
    (bootstrap intervals resample them)."""


@dataclass(frozen=True)
class RunMetrics:
    """One run's identity (``info``), its metrics as (mean, count) and its per-frame series."""

    info: dict[str, Any]
    values: dict[str, float]
    counts: dict[str, int]
    series: FrameSeries = field(repr=False)


class RecordingCache:
    """Recordings and their sha256 by resolved path, so a sweep reads each one once per process."""

    def __init__(self) -> None:
        self._sha: dict[tuple[str, int, int], str] = {}
        self._recordings: dict[str, Recording] = {}

    @staticmethod
    def _key(path: Path) -> tuple[str, int, int]:
        st = path.stat()
        return str(path.resolve()), st.st_size, st.st_mtime_ns

    def sha256(self, path: Path) -> str:
        key = self._key(path)
        if key not in self._sha:
            self._sha[key] = sha256_file(path)
        return self._sha[key]

    def remember(self, path: Path, sha256: str) -> None:
        """Record a hash just computed elsewhere (a sweep's run hashed the recording already)."""
        self._sha[self._key(path)] = sha256

    def recording(self, path: Path) -> Recording:
        key = str(path.resolve())
        if key not in self._recordings:
            self._recordings[key] = read_recording(path)
        return self._recordings[key]


def locate_recording(run: Run, recordings_dir: Path | None = None, cache: RecordingCache | None = None) -> Path:
    """The recording ``run`` was made from, its sha256 checked; ``InputError`` (one line) otherwise.

    Looks under ``recordings_dir`` by file name first (when given), then at the lineage's path and its
    resolved (absolute) form.
    """
    cache = cache or RecordingCache()
    source = run.lineage.get("input") or {}
    recorded = Path(str(source.get("path", "")))
    expected = str(source.get("sha256", ""))
    candidates = ([recordings_dir / recorded.name] if recordings_dir is not None else []) + [recorded]
    if source.get("resolved_path"):  # where it was, seen from anywhere (the path may be relative)
        candidates.append(Path(str(source["resolved_path"])))
    mismatched: Path | None = None
    for candidate in candidates:
        if candidate.is_file():
            if cache.sha256(candidate) == expected:
                return candidate
            mismatched = mismatched or candidate
    if mismatched is not None:
        raise InputError(f"recording {mismatched} is not the one this run was made from (sha256 differs from the "
                         f"lineage's {expected[:12]}); give --recordings DIR holding the original", run.path)
    where = f" or {recordings_dir}" if recordings_dir is not None else ""
    raise InputError(f"recording {recorded}{where} not found (give --recordings DIR holding {recorded.name})",
                     run.path)


def evaluate_file(path: str | os.PathLike[str], recordings_dir: Path | None = None,
                  cache: RecordingCache | None = None) -> RunMetrics:
    """Read the run at ``path`` and evaluate it against its recording (docs/METRICS.md).

    Parameters
    ----------
    path : path
        A run file.
    recordings_dir : path, optional
        Look for the recording here by file name first (then at the lineage's paths).
    cache : RecordingCache, optional
        Recordings and hashes already read.

    Returns
    -------
    RunMetrics
        The run's identity (``info``), each metric as (mean, count) and per-frame series.

    Raises
    ------
    InputError
        When the run is invalid or its recording is missing or differs from the one it was made from.
    """
    return evaluate_file_all(path, recordings_dir, cache)[0]


def evaluate_file_all(path: str | os.PathLike[str], recordings_dir: Path | None = None,
                      cache: RecordingCache | None = None) -> list[RunMetrics]:
    """``evaluate_file``'s row, and the smoothed estimates' row where the run has them (``replay run --smooth``)."""
    cache = cache or RecordingCache()
    run = read_run(path)
    recording_path = locate_recording(run, recordings_dir, cache)
    recording = cache.recording(recording_path)
    rows = [evaluate_run(run, recording, recording_path.name)]
    if run.smoothed is not None:
        rows.append(evaluate_run(run, recording, recording_path.name, smoothed=True))
    return rows


def smoothed_label(lineage: Mapping[str, Any]) -> str | None:
    """How tables name a run's smoothed estimate: ``TRACKER+rts`` (fixed interval) or ``TRACKER+lagN``."""
    smooth = lineage.get("smooth")
    if not smooth:
        return None
    tag = "rts" if smooth.get("kind") == "interval" else f"lag{int(smooth.get('lag', 0))}"
    return f"{lineage.get('tracker')}+{tag}"


def evaluate_run(run: Run, recording: Recording, name: str = "recording", *, smoothed: bool = False) -> RunMetrics:
    """Every metric of ``METRICS`` for ``run`` against ``recording`` (docs/METRICS.md).

    ``smoothed``: score the run's smoothed estimates (``/run/smoothed``) instead of the filtered
    ones; the row's tracker is then ``smoothed_label`` (e.g. ``lm+rts``), its ``estimate`` "smoothed".
    """
    if smoothed:
        if run.smoothed is None:
            raise InputError("the run has no smoothed estimates (replay run --smooth)", run.path)
        run = replace(run, poses=run.smoothed.poses, joints=run.smoothed.joints, keypoints=run.smoothed.keypoints)
    check_finite_run(run, "smoothed" if smoothed else "filtered")
    t = run.frames
    if t.size and (t.min() < 0 or t.max() >= recording.n_frames):
        raise InputError(f"run frames {t.min()}..{t.max()} lie outside the recording's {recording.n_frames} frames",
                         run.path)
    observed = recording.keypoints[t, :, 2] > 0
    occluded = run.hidden & observed  # hidden by the occlusion spec, not missing from the recording
    wrist_measured = wrist_is_measured(recording.info)
    # Where joint 0 is not measured (STB's invented wrist) no error counts it: ``scored`` masks it out of every
    # mean; None where every joint is measured, so that those means are computed exactly as ever.
    scored = None if wrist_measured else scored_joints(False)
    m: dict[str, tuple[float, int]] = {}
    T = len(t)
    wa_frame = np.full(T, np.nan)
    occ_frame = np.full(T, np.nan)
    occ_count = np.zeros(T, dtype=np.int64)
    if recording.joints is not None:
        truth = recording.joints[t]
        err = 1000.0 * joint_errors(run.joints, truth)
        wa = 1000.0 * root_aligned_errors(run.joints, truth, wrist_measured)
        fingers = np.zeros(21, dtype=bool)
        fingers[1:] = True
        m["mpjpe_mm"] = masked_mean(err, scored)
        m["wa_mpjpe_mm"] = masked_mean(wa, np.broadcast_to(fingers, wa.shape))
        m["occ_mpjpe_mm"] = masked_mean(err, scored_mask(occluded, scored))
        m["occ_wa_mpjpe_mm"] = masked_mean(wa, occluded & fingers)
        m["vis_wa_mpjpe_mm"] = masked_mean(wa, ~occluded & fingers)
        px = pixel_errors(run.keypoints, _project(recording, truth))
        m["px"] = masked_mean(px, scored)
        m["occ_px"] = masked_mean(px, scored_mask(occluded, scored))
        wa_frame = wa[:, 1:].mean(axis=1)
        pa = (procrustes_errors(run.joints, truth) if scored is None else
              procrustes_errors(run.joints[:, scored], truth[:, scored]))  # the similarity fitted to what is measured
        m["pa_mpjpe_mm"] = masked_mean(1000.0 * pa)
        # Frames where the recording shows less than a hand to start from (out of the image) break a run.
        lost = lost_frames(wa_frame, observed.sum(axis=1) >= MIN_START_KEYPOINTS)
        m["lost_frames"] = masked_mean(lost)
        m["lost_tracks"] = (float(lost.any()), 1)
        occ_mask = occluded & fingers
        with np.errstate(invalid="ignore"):
            occ_frame = np.where(occ_mask.any(axis=1), (wa * occ_mask).sum(axis=1) / occ_mask.sum(axis=1), np.nan)
        occ_count = occ_mask.sum(axis=1)
        if recording.poses is not None:
            m.update(_floors(run, recording, t, occ_mask, wrist_measured))
    m["obs_px"] = masked_mean(pixel_errors(run.keypoints, recording.keypoints[t, :, :2]), scored_mask(observed, scored))
    per_view = view_metrics(run.joints, t, recording, scored)  # cameras 1, 2, ... of a rig; none for one camera
    if recording.poses is not None:
        m["angle_deg"] = masked_mean(np.degrees(angle_errors(run.poses[:, 7:], recording.poses[t, 7:])))
    labels = [recording.labels[i] for i in t] if recording.labels is not None else None
    m["action_decided"] = (action_fraction(run.decisions), T)
    if labels is not None:
        correct = decision_correct(run.decisions, labels)
        is_action = np.array([lab != FREE for lab in labels], dtype=bool)
        m["decision_acc"] = masked_mean(correct)
        m["action_acc"] = masked_mean(correct, is_action)
        m["free_acc"] = masked_mean(correct, ~is_action)
        latencies = switching_latencies(run.decisions, labels)
        found = [lat for lat in latencies if lat is not None]
        m["latency_frames"] = (float(np.mean(found)) if found else float("nan"), len(found))
        m["detected"] = (len(found) / len(latencies) if latencies else float("nan"), len(latencies))
        per_execution = execution_labels(run.decisions, labels)
        m["execution_acc"] = (float(np.mean([a == b for a, b in per_execution])) if per_execution else float("nan"),
                              len(per_execution))
        m["late_action_acc"] = masked_mean(correct, late_execution_mask(labels))
    m["occluded_share"] = masked_mean(occluded, observed)
    m["recoveries"] = (float(len(run.recoveries)), 1)
    seconds = float(np.sum(run.compute_seconds))
    if seconds > 0:
        m["ms_per_frame"] = (1000.0 * seconds / T, T)
    values = {k: m[k][0] if k in m else float("nan") for k in METRICS} | {k: v[0] for k, v in per_view.items()}
    counts = {k: m[k][1] if k in m else 0 for k in METRICS} | {k: v[1] for k, v in per_view.items()}
    lineage = run.lineage
    occlusion = lineage.get("occlusion") or {}
    info = {
        "group": "",
        "run_id": lineage.get("run_id"),
        "tracker": lineage.get("tracker"),
        "recording": name,
        "subject": (lineage.get("input") or {}).get("subject"),
        "shape": (lineage.get("shape") or {}).get("source", "recording"),
        "occlusion": occlusion.get("spec", "none"),
        "corruption": (lineage.get("corruption") or {}).get("spec", "none"),
        "drop": float(occlusion.get("drop") or 0.0),
        "seed": lineage.get("seed"),
        "frames": T,
        "priors": ((lineage.get("priors") or {}).get("sha256") or "")[:12] or None,
        "estimate": "smoothed" if smoothed else "filtered",
    }
    if smoothed:
        info["tracker"] = smoothed_label(lineage)
    return RunMetrics(info, values, counts, FrameSeries(t, labels, list(run.decisions), wa_frame, occ_frame,
                                                          tuple(run.model_names), occ_count))


def _floors(run: Run, recording: Recording, t: np.ndarray, occ_mask: np.ndarray,
            wrist_measured: bool = True) -> dict[str, tuple[float, int]]:
    """Oracle floors of the occluded keypoints' wrist-aligned error (docs/METRICS.md): the run's estimate with
    the TRUE angles of every finger that has an occluded keypoint, and in addition the TRUE hand rotation."""
    assert recording.poses is not None and recording.joints is not None  # callers evaluate against ground truth
    poses = np.array(run.poses, dtype=float)
    truth = recording.poses[t]
    hidden_finger = np.asarray(occ_mask[:, 1:].reshape(len(t), 5, 4).any(axis=2))
    angles = np.repeat(hidden_finger, 4, axis=1)
    poses[:, 7:] = np.where(angles, truth[:, 7:], poses[:, 7:])
    out = {}
    for key, rotation in (("floor_occ_wa_mpjpe_mm", False), ("floor_rot_occ_wa_mpjpe_mm", True)):
        if rotation:
            any_hidden = np.asarray(hidden_finger.any(axis=1))
            poses[:, 3:7] = np.where(any_hidden[:, None], truth[:, 3:7], poses[:, 3:7])
        wa = 1000.0 * root_aligned_errors(forward_kinematics(poses, recording.shape), recording.joints[t],
                                          wrist_measured)
        out[key] = masked_mean(wa, occ_mask)
    return out


def _project(recording: Recording, joints: np.ndarray) -> np.ndarray:
    return recording.camera.project(joints)


# -- pooling and tables

GROUP_KEYS = ("tracker", "shape", "occlusion")
"""Default grouping of ``aggregate``: one row per tracker and occlusion spec (and detector error model, where
some run has one: ``group_keys``)."""
CORRUPTION_KEY = "corruption"
"""The info key of a run's detector error model (``none`` for the keypoints as recorded): a grouping key and
a table column only where some run has one, so that the tables of clean runs keep their bytes."""


def corrupted(rows: Iterable[RunMetrics | Mapping[str, Any]]) -> bool:
    """Whether any of ``rows`` (metrics, or ``aggregate`` records) is of a run on corrupted keypoints."""
    return any((r.info if isinstance(r, RunMetrics) else r).get(CORRUPTION_KEY, "none") != "none" for r in rows)


def group_keys(rows: Sequence[RunMetrics], by: Sequence[str] = GROUP_KEYS) -> tuple[str, ...]:
    """``by`` with ``corruption`` after ``occlusion`` (else last) where some row is of a corrupted run."""
    return _with_corruption(by, corrupted(rows))


def table_columns(records: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None) -> tuple[str, ...]:
    """``columns`` (default ``TABLE_COLUMNS``) with a ``corruption`` column after ``occlusion`` where some
    record of ``aggregate`` has a detector error model, and the 2D error of cameras 1, 2, ... after camera
    0's (``px``, ``occ_px``) where some record is of a multi-camera recording."""
    keys = _with_corruption(TABLE_COLUMNS if columns is None else columns, corrupted(records))
    views = [k for k in metric_keys(records) if (p := parse_view_key(k)) is not None and p[0] in TABLE_VIEW_METRICS]
    anchor = next((c for c in ("occ_px", "px") if c in keys), None)
    if not views or anchor is None:
        return keys
    at = keys.index(anchor) + 1
    return (*keys[:at], *views, *keys[at:])


def metric_keys(rows: Iterable[RunMetrics | Mapping[str, Any]]) -> list[str]:
    """``METRICS``, then the per-view metrics (``evaluate_views``) that some of ``rows`` (metrics, or
    ``aggregate`` records) has: one-camera rows give ``METRICS`` alone."""
    return list(METRICS) + view_keys({k for r in rows for k in (r.values if isinstance(r, RunMetrics) else r)})


def is_metric(key: str) -> bool:
    """Whether a column is a metric (``METRICS``, or a per-view one)."""
    return key in METRICS or parse_view_key(key) is not None


def _with_corruption(keys: Sequence[str], present: bool) -> tuple[str, ...]:
    keys = tuple(keys)
    if not present or CORRUPTION_KEY in keys:
        return keys
    at = keys.index("occlusion") + 1 if "occlusion" in keys else len(keys)
    return (*keys[:at], CORRUPTION_KEY, *keys[at:])


def pooled(rows: Sequence[RunMetrics], key: str) -> tuple[float, int]:
    """Count-weighted mean of metric ``key`` over ``rows`` (NaN, 0 when no row has it)."""
    n = sum(r.counts.get(key, 0) for r in rows)  # a one-camera row has no per-view metric
    if n == 0:
        return float("nan"), 0
    return sum(r.values[key] * r.counts[key] for r in rows if r.counts.get(key, 0)) / n, n


def aggregate(rows: Iterable[RunMetrics], by: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """One record per group: ``by`` fields, ``runs``, ``seeds`` and per metric its mean and std over seeds.

    ``by`` defaults to ``group_keys(rows)``: ``GROUP_KEYS``, and the detector error model where some
    run has one.

    Within a seed, runs (recordings) pool by count; the seeds' figures are then averaged
    (``METRIC``) with their standard deviation (``METRIC_std``, population, 0 for one seed).
    Groups come in order of first appearance.
    """
    rows = list(rows)
    by = group_keys(rows) if by is None else by
    groups: dict[tuple[Any, ...], list[RunMetrics]] = {}
    for row in rows:
        groups.setdefault(tuple(row.info[k] for k in by), []).append(row)
    out = []
    for key, members in groups.items():
        seeds = sorted({r.info["seed"] for r in members})
        record: dict[str, Any] = dict(zip(by, key, strict=True))
        record["runs"] = len(members)
        record["seeds"] = len(seeds)
        for metric in metric_keys(rows):
            per_seed = [pooled([r for r in members if r.info["seed"] == s], metric)[0] for s in seeds]
            per_seed = [v for v in per_seed if math.isfinite(v)]
            record[metric] = float(np.mean(per_seed)) if per_seed else float("nan")
            record[f"{metric}_std"] = float(np.std(per_seed)) if per_seed else float("nan")
        out.append(record)
    return out


def runs_csv(rows: Iterable[RunMetrics]) -> str:
    """One line per run: identity, then each metric's mean and count."""
    rows = list(rows)
    info_keys = list(rows[0].info) if rows else []
    if not corrupted(rows):  # clean runs' files keep the columns (and bytes) they had before corruptions
        info_keys = [k for k in info_keys if k != CORRUPTION_KEY]
    keys = metric_keys(rows)
    header = info_keys + [c for k in keys for c in (k, f"{k}_n")]
    lines = [[r.info[k] for k in info_keys] + [c for k in keys for c in (_num(r.values.get(k, float("nan"))),
                                                                         r.counts.get(k, 0))]
             for r in rows]
    return _csv(header, lines)


def table_csv(records: Sequence[Mapping[str, Any]]) -> str:
    """The records of ``aggregate`` as CSV (empty cells for NaN)."""
    header = list(records[0]) if records else []
    return _csv(header, [[_num(r[k]) if isinstance(r[k], float) else r[k] for k in header] for r in records])


def _csv(header: list[str], lines: list[list[Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(lines)
    return buffer.getvalue()


def _num(value: float) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.6g}"


def markdown_table(records: Sequence[Mapping[str, Any]], columns: Sequence[str],
                   labels: Mapping[str, str] | None = None, digits: int = 1) -> str:
    """A Markdown table of ``records``; metric columns as ``mean ± std`` (std only over several seeds).

    Share metrics (accuracies, fractions) print as percentages.
    """
    labels = labels or {}
    head = "| " + " | ".join(view_label(c, labels) for c in columns) + " |"
    rule = "|" + "|".join("---:" if is_metric(c) else "---" for c in columns) + "|"
    body = []
    for r in records:
        cells = []
        for c in columns:
            value = r.get(c)
            if c == "lost_tracks" and value is not None and math.isfinite(value):
                # As a count of the group's runs of one seed: "2/75" (averaged over seeds).
                per_seed = r.get("runs", 0) / max(r.get("seeds", 1), 1)
                count = value * per_seed
                cells.append(f"{count:.0f}/{per_seed:.0f}" if abs(count - round(count)) < 1e-9 else
                             f"{count:.1f}/{per_seed:.0f}")
            elif is_metric(c):
                cells.append(format_value(c, value, r.get(f"{c}_std"), r.get("seeds", 1), digits))
            else:
                cells.append(str(value))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *body])


SHARE_METRICS = ("decision_acc", "action_acc", "free_acc", "action_decided", "detected", "occluded_share",
                 "execution_acc", "late_action_acc", "lost_frames")


def format_value(metric: str, value: float | None, std: float | None = None, seeds: int = 1, digits: int = 1) -> str:
    """``value`` as the tables print it: '-' when missing, percentages for shares, '± std' over several seeds."""
    if value is None or not math.isfinite(value):
        return "-"
    scale, unit = (100.0, " %") if metric in SHARE_METRICS else (1.0, "")
    if metric == "ms_per_frame":
        return f"{1000.0 / value:.0f}" if value > 0 else "-"
    text = f"{scale * value:.{digits}f}"
    if seeds > 1 and std is not None and math.isfinite(std):
        text += f" ± {scale * std:.{digits}f}"
    return text + unit


# -- evaluating files, and the tables and plots of ``replay eval`` and ``replay sweep``

TABLE_COLUMNS = ("tracker", "shape", "occlusion", "seeds", "runs", "wa_mpjpe_mm", "occ_wa_mpjpe_mm", "pa_mpjpe_mm",
                 "mpjpe_mm", "px", "occ_px", "angle_deg", "lost_tracks", "action_acc", "late_action_acc", "execution_acc",
                 "free_acc", "action_decided", "latency_frames", "ms_per_frame")
COLUMN_LABELS = {
    "wa_mpjpe_mm": "WA-MPJPE mm", "occ_wa_mpjpe_mm": "occluded WA-MPJPE mm", "mpjpe_mm": "MPJPE mm",
    "px": "2D px", "occ_px": "occluded 2D px", "obs_px": "2D px (observed)", "angle_deg": "angle deg",
    "action_acc": "action frames right", "free_acc": "free frames right", "action_decided": "frames in an action",
    "latency_frames": "latency frames", "ms_per_frame": "frames/s", "decision_acc": "frames right",
    "execution_acc": "executions right", "late_action_acc": "late action frames right",
    "detected": "executions detected", "pa_mpjpe_mm": "PA-MPJPE mm", "lost_tracks": "lost tracks",
    "lost_frames": "frames lost", "recoveries": "recoveries",
}



def evaluate(paths: Iterable[str | os.PathLike[str]], recordings_dir: Path | None = None, *,
             cache: RecordingCache | None = None, progress: Callable[[int], None] | None = None) -> list[RunMetrics]:
    """Evaluate run files against their recordings (each recording read once).

    Parameters
    ----------
    paths : iterable of path
        Run files (``.mcap`` written by ``replay run``).
    recordings_dir : path, optional
        Look for each run's recording here by file name first (then at its lineage's path).
    cache : RecordingCache, optional
        Recordings already read (shared between calls).
    progress : callable, optional
        Called with 1 after each run.

    Returns
    -------
    list of RunMetrics
        In the order of ``paths``; pool them with ``aggregate``. A run with smoothed estimates
        (``replay run --smooth``) gives two rows: the filtered one, then the smoothed one (its
        tracker named ``TRACKER+rts`` or ``TRACKER+lagN``).
    """
    cache = cache or RecordingCache()
    rows = []
    for path in paths:
        rows += evaluate_file_all(path, recordings_dir, cache)
        if progress is not None:
            progress(1)
    return rows


def write_outputs(rows: Sequence[RunMetrics], out: Path, *, sequence: str | None = None,
                  prefix: str = "", notes: list[str] | None = None) -> list[Path]:
    """summary.md/.csv, runs.csv and the three plots of ``rows`` into ``out``; the paths written.

    ``notes`` receives a line for every run a plot leaves out, saying why."""
    records = aggregate(rows)
    written = [out / f"{prefix}summary.md", out / f"{prefix}summary.csv", out / f"{prefix}runs.csv"]
    texts = [markdown_table(records, table_columns(records), COLUMN_LABELS) + "\n", table_csv(records), runs_csv(rows)]
    for path, text in zip(written, texts):  # complete or absent, as every output (common.atomic)
        write_file(path, text.encode(), overwrite=True, what="report file")
    written += write_plots(rows, out, sequence=sequence, prefix=prefix, notes=notes)
    return written


def write_plots(rows: Sequence[RunMetrics], out: Path, *, sequence: str | None = None, occlusion: str | None = None,
                seed: int | None = None, prefix: str = "", title: str = "", notes: list[str] | None = None) -> list[Path]:
    """The error-vs-occlusion, error-over-time and confusion plots that ``rows`` allow; the paths written.

    ``notes`` receives a line for every run the error-over-time plot leaves out, saying why."""
    from handreplay.replay import plots  # matplotlib only when plotting

    written: list[Path] = []
    drops = [r for r in rows if _pure_drop(r.info["occlusion"])]
    if len({r.info["drop"] for r in drops}) > 1:
        path = out / f"{prefix}error_vs_occlusion.png"
        plots.error_vs_occlusion(aggregate(drops, ("tracker", "occlusion", "drop")), path, title=title)
        written.append(path)
    chosen, left_out = sequence_runs(rows, sequence, occlusion, seed)
    classes = _classes(rows)
    if chosen:
        first = next(iter(chosen.values())).info
        path = out / f"{prefix}error_over_time.png"
        conditions = {(r.info["occlusion"], r.info["seed"]) for r in chosen.values()}
        where = f", occlusion {first['occlusion']}, seed {first['seed']}" if len(conditions) == 1 else ""
        plots.error_over_time({t: r.series for t, r in chosen.items()}, path, classes=classes,
                              title=title or f"{first['recording']}{where}")
        written.append(path)
        if notes is not None and left_out:
            more = f"; and {len(left_out) - 4} more" if len(left_out) > 4 else ""
            notes.append(f"{path.name} shows {len(chosen)} of {len(chosen) + len(left_out)} runs; left out: "
                         + "; ".join(left_out[:4]) + more)
    counts = confusion_by_tracker(rows, classes)
    if counts:
        path = out / f"{prefix}confusion.png"
        plots.confusion(counts, classes, path, title=title)
        written.append(path)
    return written


def _pure_drop(spec: str) -> bool:
    return spec == "none" or (spec.startswith("drop=") and "," not in spec)


def _classes(rows: Sequence[RunMetrics]) -> list[str]:
    """free, the runs' models in their priors' order, then any other label."""
    from handreplay.replay.plots import free_first

    names = [n for r in rows for n in r.series.model_names]
    names += [lab for r in rows for lab in dict.fromkeys(r.series.labels or [])]
    return free_first(dict.fromkeys(names))


MAX_TIME_SERIES = 8
"""Runs one error-over-time plot draws at most; beyond, one run per tracker of one occlusion and seed."""


def sequence_runs(rows: Sequence[RunMetrics], sequence: str | None = None, occlusion: str | None = None,
                  seed: int | None = None) -> tuple[dict[str, RunMetrics], list[str]]:
    """The runs of one recording for the error-over-time plot, by line label, and why the others are not.

    Every run of the recording (the first row's unless ``sequence`` names one) when there are at most
    ``MAX_TIME_SERIES`` and no occlusion or seed is asked for; else one run per tracker of one occlusion
    spec and seed (each defaults to the first row's). Lines are labelled by tracker, with the occlusion
    and seed where the runs differ in more than their tracker."""
    candidates = [r for r in rows if (sequence is None or r.info["recording"] == sequence)
                  and (occlusion is None or r.info["occlusion"] == occlusion) and (seed is None or r.info["seed"] == seed)]
    if not candidates:
        raise InputError(f"no evaluated run is of recording {sequence or 'any'}, occlusion {occlusion or 'any'}, "
                         f"seed {'any' if seed is None else seed}")
    first = candidates[0].info
    same = [r for r in candidates if r.info["recording"] == first["recording"] and r.info["group"] == first["group"]]
    if occlusion is not None or seed is not None or len(same) > MAX_TIME_SERIES:
        by_tracker: dict[str, RunMetrics] = {}
        for r in same:
            if r.info["occlusion"] == first["occlusion"] and r.info["seed"] == first["seed"]:
                by_tracker.setdefault(r.info["tracker"], r)
        same = list(by_tracker.values())
    trackers = [r.info["tracker"] for r in same]
    # Where the runs differ in more than the tracker, every label names its occlusion and seed.
    plain = len(set(trackers)) == len(trackers) and len({(r.info["occlusion"], r.info["seed"]) for r in same}) == 1
    chosen = {(r.info["tracker"] if plain else
               f"{r.info['tracker']} ({r.info['occlusion']}, seed {r.info['seed']})"): r for r in same}
    kept = {id(r) for r in same}
    left_out = []
    for r in rows:
        if id(r) in kept:
            continue
        why = ("another recording" if r.info["recording"] != first["recording"] else
               "another experiment" if r.info["group"] != first["group"] else
               f"not occlusion {first['occlusion']}, seed {first['seed']}")
        left_out.append(f"{r.info['tracker']} on {r.info['recording']} ({r.info['occlusion']}, seed {r.info['seed']}): {why}")
    return chosen, left_out


def confusion_by_tracker(rows: Sequence[RunMetrics], classes: Sequence[str]) -> dict[str, np.ndarray]:
    """Per tracker with action priors: confusion counts over every labelled frame of ``rows``."""
    out: dict[str, np.ndarray] = {}
    for row in rows:
        labels = row.series.labels
        if labels is None or row.info["priors"] is None:
            continue
        counts = confusion_counts(labels, row.series.decisions, classes)
        tracker = row.info["tracker"]
        out[tracker] = counts if tracker not in out else out[tracker] + counts
    return out



# -- changes against a baseline, with their spread

BOOTSTRAP_SAMPLES = 2000
BLOCK_FRAMES = 50
"""Frames per resampling block where an experiment has a single recording."""


def _unit_sums(rows: Sequence[RunMetrics], metric: str, units: str) -> dict[tuple[Any, str], tuple[float, float]]:
    """(seed, unit) -> (sum, count) of ``metric`` (``wa_mpjpe_mm`` or ``occ_wa_mpjpe_mm``) over each unit's frames.

    Units are the recordings (``units="recordings"``) or blocks of ``BLOCK_FRAMES`` frames of each
    recording (``"blocks"``).
    """
    out: dict[tuple[Any, str], tuple[float, float]] = {}
    for r in rows:
        s = r.series
        if metric == "occ_wa_mpjpe_mm":
            if s.occ_count is None:
                raise ValueError("runs evaluated without per-frame occluded counts")
            count = s.occ_count.astype(float)
            total = np.where(count > 0, np.nan_to_num(s.occ_wa_mm) * count, 0.0)
        elif metric == "wa_mpjpe_mm":
            count = np.where(np.isfinite(s.wa_mm), 20.0, 0.0)
            total = np.nan_to_num(s.wa_mm) * count
        else:
            raise ValueError(f"no per-frame sums for {metric!r}")
        block = (np.arange(len(count)) // BLOCK_FRAMES) if units == "blocks" else np.zeros(len(count), dtype=int)
        for b in np.unique(block):
            key = (r.info["seed"], f"{r.info['recording']}#{b}")
            t, n = out.get(key, (0.0, 0.0))
            sel = block == b
            out[key] = (t + float(total[sel].sum()), n + float(count[sel].sum()))
    return out


def change_with_spread(rows: Sequence[RunMetrics], base: Sequence[RunMetrics], metric: str, *, units: str,
                       seed: int = 0, samples: int = BOOTSTRAP_SAMPLES) -> dict[str, float]:
    """Relative change of ``metric`` of ``rows`` against ``base`` (the same recordings, seeds and masks).

    ``change``: pooled over everything, value / base value - 1. ``seed_std``: the standard
    deviation over seeds of the per-seed change. ``low``, ``high``: the 95 % paired bootstrap
    interval over units (recordings, or frame blocks of a single recording; every seed's
    frames of a resampled unit go together), ``samples`` resamples drawn from ``seed``.
    """
    a, b = _unit_sums(rows, metric, units), _unit_sums(base, metric, units)
    keys = sorted(set(a) & set(b))
    if not keys:
        return {"change": float("nan"), "seed_std": float("nan"), "low": float("nan"), "high": float("nan")}
    A = np.array([a[k] for k in keys])
    B = np.array([b[k] for k in keys])

    def ratio(sel: np.ndarray) -> float:
        num, den = A[sel].sum(axis=0), B[sel].sum(axis=0)
        return (num[0] / num[1]) / (den[0] / den[1]) - 1.0 if num[1] > 0 and den[1] > 0 and den[0] > 0 else np.nan

    everything = np.arange(len(keys))
    seeds = sorted({k[0] for k in keys})
    per_seed = [ratio(np.array([i for i, k in enumerate(keys) if k[0] == s])) for s in seeds]
    unit_names = sorted({k[1] for k in keys})
    members = [np.array([i for i, k in enumerate(keys) if k[1] == u]) for u in unit_names]
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(samples if len(unit_names) > 1 else 0):
        pick = rng.integers(0, len(unit_names), len(unit_names))
        draws.append(ratio(np.concatenate([members[i] for i in pick])))
    draws = [d for d in draws if np.isfinite(d)]
    low, high = (np.percentile(draws, [2.5, 97.5]) if draws else (np.nan, np.nan))
    return {"change": float(ratio(everything)), "seed_std": float(np.nanstd(per_seed)) if per_seed else float("nan"),
            "low": float(low), "high": float(high)}


def format_change(c: Mapping[str, float]) -> str:
    """'-45 % [-52, -38] ±2' : the change, its bootstrap interval and its spread over seeds, in percent."""
    if not math.isfinite(c.get("change", float("nan"))):
        return "-"
    text = f"{100 * c['change']:+.0f} %"
    if math.isfinite(c.get("low", float("nan"))):
        text += f" [{100 * c['low']:+.0f}, {100 * c['high']:+.0f}]"
    if math.isfinite(c.get("seed_std", float("nan"))) and c["seed_std"] > 0:
        text += f" ±{100 * c['seed_std']:.0f}"
    return text
