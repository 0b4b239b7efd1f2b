"""PNG plots of evaluated runs (matplotlib, Agg backend; same data -> same bytes on one machine).

``error_vs_occlusion``: error against the random-dropout rate, one line per tracker;
``error_over_time``: one sequence's per-frame error per tracker, with the labels and each
tracker's decisions as strips below; ``confusion``: row-normalised confusion matrix of the
decisions against the labels.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap

from handreplay.recorder.atomic import atomic_path, write_errors
from handreplay.replay.evaluate import FrameSeries
from handreplay.tracking.metrics import FREE

TRACKER_COLORS = {"pf": "tab:blue", "lm": "tab:orange", "pf-free": "tab:cyan", "lm-free": "tab:red"}
_STYLE = {"pf": "-", "lm": "-", "pf-free": "--", "lm-free": "--"}


def _save(fig: Any, path: str | os.PathLike[str]) -> None:
    """Save through a temporary file (``recorder.atomic``): a full disk leaves no half-written PNG."""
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


def _class_ids(values: Sequence[str], classes: Sequence[str]) -> np.ndarray:
    index = {c: i for i, c in enumerate(classes)}
    return np.array([index.get(v, -1) for v in values], dtype=float)


def error_over_time(series: Mapping[str, FrameSeries], path: str | os.PathLike[str], *, classes: Sequence[str],
                    title: str = "") -> None:
    """Per-frame wrist-aligned error per tracker (occluded keypoints dotted), labels and decisions below.

    Switching decisions appear as the colour changes of each tracker's strip and as ticks
    on the error axis at the frames where the decision changed.
    """
    names = list(series)
    fig = plt.figure(figsize=(11, 3.2 + 0.35 * (len(names) + 1)))
    grid = fig.add_gridspec(2, 1, height_ratios=[3.0, 0.35 * (len(names) + 1)], hspace=0.08)
    ax = fig.add_subplot(grid[0])
    strip = fig.add_subplot(grid[1], sharex=ax)
    labels: list[str] | None = None
    for name in names:
        s = series[name]
        color = TRACKER_COLORS.get(name)
        ax.plot(s.frames, s.wa_mm, color=color, linewidth=1.0, label=f"{name} (all)")
        if np.isfinite(s.occ_wa_mm).any():
            ax.plot(s.frames, s.occ_wa_mm, color=color, linewidth=0.8, linestyle=":", label=f"{name} (occluded)")
        switches = [f for i, f in enumerate(s.frames[1:], 1) if s.decisions[i] != s.decisions[i - 1]]
        ax.plot(switches, np.zeros(len(switches)), linestyle="none", marker="|", markersize=10, color=color)
        labels = labels or s.labels
    ax.set_ylabel("wrist-aligned error (mm)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4, loc="upper right")
    rows = ([("labels", labels)] if labels is not None else []) + [(n, series[n].decisions) for n in names]
    image = np.stack([_class_ids(values, classes) for _, values in rows])
    frames = series[names[0]].frames
    cmap = ListedColormap(["0.9"] + [plt.get_cmap("tab10")(i) for i in range(len(classes) - 1)])
    strip.imshow(np.ma.masked_less(image, 0), aspect="auto", interpolation="nearest", cmap=cmap,
                 vmin=-0.5, vmax=len(classes) - 0.5,
                 extent=(frames[0] - 0.5, frames[-1] + 0.5, len(rows) - 0.5, -0.5))
    strip.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=7)
    strip.set_xlabel("frame")
    handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(i)) for i in range(len(classes))]
    strip.legend(handles, classes, fontsize=6, ncol=len(classes), loc="upper center", bbox_to_anchor=(0.5, -0.55),
                 frameon=False)
    plt.setp(ax.get_xticklabels(), visible=False)
    if title:
        ax.set_title(title)
    fig.subplots_adjust(left=0.12, right=0.98, top=0.92, bottom=0.28)
    _save(fig, path)


def confusion(counts: Mapping[str, np.ndarray], classes: Sequence[str], path: str | os.PathLike[str], *,
              title: str = "") -> None:
    """Row-normalised confusion matrices (true label x decision), one panel per tracker."""
    names = list(counts)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4.0), squeeze=False)
    short = [c if len(c) <= 12 else c[:11] + "." for c in classes]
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


def free_first(classes: Sequence[str]) -> list[str]:
    """``free`` first, then the other classes in their order."""
    return [FREE] + [c for c in classes if c != FREE]
