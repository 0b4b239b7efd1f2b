"""``replay export RUN.mcap --format csv|parquet|json|mediapipe``: a run as a table, one row a frame.

The table and its writers: ``formats/run_table.py`` (columns in docs/EXPORT.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from handreplay.common.atomic import check_output
from handreplay.common.inputs import check_regular

# formats.run_table.FORMATS and SUFFIXES, spelt here so that --help answers without loading numpy
# (tests/test_export.py holds them so).
FORMAT_CHOICES = ("csv", "parquet", "json", "mediapipe")
DEFAULT_SUFFIXES = {"csv": ".csv", "parquet": ".parquet", "json": ".json", "mediapipe": ".mediapipe.json"}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help="write a run file as a table (CSV, Parquet, JSON) or as MediaPipe-style landmarks",
        description="Write a run (RUN.mcap from `replay run`) as one row a frame: time, the 27 pose "
        "parameters, the 21 3D joints and their 2D reprojection, hidden keypoints, the decision with each "
        "model's posterior and log-evidence, latents and phase, the smoothed estimate where the run has one, "
        "errors where the recording has ground truth (docs/EXPORT.md). `--format mediapipe` writes the "
        "landmarks as MediaPipe's hand landmarker gives them (x, y normalised to the image, z relative "
        "depth), for code written against MediaPipe.",
    )
    p.add_argument("run", type=Path, metavar="RUN.mcap", help="run file to export")
    p.add_argument("--format", required=True, choices=FORMAT_CHOICES, help="what to write")
    p.add_argument("-o", "--out", type=Path,
                   help="output file (default: the run's name with .csv, .parquet, .json or .mediapipe.json)")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = args.out or args.run.with_suffix(DEFAULT_SUFFIXES[args.format])
    check_output(out, overwrite=args.force, what=f"{args.format} export", inputs=[args.run])
    check_regular(args.run, "run file")  # a missing input: one line at once, before the imports below
    # The readers load numpy and mcap: imported here, so that --help and argument errors answer at once.
    from handreplay.formats.run_file import read_run
    from handreplay.formats.run_table import write_export

    run_ = read_run(args.run)
    write_export(run_, out, args.format, overwrite=args.force, inputs=(args.run,))
    print(f"wrote {out} ({len(run_.frames)} frames, {args.format})")
    return 0
