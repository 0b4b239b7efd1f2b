"""``replay diff A.run.mcap B.run.mcap``: where two runs of one recording part, frame by frame."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from handreplay.common.atomic import check_output
from handreplay.common.errors import InputError
from handreplay.common.inputs import check_regular
from handreplay.replay.defaults import DEFAULT_TOLERANCE_MM, FAIL_ON

EXIT_ABOVE = 1
"""Exit code when ``--fail-above`` is exceeded (2 stays the user-error code)."""


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "diff",
        help="compare two runs of one recording frame by frame (estimates, errors, decisions)",
        description="Compare two run files of the same recording on the frames both hold: the distance between "
        "their estimates (mean joint distance, mm), each one's wrist-aligned 3D error against the ground truth "
        "and their difference, their decisions, the first frame where they diverge beyond --tolerance, and which "
        "lineage entries (tracker, seed, occlusion, settings, priors, code) differ. Optionally a PNG and a Rerun "
        "view of both runs on one timeline.",
        epilog="Exit codes: 0, or 1 when --fail-above is exceeded (a regression check), 2 for bad input.",
    )
    p.add_argument("a", type=Path, metavar="A.run.mcap", help="the reference run")
    p.add_argument("b", type=Path, metavar="B.run.mcap", help="the run compared with it")
    p.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE_MM, metavar="MM",
                   help=f"estimates further apart than this have diverged (default: {DEFAULT_TOLERANCE_MM:g} mm)")
    p.add_argument("--png", type=Path, metavar="FILE.png", help="plot errors, distance and decisions over the frames")
    p.add_argument("--rrd", type=Path, metavar="FILE.rrd", help="both runs on one Rerun timeline (rerun FILE.rrd)")
    p.add_argument("--recordings", type=Path, metavar="DIR",
                   help="look for the recording here by file name (before the lineage's path)")
    p.add_argument("--json", action="store_true", help="print the comparison and the per-frame series as JSON")
    p.add_argument("--fail-above", type=float, metavar="MM",
                   help="exit 1 when the compared figure (--fail-on) exceeds MM")
    p.add_argument("--fail-on", choices=FAIL_ON, default="difference",
                   help="difference: the mean distance between the estimates; error: B's mean wrist-aligned error "
                   "minus A's (needs ground truth) (default: difference)")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for out, suffix in ((args.png, ".png"), (args.rrd, ".rrd")):
        if out is not None:
            check_output(out, overwrite=args.force, what=f"{suffix} file", inputs=[args.a, args.b])
            if out.suffix != suffix:
                raise InputError(f"the output must end in {suffix}", out)
    for path in (args.a, args.b):  # a missing input: one line at once
        check_regular(path, "run file")
    # The library loads numpy, mcap and more: imported here, so that --help and argument errors answer at once.
    from handreplay.replay.diff import diff_runs, format_diff

    diff = diff_runs(args.a, args.b, tolerance_mm=args.tolerance, recordings_dir=args.recordings)
    if args.fail_above is not None and args.fail_on == "error" and not diff.has_truth:
        raise InputError("--fail-on error needs the recording's ground truth (none found; give --recordings DIR)",
                         args.a)
    if args.json:
        print(json.dumps({**diff.summary(), "per_frame": diff.per_frame()}, allow_nan=False))
    else:
        print(format_diff(diff))
    if args.png is not None:
        from handreplay.replay import plots  # matplotlib only when plotting

        plots.run_diff(diff, args.png)
        print(f"wrote {args.png}", file=sys.stderr)
    if args.rrd is not None:
        from handreplay.replay.rerun_run import write_diff_rrd  # Rerun only when asked for

        write_diff_rrd(diff, args.rrd, overwrite=args.force, inputs=[args.a, args.b])
        print(f"wrote {args.rrd}; open it with: rerun {args.rrd}", file=sys.stderr)
    if args.fail_above is not None:
        value = diff.regression(args.fail_on)
        assert value is not None
        what = "mean distance between the estimates" if args.fail_on == "difference" else "B's mean error minus A's"
        if value > args.fail_above:
            print(f"replay diff: {what} {value:.3f} mm exceeds --fail-above {args.fail_above:g} mm", file=sys.stderr)
            return EXIT_ABOVE
        print(f"replay diff: {what} {value:.3f} mm is within --fail-above {args.fail_above:g} mm", file=sys.stderr)
    return 0
