"""``replay``: train action priors and run trackers over recordings."""

from __future__ import annotations

import importlib
from collections.abc import Sequence

from handreplay.recorder.cli_util import build_parser, run_cli

_COMMANDS = ("run", "train", "train_shape", "view", "diff", "lineage", "recover", "eval", "sweep", "experiments")


def main(argv: Sequence[str] | None = None) -> int:
    modules = [importlib.import_module(f"handreplay.replay.commands.{name}") for name in _COMMANDS]
    parser = build_parser(
        "replay",
        "Train action priors and replay hand trackers over MCAP recordings.",
        modules,
    )
    return run_cli(parser, argv)


if __name__ == "__main__":
    raise SystemExit(main())
