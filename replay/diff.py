"""Compare two runs of one recording frame by frame: where their estimates, errors and decisions part.

``diff_runs(a, b)`` aligns two run files on the recording frames both hold and gives, per frame:

- the distance between the two estimates, ``d_t = (1/21) sum_j ||x^A_tj - x^B_tj||`` (mm), the same
  mean joint distance that ``docs/METRICS.md`` uses against ground truth;
- each run's wrist-aligned 3D error against the recording's ground truth (mm, NaN without it) and
  their difference ``e^B_t - e^A_t`` (positive: B is worse there);
- each run's decision, and whether they differ.

The *first divergence* is the first common frame where ``d_t`` exceeds the tolerance or the
decisions differ (each is also reported on its own). The lineages are compared key by key, so the
report says what made the runs differ (tracker, seed, occlusion, a setting, the priors, the code).
``write_png`` plots it; ``write_rrd`` logs both runs on one Rerun timeline.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.formats.recording import Recording, wrist_is_measured
from handreplay.formats.run_file import Run, check_finite_run, read_run
from handreplay.replay.defaults import DEFAULT_TOLERANCE_MM
from handreplay.replay.evaluate import RecordingCache, locate_recording
from handreplay.tracking.metrics import joint_errors, root_aligned_errors


@dataclass(frozen=True)
class RunDiff:
    """Two runs compared on their common frames (T rows)."""

    a: Run
    b: Run
    frames: np.ndarray
    """(T,) recording frames both runs hold."""
    difference_mm: np.ndarray
    """(T,) mean distance between the two estimates' joints (mm)."""
    error_a_mm: np.ndarray
    """(T,) wrist-aligned 3D error of A against ground truth (mm; NaN without it)."""
    error_b_mm: np.ndarray
    decisions_a: list[str]
    decisions_b: list[str]
    labels: list[str] | None
    """Ground-truth labels of the common frames, where the recording has them."""
    tolerance_mm: float
    lineage_changes: dict[str, tuple[Any, Any]]
    """Lineage keys (dotted) whose values differ, with A's and B's value."""
    recording: Recording | None

    @property
    def decisions_differ(self) -> np.ndarray:
        return np.array([x != y for x, y in zip(self.decisions_a, self.decisions_b, strict=True)], dtype=bool)

    @property
    def has_truth(self) -> bool:
        return bool(np.isfinite(self.error_a_mm).any())

    def first_frame(self, where: np.ndarray) -> int | None:
        hits = np.flatnonzero(where)
        return int(self.frames[hits[0]]) if hits.size else None

    def summary(self) -> dict[str, Any]:
        """The comparison's figures as JSON values (None where a figure does not exist)."""
        d = self.difference_mm
        differ = self.decisions_differ
        first_estimate = self.first_frame(d > self.tolerance_mm)
        first_decision = self.first_frame(differ)
        firsts = [f for f in (first_estimate, first_decision) if f is not None]
        worst = int(np.argmax(d)) if d.size else None

        def num(value: float) -> float | None:
            return None if value is None or not math.isfinite(value) else round(float(value), 4)

        def run_info(run: Run) -> dict[str, Any]:
            lineage = run.lineage
            return {"path": str(run.path), "tracker": lineage.get("tracker"), "seed": lineage.get("seed"),
                    "occlusion": (lineage.get("occlusion") or {}).get("spec"), "run_id": lineage.get("run_id"),
                    "frames": len(run.frames), "switches": int(sum(x != y for x, y in zip(run.decisions[1:],
                                                                                         run.decisions[:-1])))}

        out: dict[str, Any] = {
            "a": run_info(self.a),
            "b": run_info(self.b),
            "lineage_changes": {k: [v[0], v[1]] for k, v in self.lineage_changes.items()},
            "common_frames": int(len(self.frames)),
            "tolerance_mm": self.tolerance_mm,
            "difference_mm": {"mean": num(d.mean()), "p95": num(np.percentile(d, 95)), "max": num(d.max()),
                              "max_frame": int(self.frames[worst]) if worst is not None else None},
            "decision_agreement": num(1.0 - differ.mean()),
            "first_divergence": None if not firsts else {
                "frame": min(firsts),
                "estimate": first_estimate is not None and first_estimate == min(firsts),
                "decision": first_decision is not None and first_decision == min(firsts)},
            "first_estimate_divergence": first_estimate,
            "first_decision_difference": first_decision,
            "error_mm": None,
        }
        if self.has_truth:
            delta = self.error_b_mm - self.error_a_mm
            out["error_mm"] = {"a": num(np.nanmean(self.error_a_mm)), "b": num(np.nanmean(self.error_b_mm)),
                               "b_minus_a": num(np.nanmean(delta)),
                               "b_worse_share": num(np.mean(delta[np.isfinite(delta)] > 0))}
        return out

    def per_frame(self) -> dict[str, list[Any]]:
        """The per-frame series as JSON lists (rounded to 0.1 um: JSON of 1000s of frames stays small)."""
        def values(x: np.ndarray) -> list[float | None]:
            return [None if not math.isfinite(v) else round(float(v), 4) for v in x]

        return {"frame": self.frames.tolist(), "difference_mm": values(self.difference_mm),
                "error_a_mm": values(self.error_a_mm), "error_b_mm": values(self.error_b_mm),
                "decision_a": list(self.decisions_a), "decision_b": list(self.decisions_b),
                "label": list(self.labels) if self.labels is not None else None}

    def regression(self, fail_on: str) -> float | None:
        """The figure ``--fail-above`` compares: mean estimate difference, or B's mean error minus A's (mm)."""
        if fail_on == "difference":
            return float(self.difference_mm.mean())
        if not self.has_truth:
            return None
        return float(np.nanmean(self.error_b_mm - self.error_a_mm))


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix.rstrip("."): value}


