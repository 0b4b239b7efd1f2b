"""PNG plots of evaluated runs (matplotlib, Agg backend; same data -> same bytes on one machine).

``error_vs_occlusion``: error against the random-dropout rate, one line per tracker;
``error_over_time``: one sequence's per-frame error per run, with the labels and each run's
decisions as strips below; ``confusion``: row-normalised confusion matrix of the decisions
against the labels; ``run_diff``: two runs frame by frame (``replay diff``). Classes (free, then
the actions) take the models' colours of every view (``replay/colors.py``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap

from handreplay.common.atomic import atomic_path, write_errors
from handreplay.replay import colors
from handreplay.replay.evaluate import FrameSeries
from handreplay.tracking.metrics import FREE

if TYPE_CHECKING:
    from handreplay.replay.diff import RunDiff

TRACKER_COLORS = {"pf": "tab:blue", "lm": "tab:orange", "pf-free": "tab:cyan", "lm-free": "tab:red"}
_STYLE = {"pf": "-", "lm": "-", "pf-free": "--", "lm-free": "--"}


def _save(fig: Any, path: str | os.PathLike[str]) -> None:
    """Save through a temporary file (``common.atomic``): a full disk leaves no half-written PNG."""
    try:
        with atomic_path(path, overwrite=True, what="plot") as tmp, write_errors(path):
            # No Software/date metadata: the bytes depend on the data only.
            fig.savefig(tmp, format=Path(path).suffix.lstrip(".") or "png", dpi=100, metadata={"Software": None})
    finally:
        plt.close(fig)


def error_vs_occlusion(records: Sequence[Mapping[str, Any]], path: str | os.PathLike[str], *,
                       metrics: Sequence[tuple[str, str]] = (("occ_wa_mpjpe_mm", "occluded keypoints"),
                                                             ("wa_mpjpe_mm", "all keypoints")),
                       title: str = "") -> None:
    """Error against dropout rate (``drop`` of each record), one line per tracker, error bars = std over seeds."""
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.0 * len(metrics), 3.6), squeeze=False)
    trackers = list(dict.fromkeys(r["tracker"] for r in records))
    for ax, (metric, name) in zip(axes[0], metrics, strict=True):
        for tracker in trackers:
            rows = sorted((r for r in records if r["tracker"] == tracker and np.isfinite(r[metric])),
                          key=lambda r: r["drop"])
            if not rows:
                continue
            x = [100 * r["drop"] for r in rows]
            ax.errorbar(x, [r[metric] for r in rows], yerr=[r[f"{metric}_std"] for r in rows], capsize=3,
                        color=TRACKER_COLORS.get(tracker), linestyle=_STYLE.get(tracker, "-"), marker="o",
                        label=tracker)
        ax.set_xlabel("random keypoint dropout (%)")
        ax.set_ylabel("wrist-aligned 3D error (mm)")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)


def _class_colors(classes: Sequence[str]) -> ListedColormap:
    """One colour per class in the order given (free first): the models' colours of every view."""
    return ListedColormap([colors.model_color_float(i) for i in range(len(classes))])


def decision_strip(strip: Any, rows: Sequence[tuple[str, Any, Any]], classes: Sequence[str],
                   *, legend_below: float = -0.6) -> None:
    """Rows of per-frame classes (name, frames, values) as coloured bands on one frame axis, with a legend
    of the classes that occur, in rows of at most 7 below the axis (so it never covers the bands).

    Frames a row does not have stay white: runs of different frame ranges share the strip."""
    first = min(int(np.min(f)) for _, f, _ in rows if len(f))
    last = max(int(np.max(f)) for _, f, _ in rows if len(f))
    index = {c: i for i, c in enumerate(classes)}
    image = np.full((len(rows), last - first + 1), -1.0)
    for r, (_, frames, values) in enumerate(rows):
        image[r, np.asarray(frames, dtype=int) - first] = [index.get(v, -1) for v in values]
    cmap = _class_colors(classes)
    strip.imshow(np.ma.masked_less(image, 0), aspect="auto", interpolation="nearest", cmap=cmap,
                 vmin=-0.5, vmax=len(classes) - 0.5, extent=(first - 0.5, last + 0.5, len(rows) - 0.5, -0.5))
    strip.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=7)
    strip.set_xlabel("frame")
    present = sorted({int(v) for v in image[image >= 0].ravel()})
    handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(i)) for i in present]
    strip.legend(handles, [classes[i] for i in present], fontsize=7, ncol=min(len(present), 7), loc="upper center",
                 bbox_to_anchor=(0.5, legend_below), frameon=False)


def _strip_height(n_rows: int, n_classes: int) -> float:
    """Inches below the error axis: the bands and the legend's rows."""
    return 0.3 * n_rows + 0.25 * math.ceil(n_classes / 7) + 0.6


