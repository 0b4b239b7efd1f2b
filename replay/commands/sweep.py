"""``replay sweep``: trackers x occlusion specs x seeds over recordings, resumable and parallel, then evaluated."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from handreplay.common.atomic import make_folder
from handreplay.common.errors import InputError
from handreplay.tracking.catalogue import DEFAULT_PARTICLES, MAIN_TRACKERS, SHAPE_SOURCES, TRACKERS


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="run trackers x occlusion specs x seeds over recordings (parallel, resumable) and evaluate",
        description="Run every combination of --trackers, --occlude and --seeds over the recordings, each exactly as "
        "`replay run --no-rrd --no-particles` would, into "
        "OUT/runs/RECORDING-TRACKER-sSEED[-OCCLUSION][-CORRUPTION]-HASH8.mcap (HASH8: the run id's first 8 digits; "
        "a run whose file exists with the same run id and code version is reused, so an interrupted sweep resumes), "
        "then evaluate them all "
        "like `replay eval` and write OUT/summary.md, summary.csv, runs.csv and PNG plots.",
        epilog="The experiments of docs/RESULTS.md: `python experiments/report.py experiments/results.toml` in a checkout.",
    )
    p.add_argument("recordings", nargs="*", type=Path, metavar="RECORDING",
                   help="recordings (.mcap) or folders of them (default: the bundled demo recording)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder (runs/ and the tables)")
    p.add_argument("--trackers", default=",".join(MAIN_TRACKERS), metavar="T,T",
                   help=f"default: {','.join(MAIN_TRACKERS)}; also {', '.join(t for t in TRACKERS if t not in MAIN_TRACKERS)}")
    p.add_argument("--occlude", action="append", metavar="SPEC",
                   help="occlusion spec (repeatable; default: none, drop=0.2, drop=0.4, drop=0.6)")
    p.add_argument("--corrupt", action="append", metavar="SPEC",
                   help="detector error model (repeatable, each a row of the tables; replay run --corrupt, "
                        "docs/DETECTORS.md; default: none, the keypoints as recorded)")
    p.add_argument("--confidence-calibration", type=Path, metavar="FILE",
                   help="every run's confidences mapped by this calibration (replay calibrate; as replay run "
                        "--confidence-calibration)")
    p.add_argument("--seeds", default="0", metavar="S,S", help="seeds (default: 0)")
    p.add_argument("--priors", type=Path, help="action priors for pf and lm (default: the bundled priors.npz)")
    p.add_argument("--particles", type=int, default=DEFAULT_PARTICLES, metavar="N",
                   help=f"particles of pf and pf-free (default: {DEFAULT_PARTICLES})")
    p.add_argument("--frames", metavar="A:B", help="replay frames A..B-1 of every recording")
    p.add_argument("--shape", action="append", choices=SHAPE_SOURCES, metavar="SOURCE",
                   help="hand shape: recording, default or estimate (repeatable: each is a row of the tables; "
                        "default: as replay run decides per recording)")
    p.add_argument("--no-recovery", action="store_true", help="do not detect and re-initialise lost tracks")
    p.add_argument("--smooth", action="append", metavar="interval|lag=N",
                   help="also run pf and lm with this smoothing (repeatable; replay run --smooth): their smoothed "
                        "estimates are rows TRACKER+rts / TRACKER+lagN beside the filtered ones")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="worker processes (default: 1)")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="run on this Dask distributed scheduler instead of local processes (extra 'cluster'; "
                        "see docs/API.md)")
    p.add_argument("--sequence", metavar="NAME", help="recording for the error-over-time plot (default: the first)")
    p.add_argument("--rrd", action="store_true", help="also keep each run's Rerun log, beside its run file with "
                   ".rrd for .mcap (open one with `rerun FILE.rrd`): logged as each run runs, or rendered from the "
                   "run file for a reused one (then without particle clouds, which sweeps' run files do not keep)")
    p.add_argument("--no-timings", action="store_true", help="record compute times as 0 (identical bytes on reruns)")
    p.add_argument("--force", action="store_true", help="rerun even the runs that exist already")
    p.set_defaults(func=run)


def _ints(text: str, what: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"{what} {text!r} is not a comma-separated list of integers") from None


def run(args: argparse.Namespace) -> int:
    # The library loads numpy, numba, mcap and more: imported here, so that --help and argument errors answer at once.
    from handreplay.replay.evaluate import COLUMN_LABELS, aggregate, markdown_table, table_columns, write_outputs
    from handreplay.replay.pipeline import BUNDLED_DEMO, BUNDLED_PRIORS, expand_mcaps
    from handreplay.replay.smoothing_sink import parse_smooth
    from handreplay.replay.sweep import check_scheduler, grid, sweep_with_bar
    from handreplay.tracking.registry import describe

    if args.jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {args.jobs}")
    if not args.recordings and BUNDLED_DEMO is None:
        raise InputError("give recordings (.mcap): this install has no bundled demo recording")
    if args.scheduler is not None:
        check_scheduler(args.scheduler)  # a malformed address is one line before anything else
    recordings = expand_mcaps(args.recordings or [BUNDLED_DEMO])
    trackers = [t.strip() for t in args.trackers.split(",") if t.strip()]
    occlusions = args.occlude or ["none", "drop=0.2", "drop=0.4", "drop=0.6"]
    priors = args.priors or BUNDLED_PRIORS
    if args.priors is not None and not args.priors.is_file():
        raise InputError("no such priors file", args.priors)
    seeds = _ints(args.seeds, "--seeds")
    if args.confidence_calibration is not None:  # a bad file is one line before any run
        from handreplay.formats.calibration_file import load_calibration

        load_calibration(args.confidence_calibration)
    corruptions = args.corrupt or ["none"]
    jobs = [job for shape in (args.shape or [None])
            for job in grid(recordings, trackers, occlusions, seeds, priors=priors, corruptions=corruptions,
                            particles=args.particles, frames=args.frames, shape=shape, recovery=not args.no_recovery,
                            confidence_calibration=args.confidence_calibration)]
    smoothable = [t for t in trackers if describe(t).can_smooth]
    for smooth in args.smooth or []:
        parse_smooth(smooth)  # a bad spec is one line before any run
        jobs += [job for shape in (args.shape or [None])
                 for job in grid(recordings, smoothable, occlusions, seeds, priors=priors, corruptions=corruptions,
                                 particles=args.particles, frames=args.frames, shape=shape,
                                 recovery=not args.no_recovery, smooth=smooth,
                                 confidence_calibration=args.confidence_calibration)]
    make_folder(args.out)
    results = sweep_with_bar(jobs, args.out / "runs", workers=args.jobs, scheduler=args.scheduler,
                             timings=not args.no_timings, force=args.force, rrd=args.rrd)
    rows = [r.metrics for r in results if r.metrics is not None]
    rows += [r.smoothed for r in results if r.smoothed is not None]  # smoothed runs: their second row
    for note in dict.fromkeys(n for r in results for n in r.notes):
        print(f"replay sweep: {note}", file=sys.stderr)
    for r in results:
        if r.metrics is None:
            spec = r.job.spec
            print(f"replay sweep: run failed: {spec.tracker} on {Path(spec.recording or '').name} ({spec.occlusion}, seed "
                  f"{spec.seed}): {r.error}", file=sys.stderr)
    if not rows:
        raise InputError("every run failed")
    records = aggregate(rows)
    print(markdown_table(records, table_columns(records), COLUMN_LABELS))
    notes: list[str] = []
    write_outputs(rows, args.out, sequence=args.sequence, notes=notes)
    for note in notes:
        print(f"replay sweep: note: {note}", file=sys.stderr)
    ran = sum(r.ran for r in results)
    print(f"{len(results)} runs ({ran} run now, {len(results) - ran} reused); wrote {args.out}/summary.md, "
          "summary.csv, runs.csv and plots", file=sys.stderr)
    return 0
