"""``replay lineage FILE``: what produced a run, a priors file or a recording, step by step.

The chain and its checks: ``replay/trace.py``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from handreplay.common.inputs import check_regular


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "lineage",
        help="print what produced a run, priors file or recording: run -> priors -> recordings -> dataset",
        description=(
            "Print the chain that produced FILE (a run .mcap, a priors .npz or a recording .mcap): the run's "
            "input recording and priors, the priors' training recordings, the dataset versions that hold "
            "them, and the code version at each step. Files still on disk are re-hashed and reported ok, "
            "changed or missing."
        ),
    )
    p.add_argument("file", type=Path, metavar="FILE", help="run .mcap, priors .npz or recording .mcap")
    p.add_argument("--json", action="store_true", help="print the chain as one JSON object")
    p.add_argument("--no-verify", action="store_true", help="do not re-hash the files the chain names")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_regular(args.file, "run, priors or recording file")  # a missing input: one line at once
    # The library loads numpy, mcap and more: imported here, so that --help and argument errors answer at once.
    from handreplay.replay.trace import format_chain, lineage_of

    chain = lineage_of(args.file, verify=not args.no_verify)
    if args.json:
        print(json.dumps(chain, indent=2, ensure_ascii=False))
    else:
        for line in format_chain(chain):
            print(line)
    return 0
