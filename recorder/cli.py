"""``recorder``: make, import and inspect hand recordings (MCAP)."""

from __future__ import annotations

from collections.abc import Sequence

from handreplay.common.cli import cli_main

# Each module has add_parser(subparsers); the order is the order of `recorder --help`.
_COMMANDS = ("info", "synth", "importers", "video", "dataset", "live")


def main(argv: Sequence[str] | None = None) -> int:
    return cli_main(
        "recorder",
        "Make, import and inspect hand recordings in MCAP (topics: schemas/TOPICS.md).",
        "handreplay.recorder.commands",
        _COMMANDS,
        argv,
    )


if __name__ == "__main__":
    raise SystemExit(main())