def error_over_time(series: Mapping[str, FrameSeries], path: str | os.PathLike[str], *, classes: Sequence[str],
                    title: str = "") -> None:
    """Per-frame wrist-aligned error per run (occluded keypoints dotted), labels and decisions below.

    ``series`` maps a line label (a tracker, or "tracker (occlusion, seed N)") to its run. Switching
    decisions appear as the colour changes of each run's strip and as ticks on the error axis at the
    frames where the decision changed.
    """
    names = list(series)
    labelled = next((s for s in series.values() if s.labels is not None), None)
    rows = ([("labels", labelled.frames, labelled.labels)] if labelled is not None else []) + \
        [(n, series[n].frames, series[n].decisions) for n in names]
    below = _strip_height(len(rows), len(classes))
    fig = plt.figure(figsize=(11, 3.4 + below))
    grid = fig.add_gridspec(2, 1, height_ratios=[3.0, 0.3 * len(rows)], hspace=0.08)
    ax = fig.add_subplot(grid[0])
    strip = fig.add_subplot(grid[1], sharex=ax)
    seen: dict[str, int] = {}
    for name in names:
        s = series[name]
        tracker = name.split(" ")[0]
        color = TRACKER_COLORS.get(tracker)
        style = ("-", "-.", (0, (5, 1)), (0, (3, 1, 1, 1)))[seen.get(tracker, 0) % 4]
        seen[tracker] = seen.get(tracker, 0) + 1
        ax.plot(s.frames, s.wa_mm, color=color, linewidth=1.0, linestyle=style, label=f"{name}: all keypoints")
        if np.isfinite(s.occ_wa_mm).any():
            ax.plot(s.frames, s.occ_wa_mm, color=color, linewidth=0.8, linestyle=":", label=f"{name}: occluded")
        switches = [f for i, f in enumerate(s.frames[1:], 1) if s.decisions[i] != s.decisions[i - 1]]
        ax.plot(switches, np.zeros(len(switches)), linestyle="none", marker="|", markersize=10, color=color)
    ax.set_ylabel("wrist-aligned error (mm)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    # Outside the axes, above: the lines stay visible however many runs there are.
    ax.legend(fontsize=7, ncol=min(4, 2 * len(names)), loc="lower left", bbox_to_anchor=(0.0, 1.01), frameon=False)
    decision_strip(strip, rows, classes, legend_below=-0.9 / max(len(rows), 1) - 0.3)
    plt.setp(ax.get_xticklabels(), visible=False)
    if title:
        fig.suptitle(title, fontsize=10)
    height = 3.4 + below
    fig.subplots_adjust(left=0.14, right=0.98, top=1 - 0.75 / height, bottom=(below - 0.3 * len(rows) + 0.35) / height)
    _save(fig, path)


def confusion(counts: Mapping[str, np.ndarray], classes: Sequence[str], path: str | os.PathLike[str], *,
              title: str = "") -> None:
    """Row-normalised confusion matrices (true label x decision), one panel per tracker."""
    names = list(counts)
    # Room for the longest class name below and beside each matrix, so no label is cut.
    room = 0.075 * max(len(c) for c in classes)
    cell = 0.22 if len(classes) > 8 else 0.4
    side = max(3.0, cell * len(classes))
    fig, axes = plt.subplots(1, len(names), figsize=((side + room + 0.6) * len(names), side + room + 0.8),
                             squeeze=False)
    short = list(classes)
    for ax, name in zip(axes[0], names, strict=True):
        c = np.asarray(counts[name], dtype=float)
        rows = c.sum(axis=1, keepdims=True)
        share = np.divide(c, rows, out=np.zeros_like(c), where=rows > 0)
        ax.imshow(share, vmin=0.0, vmax=1.0, cmap="Blues")
        for i in range(len(classes)):
            for j in range(len(classes)):
                ax.text(j, i, f"{100 * share[i, j]:.0f}", ha="center", va="center", fontsize=7,
                        color="white" if share[i, j] > 0.5 else "black")
        ax.set_xticks(range(len(classes)), short, rotation=60, ha="right", fontsize=7)
        ax.set_yticks(range(len(classes)), short, fontsize=7)
        ax.set_xlabel("decision")
        ax.set_ylabel("label")
        ax.set_title(name, fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)


def run_diff(diff: RunDiff, path: str | os.PathLike[str]) -> None:
    """Two runs frame by frame: their errors (when the recording has ground truth), the distance
    between their estimates with the tolerance and the first divergence, and their decisions."""
    name_a, name_b = f"A: {diff.a.path.name}", f"B: {diff.b.path.name}"
    classes = free_first(dict.fromkeys(list(diff.a.model_names) + list(diff.b.model_names) + list(diff.labels or [])))
    rows = ([("labels", diff.frames, diff.labels)] if diff.labels is not None else []) + \
        [("A", diff.frames, diff.decisions_a), ("B", diff.frames, diff.decisions_b)]
    below = _strip_height(len(rows), len(classes))
    panels = 2 if diff.has_truth else 1
    height = 2.4 * panels + 0.9 + below
    fig = plt.figure(figsize=(11, height))
    grid = fig.add_gridspec(panels + 1, 1, height_ratios=[2.4] * panels + [0.3 * len(rows)], hspace=0.12)
    axes = [fig.add_subplot(grid[i]) for i in range(panels)]
    strip = fig.add_subplot(grid[panels], sharex=axes[0])
    for ax in axes[1:]:
        ax.sharex(axes[0])
    first = diff.summary()["first_divergence"]
    if diff.has_truth:
        ax = axes[0]
        ax.plot(diff.frames, diff.error_a_mm, color="tab:blue", linewidth=1.0, label=name_a)
        ax.plot(diff.frames, diff.error_b_mm, color="tab:orange", linewidth=1.0, label=name_b)
        ax.set_ylabel("wrist-aligned\n3D error (mm)")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7, ncol=2, loc="lower left", bbox_to_anchor=(0.0, 1.01), frameon=False)
    ax = axes[-1]
    ax.plot(diff.frames, diff.difference_mm, color="0.2", linewidth=1.0, label="distance between the estimates")
    ax.axhline(diff.tolerance_mm, color="tab:red", linewidth=0.8, linestyle="--",
               label=f"tolerance {diff.tolerance_mm:g} mm")
    if first is not None:
        for a in axes:
            a.axvline(first["frame"], color="tab:red", linewidth=0.8, alpha=0.7)
        why = " and ".join(w for w in ("estimate", "decision") if first[w])
        ax.annotate(f"first divergence: frame {first['frame']} ({why})", (first["frame"], diff.tolerance_mm),
                    xytext=(4, 4), textcoords="offset points", fontsize=7, color="tab:red")
    ax.set_ylabel("A-B estimate\ndistance (mm)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, loc="upper right", framealpha=0.8)
    for a in axes:
        a.grid(alpha=0.3)
        plt.setp(a.get_xticklabels(), visible=False)
    decision_strip(strip, rows, classes, legend_below=-0.9 / len(rows) - 0.3)
    fig.suptitle(f"{name_a} ({diff.a.lineage.get('tracker')}) vs {name_b} ({diff.b.lineage.get('tracker')})",
                 fontsize=10)
    fig.subplots_adjust(left=0.12, right=0.98, top=1 - 0.75 / height, bottom=(below - 0.3 * len(rows) + 0.35) / height)
    _save(fig, path)


def free_first(classes: Iterable[str]) -> list[str]:
    """``free`` first, then the other classes in their order."""
    return [FREE] + [c for c in classes if c != FREE]


def lag_curve(curves: Mapping[str, Mapping[str, Sequence[tuple[float, float, float, float]]]],
              path: str | os.PathLike[str], *, title: str = "") -> None:
    """Error change against lm-free over the smoothing lag (``replay run --smooth lag=N``).

    ``curves``: tracker -> occlusion -> points (lag, change, low, high) in fractions (lag ``inf``:
    fixed-interval smoothing, drawn at the right end; lag 0: the filtered estimate); the
    intervals as bars.
    """
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    finite = sorted({lag for occ in curves.values() for pts in occ.values() for lag, *_ in pts if math.isfinite(lag)})
    right = (max(finite) if finite else 0.0) * 1.25 + 5.0
    markers = ["o", "s", "^", "D", "v"]
    for k, (tracker, per_occlusion) in enumerate(curves.items()):
        for j, (occlusion, points) in enumerate(per_occlusion.items()):
            pts = sorted(((right if not math.isfinite(lag) else lag), c, lo, hi) for lag, c, lo, hi in points)
            x = np.array([p[0] for p in pts])
            y = 100 * np.array([p[1] for p in pts])
            lo = 100 * np.array([p[2] for p in pts])
            hi = 100 * np.array([p[3] for p in pts])
            err = np.vstack([np.where(np.isfinite(lo), y - lo, 0.0), np.where(np.isfinite(hi), hi - y, 0.0)])
            ax.errorbar(x, y, yerr=err, marker=markers[j % len(markers)], linestyle="-" if k == 0 else "--",
                        color=f"C{j}", capsize=3, label=f"{tracker}, {occlusion}")
    ticks = [*finite, right]
    ax.set_xticks(ticks, [f"{t:g}" for t in finite] + ["all (RTS)"])
    ax.axhline(0.0, color="grey", linewidth=0.8)
    ax.set_xlabel("lag N (frames of the future used; 0 = filtered)")
    ax.set_ylabel("error vs lm-free (%)")
    ax.set_title(title or "Smoothing: error against the lag")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    _save(fig, path)