# Keys that differ between any two runs written elsewhere (paths), or follow from the others (run_id).
_IGNORED_KEYS = ("input.path", "input.resolved_path", "priors.path", "input.dataset.root", "run_id")
_FIRST_KEYS = ("tracker", "seed", "occlusion.spec", "frames", "priors.sha256", "input.sha256", "code_version")


def _priority(key: str) -> tuple[int, str]:
    """What made two runs differ, most telling first: tracker, seed, occlusion, frames, priors, input, code."""
    for rank, first in enumerate(_FIRST_KEYS):
        if key == first or key.startswith(first + "."):
            return rank, key
    return len(_FIRST_KEYS), key


def lineage_changes(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """Dotted lineage keys whose values differ between two runs (paths and the run id left out), most
    telling first."""
    fa, fb = _flatten(a), _flatten(b)
    keys = sorted((k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k) and k not in _IGNORED_KEYS), key=_priority)
    return {k: (fa.get(k), fb.get(k)) for k in keys}


def diff_runs(a_path: str | os.PathLike[str], b_path: str | os.PathLike[str], *,
              tolerance_mm: float = DEFAULT_TOLERANCE_MM, recordings_dir: Path | None = None) -> RunDiff:
    """Compare two runs of the same recording; ``InputError`` when they are of different recordings or
    share no frame."""
    if not tolerance_mm > 0:
        raise InputError(f"--tolerance must be a positive number of mm, got {tolerance_mm}")
    a, b = read_run(a_path), read_run(b_path)
    for run in (a, b):
        check_finite_run(run)
    sha_a, sha_b = ((r.lineage.get("input") or {}).get("sha256") for r in (a, b))
    if sha_a != sha_b:
        raise InputError(f"the runs are of different recordings ({Path(a_path).name}: sha256 {str(sha_a)[:12]}, "
                         f"{Path(b_path).name}: {str(sha_b)[:12]}): nothing to compare frame by frame", b_path)
    frames, ia, ib = np.intersect1d(a.frames, b.frames, return_indices=True)
    if not frames.size:
        raise InputError(f"the runs share no frame ({Path(a_path).name}: {a.frames[0]}..{a.frames[-1]}, "
                         f"{Path(b_path).name}: {b.frames[0]}..{b.frames[-1]})", b_path)
    difference = 1000.0 * joint_errors(a.joints[ia], b.joints[ib]).mean(axis=1)
    error_a = error_b = np.full(len(frames), np.nan)
    labels = None
    recording = None
    try:
        cache = RecordingCache()
        recording = cache.recording(locate_recording(a, recordings_dir, cache))
    except InputError:
        recording = None  # compared without ground truth; the caller says so
    if recording is not None:
        if frames.max() >= recording.n_frames:
            raise InputError(f"run frames reach {frames.max()}, the recording has {recording.n_frames}", a_path)
        if recording.joints is not None:
            truth = recording.joints[frames]
            measured = wrist_is_measured(recording.info)  # the error ``replay eval`` scores (docs/METRICS.md)
            error_a = 1000.0 * root_aligned_errors(a.joints[ia], truth, measured)[:, 1:].mean(axis=1)
            error_b = 1000.0 * root_aligned_errors(b.joints[ib], truth, measured)[:, 1:].mean(axis=1)
        if recording.labels is not None:
            labels = [recording.labels[i] for i in frames]
    return RunDiff(a=a, b=b, frames=frames, difference_mm=difference, error_a_mm=error_a, error_b_mm=error_b,
                   decisions_a=[a.decisions[i] for i in ia], decisions_b=[b.decisions[i] for i in ib], labels=labels,
                   tolerance_mm=float(tolerance_mm), lineage_changes=lineage_changes(a.lineage, b.lineage),
                   recording=recording)


