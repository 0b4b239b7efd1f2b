"""Sweep throughput: runs per second with 1 and 2 workers, the cost of reusing finished runs, evaluation alone.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_sweep.py [--frames 120] [--repeats 3]

Prints medians over --repeats fresh sweeps of a small grid (lm-free and pf-free on the demo,
four occlusion specs, two seeds) and the ratios.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from handreplay.replay.evaluate import evaluate_file
from handreplay.replay.sweep import Job, grid, sweep

ROOT = Path(__file__).resolve().parents[1]


def _timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _once(jobs: list[Job]) -> dict[str, float]:
    """Seconds of: a fresh sweep on 1 worker, the same sweep again (all reused), evaluation alone, 2 workers."""
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        runs = Path(tmp) / "runs"
        out["1 worker"] = _timed(lambda: sweep(jobs, runs, workers=1))
        out["reuse"] = _timed(lambda: sweep(jobs, runs, workers=1))
        paths = sorted(runs.glob("*.mcap"))
        out["evaluate"] = _timed(lambda: [evaluate_file(p) for p in paths])
    with tempfile.TemporaryDirectory() as tmp:
        out["2 workers"] = _timed(lambda: sweep(jobs, Path(tmp) / "runs", workers=2))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    jobs = grid([ROOT / "recordings" / "demo.mcap"], ["lm-free", "pf-free"],
                ["none", "drop=0.4", "drop=0.4,burst=10", "fingers=0.6:15"], [0, 1], particles=300,
                frames=f"0:{args.frames}")
    samples = [_once(jobs) for _ in range(args.repeats)]
    times = {k: [s[k] for s in samples] for k in samples[0]}
    median = {k: statistics.median(v) for k, v in times.items()}
    print(f"grid: {len(jobs)} runs of {args.frames} frames (lm-free, pf-free x 4 specs x 2 seeds)")
    for name, seconds in median.items():
        print(f"  {name:10s} {seconds:7.2f} s  ({len(jobs) / seconds:6.1f} runs/s)")
    print(f"  speed-up of 2 workers: {median['1 worker'] / median['2 workers']:.2f}x; "
          f"reuse costs {100 * median['reuse'] / median['1 worker']:.0f} % of running")


if __name__ == "__main__":
    main()
