"""``replay calibrate``: learn how a detector's confidence relates to its error, from recordings with ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from handreplay.common.atomic import check_output
from handreplay.common.cli import SHOWN, add_model_file_arguments, show_info
from handreplay.common.errors import InputError
from handreplay.common.progress import progress
from handreplay.common.provenance import code_version


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="learn a confidence calibration (confidence -> inlier probability) for --confidence-calibration",
        description="Learn, from recordings with ground-truth joints, the probability that a keypoint the detector "
        "reported with a given confidence is an inlier (within a threshold taken from the errors' own core: the "
        "99 % radius of a Gaussian whose median error is the errors' median), as a non-decreasing function of the "
        "confidence (isotonic regression, every subject weighing the same; tracking/confidence_calibration.py). "
        "The keypoints are each recording's camera 0's, corrupted by --corrupt exactly as `replay run --corrupt "
        "SPEC --seed S` draws them, against the ground-truth joints projected through the recording's camera. "
        "Give the file to `replay run --confidence-calibration FILE`. Calibrate on training subjects only. "
        "`replay calibrate --info FILE` summarises one.",
        epilog="e.g. replay calibrate dexycb-train --corrupt outliers=0.05:30-80:0.3-1,confidence=redraw:0.6-1 "
        "--out calibration.npz (docs/DETECTORS.md)",
    )
    p.add_argument("recordings", nargs="*", type=Path, metavar="RECORDING",
                   help="training .mcap files with ground-truth joints, or directories of them")
    p.add_argument("--out", type=Path, metavar="FILE", help="confidence-calibration file to write (.npz)")
    p.add_argument("--corrupt", default="none", metavar="SPEC",
                   help="the detector error model the keypoints are drawn under, as replay run --corrupt "
                        "(docs/DETECTORS.md; default: none, the recordings' own keypoints)")
    p.add_argument("--seed", type=int, default=0, help="seed the corruption is drawn from (default: 0)")
    p.add_argument("--threshold-px", type=float, metavar="PX",
                   help="an inlier's error is below PX pixels (default: derived from the errors' median)")
    add_model_file_arguments(p, "confidence-calibration file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # The library loads numpy and mcap: imported once the arguments are checked, so that --help, argument errors and
    # a missing input answer at once.
    if show_info(args, "confidence-calibration file", "FILE", _summary):
        return 0
    if not args.recordings:
        raise InputError("no training recordings given")
    if args.threshold_px is not None and not 0 < args.threshold_px < float("inf"):
        raise InputError(f"--threshold-px must be a positive number of pixels, got {args.threshold_px}")
    from handreplay.formats.calibration_file import save_calibration, summary_lines
    from handreplay.replay.calibration import train_confidence_calibration
    from handreplay.replay.pipeline import expand_mcaps
    from handreplay.replay.runner import check_seed
    from handreplay.tracking.corruption import parse_corruption

    try:
        corruption = parse_corruption(args.corrupt)
    except ValueError as error:
        raise InputError(f"--corrupt: {error}") from None
    check_seed(args.seed)
    paths = expand_mcaps(args.recordings)
    check_output(args.out, overwrite=args.force, what="confidence-calibration file", inputs=paths)
    with progress(len(paths), "reading", "file") as bar:
        file = train_confidence_calibration(paths, corruption, args.seed, threshold_px=args.threshold_px,
                                            code_version=code_version(args.code_version), progress=bar.update)
    save_calibration(args.out, file, overwrite=args.force)
    for line in summary_lines(file, max_training=SHOWN):
        print(line)
    print(f"wrote {args.out}")
    return 0


def _summary(path: Path, max_training: int | None) -> list[str]:
    from handreplay.formats.calibration_file import load_calibration, summary_lines

    return summary_lines(load_calibration(path), max_training=max_training)
