"""``replay train-shape``: learn the hand-shape model (log hand length + PCA of proportions) from recordings."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from handreplay.common.atomic import check_output
from handreplay.common.cli import SHOWN, add_model_file_arguments, show_info
from handreplay.common.errors import InputError
from handreplay.common.progress import progress
from handreplay.common.provenance import code_version

DEFAULT_COMPONENTS = 12


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train-shape",
        help="train the hand-shape model that --shape estimate fits to the keypoints",
        description="Learn a low-dimensional model of hand shapes from the measured /hand/shape of recordings "
        "(DexYCB imports calibrate one per sequence; synthetic subjects carry their own): the log hand length "
        "with its prior, and a PCA of the size-normalised bone lengths, palm geometry and finger rest "
        "rotations, every subject weighing the same (tracking/shape_model.py). Recordings whose shape is the "
        "default placeholder (OpenPose, video) are skipped. `replay train-shape --info FILE` summarises one.",
    )
    p.add_argument("recordings", nargs="*", type=Path, metavar="RECORDING",
                   help="training .mcap files or directories of them")
    p.add_argument("--out", type=Path, metavar="FILE", help="shape-model file to write (.npz)")
    p.add_argument("--components", type=int, default=DEFAULT_COMPONENTS, metavar="K",
                   help=f"proportions (PCA components) besides the hand length (default {DEFAULT_COMPONENTS})")
    p.add_argument("--size-from", metavar="SOURCE,SOURCE",
                   help="only the recordings of these sources (e.g. dexycb) make the hand-length prior: a "
                        "generator's subjects have the sizes it was told to draw, not people's (default: all)")
    p.add_argument("--residual", action="store_true",
                   help="complete the proportions with every other direction of shape, at the variance a held-out "
                        "subject shows off the learnt ones (leave one subject out): several cameras can then fit "
                        "a hand the training subjects do not span (docs/SHAPE.md; needs 3 subjects or more)")
    add_model_file_arguments(p, "shape-model file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # The library loads numpy, mcap and more: imported once the arguments are checked, so that --help, argument
    # errors and a missing input answer at once.
    if show_info(args, "shape-model file", "FILE", _summary):
        return 0
    if not args.recordings:
        raise InputError("no training recordings given")
    if args.components < 1:
        raise InputError(f"--components must be at least 1, got {args.components}")
    from handreplay.formats.shape_file import save_shape_model, summary_lines
    from handreplay.replay.pipeline import expand_mcaps
    from handreplay.replay.training import read_shape_sources, train_shape_model

    paths = expand_mcaps(args.recordings)
    check_output(args.out, overwrite=args.force, what="shape-model file", inputs=paths)
    notes: list[str] = []
    with progress(len(paths), "reading", "file") as bar:
        sources = read_shape_sources(paths, notes, progress=bar.update)
    for note in notes:
        print(f"replay train-shape: {note}", file=sys.stderr)
    size_from = [x.strip() for x in args.size_from.split(",") if x.strip()] if args.size_from else None
    file = train_shape_model(sources, n_components=args.components, code_version=code_version(args.code_version),
                             size_from=size_from, residual=args.residual)
    save_shape_model(args.out, file, overwrite=args.force)
    for line in summary_lines(file, max_training=SHOWN):
        print(line)
    print(f"wrote {args.out}")
    return 0


def _summary(path: Path, max_training: int | None) -> list[str]:
    from handreplay.formats.shape_file import load_shape_model, summary_lines

    return summary_lines(load_shape_model(path), max_training=max_training)