def _label(run: Run) -> str:
    return f"{run.path.name} ({run.lineage.get('tracker')})"


def format_diff(diff: RunDiff, *, top: int = 5) -> str:
    """The human-readable report of a comparison."""
    s = diff.summary()
    lines: list[str] = []
    add = lines.append
    for key in ("a", "b"):
        r = s[key]
        add(f"{key.upper()}: {r['path']}: {r['tracker']}, seed {r['seed']}, occlusion {r['occlusion']}, "
            f"{r['frames']} frames, {r['switches']} switches (run {r['run_id']})")
    changes = s["lineage_changes"]
    if changes:
        shown = [f"{k} ({_short(v[0])} | {_short(v[1])})" for k, v in list(changes.items())[:8]]
        add("differ in:   " + "; ".join(shown) + (f"; and {len(changes) - 8} more (--json lists them)"
                                                    if len(changes) > 8 else ""))
    else:
        same_file = s["a"]["path"] == s["b"]["path"]
        add("differ in:   nothing" + ("" if same_file else " but paths") + " (same inputs, settings, seed and code)")
    d = s["difference_mm"]
    add(f"frames:      {s['common_frames']} in common")
    add(f"estimates:   {_fmt(d['mean'], '.2f')} mm apart on average (mean joint distance), 95th percentile "
        f"{_fmt(d['p95'], '.2f')}, max {_fmt(d['max'], '.2f')} at frame {_fmt(d['max_frame'])}")
    e = s["error_mm"]
    if e is not None:
        worse = None if e["b_worse_share"] is None else 100 * e["b_worse_share"]
        add(f"error:       wrist-aligned 3D error A {_fmt(e['a'], '.2f')} mm, B {_fmt(e['b'], '.2f')} mm "
            f"(B - A {_fmt(e['b_minus_a'], '+.2f')} mm; B worse on {_fmt(worse, '.0f')}% of frames)")
    else:
        add("error:       no ground truth (the recording has none, or was not found: give --recordings DIR)")
    agreement = None if s["decision_agreement"] is None else 100 * s["decision_agreement"]
    add(f"decisions:   agree on {_fmt(agreement, '.1f')}% of frames")
    first = s["first_divergence"]
    if first is None:
        add(f"divergence:  none: estimates within {diff.tolerance_mm:g} mm and decisions equal on every common frame")
    else:
        parts = []
        if s["first_estimate_divergence"] is not None:
            i = int(np.searchsorted(diff.frames, s["first_estimate_divergence"]))
            parts.append(f"estimates beyond {diff.tolerance_mm:g} mm from frame {s['first_estimate_divergence']} "
                         f"({_fmt(diff.difference_mm[i], '.1f')} mm)")
        if s["first_decision_difference"] is not None:
            i = int(np.searchsorted(diff.frames, s["first_decision_difference"]))
            parts.append(f"decisions differ from frame {s['first_decision_difference']} "
                         f"(A {diff.decisions_a[i]}, B {diff.decisions_b[i]})")
        add(f"divergence:  first at frame {first['frame']}: " + "; ".join(parts))
    order = [i for i in np.argsort(-diff.difference_mm, kind="stable")[:top] if diff.difference_mm[i] > 0]
    add("largest:     " + (", ".join(f"frame {diff.frames[i]} ({_fmt(diff.difference_mm[i], '.1f')} mm)" for i in order)
                           or "none: the estimates are equal on every common frame"))
    return "\n".join(lines)


def _fmt(value: Any, spec: str = "") -> str:
    """``value`` in format ``spec``; "n/a" where the figure does not exist (None, or a number that is not finite):
    a run without a metric, or a comparison where it has no frame, prints as such instead of failing."""
    if value is None or (isinstance(value, (float, np.floating)) and not math.isfinite(value)):
        return "n/a"
    return format(value, spec)


def _short(value: Any, width: int = 24) -> str:
    text = str(value)
    return text if len(text) <= width else text[: width - 3] + "..."
