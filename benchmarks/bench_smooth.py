"""Cost of smoothing a run (``replay run --smooth``): time against the same run without it, and memory.

Run from the repository root: ``python benchmarks/bench_smooth.py [--tracker lm] [--repeats 3]``.

- time: ``replay run`` (run file, no .rrd) over recordings/demo.mcap without smoothing, with
  ``--smooth`` (fixed interval) and with ``--smooth lag=N``, round robin so that load changes
  hit each alike; median wall time and the ratio to the unsmoothed run (issue 16 target: the
  backward pass adds at most 20 %), with the backward pass's own time from the run summary;
- memory: peak RSS of ``--smooth`` runs over the demo tiled to ``--long`` frames and to a fifth of
  that, each in a fresh process: flat means the backward pass streams from disk (a pf
  fixed-interval pass over 10,000 frames must not hold every particle).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_replay import DEMO, memory_test  # noqa: E402

from handreplay.replay.pipeline import RunSpec, run  # noqa: E402

TARGET_RATIO = 1.2


def timed_run(tracker: str, particles: int, out: Path, smooth: str | None) -> tuple[float, float]:
    """(wall seconds, backward-pass seconds) of one run into ``out``."""
    spec = RunSpec(DEMO, tracker, particles=particles, out=out, rerun="none", smooth=smooth, force=True)
    t0 = time.perf_counter()
    summary = run(spec)
    return time.perf_counter() - t0, float(summary.smoothing_seconds or 0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracker", default="lm")
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--lag", type=int, default=15)
    parser.add_argument("--long", type=int, default=10_000, help="frames of the memory test (0: skip it)")
    args = parser.parse_args()
    variants = (None, "interval", f"lag={args.lag}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp_dir = Path(tmp)
        times: dict[str | None, list[tuple[float, float]]] = {v: [] for v in variants}
        for _ in range(args.repeats):
            for v in variants:
                times[v].append(timed_run(args.tracker, args.particles, tmp_dir / "bench.run.mcap", v))
        base = statistics.median(t for t, _ in times[None])
        print(f"{args.tracker} ({args.particles} particles for pf) on {DEMO.name}; load average "
              f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores:")
        for v in variants:
            wall = statistics.median(t for t, _ in times[v])
            back = statistics.median(b for _, b in times[v])
            print(f"  {str(v or 'no smoothing'):14s} {wall:7.2f} s  ratio {wall / base:5.3f}"
                  + (f" (target <= {TARGET_RATIO}); backward pass {back:.2f} s = {100 * back / base:.1f} % of the run"
                     if v else ""))
        if args.long:
            memory_test(args.tracker, args.particles, tmp_dir, args.long, smooth="interval")


if __name__ == "__main__":
    main()
