"""``recorder``: make, import and inspect hand recordings (MCAP)."""

from __future__ import annotations

import importlib
from collections.abc import Sequence

from handreplay.recorder.cli_util import build_parser, run_cli

# Each module has add_parser(subparsers); the order is the order of `recorder --help`.
_COMMANDS = ("info", "synth", "importers", "video", "dataset")


def main(argv: Sequence[str] | None = None) -> int:
    modules = [importlib.import_module(f"handreplay.recorder.commands.{name}") for name in _COMMANDS]
    parser = build_parser(
        "recorder",
        "Make, import and inspect hand recordings in MCAP (topics: schemas/TOPICS.md).",
        modules,
    )
    return run_cli(parser, argv)


if __name__ == "__main__":
    raise SystemExit(main())
