"""Speed of ``replay export``: reading a run and writing it in each format (issue 25's target: <= 2 s for
the full demo pf run), and whether two exports of one run are byte-identical.

Run from the repository root: ``python benchmarks/bench_export.py [RUN.mcap] [--repeats 3]``. Without a run
file it first makes the full demo pf run (``replay run --tracker pf --no-timings``, about a minute).
Prints, per format, the median wall time of the whole export (read the run, build the table, write it
atomically) and of the write alone, and the output's size.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from handreplay.formats.run_file import read_run  # noqa: E402
from handreplay.formats.run_table import FORMATS, SUFFIXES, write_export  # noqa: E402
from handreplay.replay.cli import main as replay_main  # noqa: E402

DEMO = Path(__file__).resolve().parent.parent / "recordings" / "demo.mcap"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", nargs="?", type=Path, help="run file (default: make the full demo pf run)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        run_path = args.run
        if run_path is None:
            run_path = tmp / "demo-pf.run.mcap"
            if replay_main(["run", str(DEMO), "--tracker", "pf", "--no-timings", "--no-rrd", "--out", str(run_path)]):
                return 1
        read_run(run_path)  # imports and protobuf classes loaded: the timings below are the work
        print(f"{run_path.name}: {run_path.stat().st_size / 1e6:.1f} MB; load average {os.getloadavg()[0]:.2f}")
        for fmt in FORMATS:
            total, write = [], []
            outputs = []
            for i in range(args.repeats):
                out = tmp / f"{i}{SUFFIXES[fmt]}"
                t0 = time.perf_counter()
                run = read_run(run_path)
                t1 = time.perf_counter()
                write_export(run, out, fmt)
                t2 = time.perf_counter()
                total.append(t2 - t0)
                write.append(t2 - t1)
                outputs.append(out.read_bytes())
            identical = all(o == outputs[0] for o in outputs)
            print(f"  {fmt:<9} {len(run.frames)} frames: {statistics.median(total):.2f} s "
                  f"(write {statistics.median(write):.2f} s), {len(outputs[0]) / 1e6:.1f} MB, "
                  f"byte-identical: {identical}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
