"""``replay train``: learn one PPCA motion model per action from recordings (thesis ch. 4)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from handreplay.common.cli import SHOWN, add_model_file_arguments, show_info
from handreplay.common.progress import progress
from handreplay.replay.defaults import DEFAULT_COMPONENTS, MAX_FRAMES


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train action priors (one PPCA motion model per action) from recordings",
        description=(
            "Align every execution of each action at its key postures (start, middle, end), "
            "resample it to --frames frames of the 20 finger angles and fit PPCA by EM. "
            "Executions come from each recording's execution list (or, without one, from runs "
            "of action labels, key postures then found by DTW). Output: a .npz priors file; "
            "identical inputs give identical bytes. `replay train --info PRIORS` summarises one."
        ),
    )
    p.add_argument("recordings", nargs="*", type=Path, metavar="RECORDING",
                   help="training .mcap files or directories of them (with ground-truth poses)")
    p.add_argument("--out", type=Path, metavar="PRIORS", help="priors file to write (.npz)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--components", type=int, metavar="Q",
                       help=f"latent dimensions per action (default {DEFAULT_COMPONENTS})")
    group.add_argument("--variance", type=float, metavar="F",
                       help="instead: smallest latent dimension explaining fraction F of each action's variance")
    p.add_argument("--frames", type=int, default=12,
                   help=f"aligned frames per execution, 2..{MAX_FRAMES} (default 12)")
    p.add_argument("--seed", type=int, default=0, help="seed of the EM initialisation, >= 0 (default 0)")
    p.add_argument("--em", choices=("px-em", "em"), default="px-em",
                   help="px-em (default): parameter-expanded EM, reaches the ML solution in tens of "
                        "iterations; em: the thesis's plain EM (may need tens of thousands)")
    p.add_argument("--max-iter", type=int, default=1000, help="most EM iterations per action (default 1000)")
    add_model_file_arguments(p, "priors file", "PRIORS")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # The library loads numpy, mcap and more: imported once the arguments are checked, so that --help, argument
    # errors and a missing input answer at once.
    if show_info(args, "priors file", "PRIORS", _summary):
        return 0
    from handreplay.formats.priors_file import summary_lines, unconverged_actions
    from handreplay.replay.pipeline import TrainSpec, train

    spec = TrainSpec(tuple(args.recordings), args.out, n_components=args.components, variance=args.variance,
                     n_frames=args.frames, seed=args.seed, max_iter=args.max_iter, algorithm=args.em,
                     code_version=args.code_version, force=args.force)
    with progress(None, "reading", "file") as bar:
        trained = train(spec, progress=bar.update)
    for note in trained.notes:
        print(f"replay train: {note}", file=sys.stderr)
    for line in summary_lines(trained.priors, max_training=SHOWN):
        print(line)
    unconverged = unconverged_actions(trained.priors)
    if unconverged:
        print(f"replay train: warning: EM did not converge within --max-iter {args.max_iter} for "
              f"{', '.join(unconverged)} (raise --max-iter)", file=sys.stderr)
    print(f"wrote {args.out}")
    return 0


def _summary(path: Path, max_training: int | None) -> list[str]:
    from handreplay.formats.priors_file import load_priors, summary_lines

    return summary_lines(load_priors(path), max_training=max_training)
