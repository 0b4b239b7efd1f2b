"""``replay``: train action priors and run trackers over recordings."""

from __future__ import annotations

from collections.abc import Sequence

from handreplay.common.cli import cli_main

_COMMANDS = ("run", "train", "train_shape", "calibrate", "view", "diff", "lineage", "recover", "eval", "sweep", "export", "live")


def main(argv: Sequence[str] | None = None) -> int:
    return cli_main(
        "replay",
        "Train action priors and replay hand trackers over MCAP recordings.",
        "handreplay.replay.commands",
        _COMMANDS,
        argv,
    )


if __name__ == "__main__":
    raise SystemExit(main())
