"""``replay experiments FILE.toml``: the occlusion experiments of docs/RESULTS.md, from the data to the report.

The work is ``replay.experiments.run_experiments``: it imports the real data into a cache,
trains the priors, sweeps and writes ``docs/RESULTS.md`` with its CSV tables and figures.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from handreplay.replay.experiments import DEFAULT_CACHE, DEFAULT_DATA, ExperimentsSpec, run_experiments


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "experiments",
        help="reproduce docs/RESULTS.md: prepare data, train priors, sweep, evaluate, write the report",
        description="Run the experiments of FILE (experiments/results.toml): import the real data sets into "
        "--cache if absent, train their priors, run every tracker x occlusion x seed (reusing finished runs) "
        "and write RESULTS.md, CSV tables and PNG figures into --docs.",
    )
    p.add_argument("file", type=Path, help="experiment definition (.toml)")
    p.add_argument("--quick", action="store_true",
                   help="smoke test: the file's [quick] sizes (few frames, one seed); writes into CACHE/quick-docs "
                        "unless --docs is given")
    p.add_argument("--data", type=Path, help=f"real data folder (default: $HANDREPLAY_DATA or {DEFAULT_DATA})")
    p.add_argument("--cache", type=Path, help=f"imports, priors and runs (default: {DEFAULT_CACHE})")
    p.add_argument("--docs", type=Path, help="report folder (default: docs/ of the checkout; installed from a wheel: CACHE/docs)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                   help="worker processes (default: the CPU count)")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="run the sweep on this Dask distributed scheduler instead (extra 'cluster'; see docs/API.md)")
    p.add_argument("--force", action="store_true", help="rerun every run (imports and priors are still reused)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    spec = ExperimentsSpec(args.file, quick=args.quick, data=args.data, cache=args.cache, docs=args.docs,
                           jobs=args.jobs, scheduler=args.scheduler, force=args.force)
    result = run_experiments(spec, log=_log)
    _log(f"{result.runs} runs ({result.ran} run now, {result.runs - result.ran} reused) in "
         f"{result.sweep_seconds:.0f} s; wrote {result.report}")
    return 0


def _log(text: str) -> None:
    print(f"replay experiments: {text}", file=sys.stderr)
