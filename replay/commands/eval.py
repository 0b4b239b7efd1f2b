"""``replay eval``: metrics of finished runs against their recordings' ground truth; tables and plots."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from handreplay.common.atomic import make_folder
from handreplay.common.errors import InputError
from handreplay.common.progress import progress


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
    # The library loads numpy, mcap and more: imported here, so that --help and argument errors answer at once.
    from handreplay.replay.evaluate import (
        COLUMN_LABELS,
        aggregate,
        evaluate,
        markdown_table,
        table_columns,
        write_outputs,
    )
    from handreplay.replay.pipeline import expand_mcaps

    if args.recordings is not None and not args.recordings.is_dir():
        raise InputError("--recordings: no such directory", args.recordings)
    paths = expand_mcaps(args.runs)
    with progress(len(paths), "evaluating", "run") as bar:
        rows = evaluate(paths, args.recordings, progress=bar.update)
    records = aggregate(rows)
    print(markdown_table(records, table_columns(records), COLUMN_LABELS))
    if args.out is not None:
        make_folder(args.out)
        notes: list[str] = []
        for name in write_outputs(rows, args.out, sequence=args.sequence, notes=notes):
            print(f"wrote {name}", file=sys.stderr)
        for note in notes:
            print(f"replay eval: note: {note}", file=sys.stderr)
    return 0
