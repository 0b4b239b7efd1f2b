"""Hash throughput of the dataset hasher (``recorder.dataset``) against ``sha256sum`` on the same files.

Run from the repository root: ``python benchmarks/bench_hash.py [FOLDER ...] [--jobs N] [--repeat R]``
(default folder: ``recordings``). For each folder: the ``*.mcap`` files below it, their
total size, and MB/s of ``sha256sum`` over all of them (one process), of our hasher in one
thread, and of ``Dataset.scan`` with N threads (cache off; the scan also reads each file's
summary and metadata). Files are read once before timing, so every figure is from the page
cache: this compares hashing, not the disk. A folder of imported DexYCB recordings:
``recorder import joints ../shared/data/dexycb-grasps --out /tmp/dexycb_rec --limit 200``.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from handreplay.common.hashing import sha256_file
from handreplay.recorder.dataset import Dataset, default_jobs


def _best(seconds: list[float]) -> float:
    return min(seconds)


def bench(folder: Path, jobs: int, repeat: int) -> None:
    files = sorted(p for p in folder.rglob("*.mcap") if not any(part.startswith(".") for part in p.parts))
    if not files:
        print(f"{folder}: no .mcap files")
        return
    size = sum(p.stat().st_size for p in files)
    for p in files:  # warm the page cache
        p.read_bytes()
    mb = size / 1e6
    print(f"{folder}: {len(files)} files, {mb:.1f} MB")
    timings: dict[str, float] = {}
    if shutil.which("sha256sum"):
        runs = []
        for _ in range(repeat):
            start = time.perf_counter()
            subprocess.run(["sha256sum", *map(str, files)], check=True, stdout=subprocess.DEVNULL)
            runs.append(time.perf_counter() - start)
        timings["sha256sum (1 process)"] = _best(runs)
    runs = []
    for _ in range(repeat):
        start = time.perf_counter()
        for p in files:
            sha256_file(p)
        runs.append(time.perf_counter() - start)
    timings["common.hashing.sha256_file (1 thread)"] = _best(runs)
    runs = []
    for _ in range(repeat):
        start = time.perf_counter()
        Dataset(folder).scan(jobs=jobs, use_cache=False)
        runs.append(time.perf_counter() - start)
    timings[f"Dataset.scan, {jobs} threads (hash + summary)"] = _best(runs)
    reference = timings.get("sha256sum (1 process)")
    for name, seconds in timings.items():
        ratio = f"  {reference / seconds:.2f}x sha256sum" if reference else ""
        print(f"  {name:<45} {mb / seconds:8.0f} MB/s  ({seconds * 1000:.0f} ms){ratio}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="*", type=Path, default=[Path("recordings")])
    parser.add_argument("--jobs", type=int, default=default_jobs())
    parser.add_argument("--repeat", type=int, default=3, help="best of R runs (default 3)")
    args = parser.parse_args()
    for folder in args.folders:
        bench(folder, args.jobs, args.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
