"""``replay recover BROKEN.mcap OUT.mcap``: salvage the complete chunks of a damaged MCAP file.

Works on any MCAP file (recordings, runs, foreign files): every intact chunk, metadata record
and attachment is copied into a fresh, complete file, and a damaged handreplay *recording* is
then rewritten as a valid recording of its complete frames before the damage (``--raw`` keeps
the byte-level salvage). The library: ``formats/salvage.py`` (``recover_file``).

Exit codes, as ``mcap recover``: 0 nothing was lost, 3 lossy (something was damaged or
cut off), 1 failed (nothing could be salvaged; no output is written); 2 for user errors.
After a crash, the partial output of a handreplay writer is the hidden temporary file
``.NAME.PID.HEX.tmp`` beside the output it was writing: recover that.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from handreplay.common.inputs import check_regular


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "recover",
        help="salvage the complete chunks of a truncated or corrupt MCAP file (recording or run)",
        description=(
            "Copy every intact chunk, metadata record and attachment of a damaged MCAP file (cut off by a "
            "crash, or with flipped bytes) into a fresh, valid file, and report what was lost. A damaged "
            "handreplay recording becomes a valid recording of its complete frames before the damage "
            "(--raw: keep every salvaged message instead). Exit 0: nothing lost; 3: lossy; 1: nothing "
            "salvageable. After a crash the partial output is the hidden .NAME.PID.HEX.tmp file beside "
            "the output the writer was making."
        ),
    )
    p.add_argument("broken", type=Path, metavar="BROKEN.mcap", help="damaged input (never modified)")
    p.add_argument("out", type=Path, metavar="OUT.mcap", help="where to write what was salvaged")
    p.add_argument("--raw", action="store_true",
                   help="for a recording: keep the byte-level salvage, do not rebuild a valid recording")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_regular(args.broken, ".mcap file")  # a missing input: one line at once
    # The library loads numpy, mcap and more: imported here, so that --help and argument errors answer at once.
    from handreplay.formats.salvage import EXIT_FAILED, NothingSalvagedError, recover_file

    try:
        report = recover_file(args.broken, args.out, raw=args.raw, overwrite=args.force)
    except NothingSalvagedError as error:
        print(f"replay recover: error: {error}", file=sys.stderr)
        return EXIT_FAILED
    result = report.to_dict()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for line in _report_lines(result):
            print(line)
    return report.exit_code


def _report_lines(report: dict[str, Any]) -> Iterator[str]:
    verdict = "complete" if report["complete"] else "LOSSY"
    yield f"{report['input']} -> {report['output']}: {verdict} (exit {report['exit']})"
    if report["first_damage"] is not None:
        yield (f"  damage from byte {report['first_damage']} of {report['size_bytes']} "
               f"({report['bytes_after_damage']} bytes after it, {report['skipped_bytes']} skipped)")
    for line in report["damage"][:10]:
        yield f"    {line}"
    if len(report["damage"]) > 10:
        yield f"    ... {len(report['damage']) - 10} more"
    chunks = report["chunks"]
    yield (f"  chunks: {chunks['recovered']} recovered, {chunks['corrupt']} corrupt; "
           f"{report['metadata_records']} metadata records, {report['attachments']} attachments")
    if report["orphan_messages"]:
        yield f"  {report['orphan_messages']} messages of intact chunks lost with their channel definitions"
    width = max((len(t) for t in report["messages"]), default=0)
    for topic, counts in report["messages"].items():
        expected = "" if counts["expected"] is None else f" of {counts['expected']}"
        yield f"  {topic:<{width}}  {counts['recovered']}{expected} messages"
    rebuilt = report["recording"]
    if rebuilt is not None:
        if rebuilt["error"] is None:
            yield (f"  recording: {rebuilt['frames']} of {rebuilt['expected_frames']} frames kept (the complete frames "
                   f"before the damage), {rebuilt['dropped_executions']} execution(s) dropped")
        else:
            yield f"  recording could not be rebuilt ({rebuilt['error']}); wrote the raw salvage"
