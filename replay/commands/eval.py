"""``replay eval``: metrics of finished runs against their recordings' ground truth; tables and plots."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from handreplay.recorder.errors import InputError
from handreplay.replay import plots
from handreplay.replay.commands.train import expand_recordings as expand_mcaps
from handreplay.replay.evaluate import (
    RecordingCache,
    RunMetrics,
    aggregate,
    evaluate_file,
    markdown_table,
    runs_csv,
    table_csv,
)
from handreplay.tracking.metrics import confusion_counts

TABLE_COLUMNS = ("tracker", "occlusion", "seeds", "runs", "wa_mpjpe_mm", "occ_wa_mpjpe_mm", "mpjpe_mm", "px",
                 "occ_px", "angle_deg", "action_acc", "free_acc", "action_decided", "latency_frames", "ms_per_frame")
COLUMN_LABELS = {
    "wa_mpjpe_mm": "WA-MPJPE mm", "occ_wa_mpjpe_mm": "occluded WA-MPJPE mm", "mpjpe_mm": "MPJPE mm",
    "px": "2D px", "occ_px": "occluded 2D px", "obs_px": "2D px (observed)", "angle_deg": "angle deg",
    "action_acc": "action frames right", "free_acc": "free frames right", "action_decided": "frames in an action",
    "latency_frames": "latency frames", "ms_per_frame": "frames/s", "decision_acc": "frames right",
    "detected": "executions detected",
}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate finished runs against ground truth (tables, CSV, plots)",
        description="Compute the metrics of docs/METRICS.md for each run (3D error absolute and wrist-aligned, of "
        "all and of the occluded keypoints; 2D error; finger-angle error; decision accuracy; switching latency; "
        "frames per second) against the recording it was made from (found from the run's lineage, its sha256 "
        "checked). Prints a Markdown table of the runs pooled per tracker and occlusion (mean ± std over seeds).",
    )
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN.mcap", help="run files (or folders of them)")
    p.add_argument("--recordings", type=Path, metavar="DIR",
                   help="look for the recordings here by file name (before the lineage's path)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="also write summary.md, summary.csv, runs.csv and PNG plots into DIR")
    p.add_argument("--sequence", metavar="NAME", help="recording file name for the error-over-time plot "
                   "(default: the first evaluated)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.recordings is not None and not args.recordings.is_dir():
        raise InputError("--recordings: no such directory", args.recordings)
    paths = expand_mcaps(args.runs)
    cache = RecordingCache()
    rows = [evaluate_file(p, args.recordings, cache)
            for p in tqdm(paths, desc="evaluating", unit="run", file=sys.stderr, disable=None, leave=False)]
    records = aggregate(rows)
    print(markdown_table(records, TABLE_COLUMNS, COLUMN_LABELS))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for name in write_outputs(rows, args.out, sequence=args.sequence):
            print(f"wrote {name}", file=sys.stderr)
    return 0


def write_outputs(rows: Sequence[RunMetrics], out: Path, *, sequence: str | None = None,
                  prefix: str = "") -> list[Path]:
    """summary.md/.csv, runs.csv and the three plots of ``rows`` into ``out``; the paths written."""
    records = aggregate(rows)
    written = [out / f"{prefix}summary.md", out / f"{prefix}summary.csv", out / f"{prefix}runs.csv"]
    written[0].write_text(markdown_table(records, TABLE_COLUMNS, COLUMN_LABELS) + "\n")
    written[1].write_text(table_csv(records))
    written[2].write_text(runs_csv(rows))
    written += write_plots(rows, out, sequence=sequence, prefix=prefix)
    return written


def write_plots(rows: Sequence[RunMetrics], out: Path, *, sequence: str | None = None, occlusion: str | None = None,
                seed: int | None = None, prefix: str = "", title: str = "") -> list[Path]:
    """The error-vs-occlusion, error-over-time and confusion plots that ``rows`` allow; the paths written."""
    written: list[Path] = []
    drops = [r for r in rows if _pure_drop(r.info["occlusion"])]
    if len({r.info["drop"] for r in drops}) > 1:
        path = out / f"{prefix}error_vs_occlusion.png"
        plots.error_vs_occlusion(aggregate(drops, ("tracker", "occlusion", "drop")), path, title=title)
        written.append(path)
    chosen = sequence_runs(rows, sequence, occlusion, seed)
    classes = _classes(rows)
    if chosen:
        first = next(iter(chosen.values())).info
        path = out / f"{prefix}error_over_time.png"
        plots.error_over_time({t: r.series for t, r in chosen.items()}, path, classes=classes,
                              title=title or f"{first['recording']}, occlusion {first['occlusion']}, seed {first['seed']}")
        written.append(path)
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
    names = [n for r in rows for n in r.series.model_names]
    names += [lab for r in rows for lab in dict.fromkeys(r.series.labels or [])]
    return plots.free_first(dict.fromkeys(names))


def sequence_runs(rows: Sequence[RunMetrics], sequence: str | None = None, occlusion: str | None = None,
                  seed: int | None = None) -> dict[str, RunMetrics]:
    """One run per tracker of one recording, occlusion spec and seed (each defaults to the first row's)."""
    candidates = [r for r in rows if (sequence is None or r.info["recording"] == sequence)
                  and (occlusion is None or r.info["occlusion"] == occlusion) and (seed is None or r.info["seed"] == seed)]
    if not candidates:
        raise InputError(f"no evaluated run is of recording {sequence or 'any'}, occlusion {occlusion or 'any'}, "
                         f"seed {'any' if seed is None else seed}")
    first = candidates[0].info
    return {r.info["tracker"]: r for r in candidates
            if all(r.info[k] == first[k] for k in ("recording", "occlusion", "seed", "group"))}


def confusion_by_tracker(rows: Sequence[RunMetrics], classes: Sequence[str]) -> dict[str, object]:
    """Per tracker with action priors: confusion counts over every labelled frame of ``rows``."""
    out: dict[str, object] = {}
    for row in rows:
        labels = row.series.labels
        if labels is None or row.info["priors"] is None:
            continue
        counts = confusion_counts(labels, row.series.decisions, classes)
        tracker = row.info["tracker"]
        out[tracker] = counts if tracker not in out else out[tracker] + counts  # type: ignore[operator]
    return out

