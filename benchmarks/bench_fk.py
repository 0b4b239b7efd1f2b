"""Benchmark: forward kinematics + projection of a batch of poses, and the Jacobians.

Prints median and 90th-percentile wall time per call over many repeats, and the ratio
of the FK + projection median to the 1 ms target for 1000 poses.

    PYTHONPATH=. python benchmarks/bench_fk.py [--poses 1000] [--repeats 300] [--no-heap-tuning]
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import numpy as np

from handreplay.tracking.camera import default_camera
from handreplay.tracking.hand_model import (
    POSE_LOWER,
    POSE_UPPER,
    default_shape,
    forward_kinematics_jacobian,
    keep_heap_memory,
    project_keypoints,
    projected_jacobian,
)

TARGET_MS = 1.0


def _random_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    poses = np.empty((n, 27))
    poses[:, 0:2] = rng.uniform(-0.1, 0.1, (n, 2))
    poses[:, 2] = rng.uniform(0.4, 0.8, n)
    poses[:, 3:7] = rng.normal(size=(n, 4))
    poses[:, 7:] = rng.uniform(POSE_LOWER[7:], POSE_UPPER[7:], (n, 20))
    return poses


def _time(fn: Callable[[], object], repeats: int) -> np.ndarray:
    fn()  # warm-up
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return times * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument(
        "--no-heap-tuning",
        action="store_true",
        help="leave glibc's malloc defaults (see hand_model.keep_heap_memory)",
    )
    args = parser.parse_args(argv)
    tuned = False if args.no_heap_tuning else keep_heap_memory()
    rng = np.random.default_rng(0)
    poses = _random_poses(args.poses, rng)
    shape = default_shape()
    camera = default_camera()
    rows = [
        ("fk+projection", lambda: project_keypoints(poses, camera, shape)),
        ("fk jacobian (27)", lambda: forward_kinematics_jacobian(poses, shape)),
        ("projected jacobian", lambda: projected_jacobian(poses, camera, shape)),
    ]
    print(f"{args.poses} poses, {args.repeats} repeats, heap tuning {'on' if tuned else 'off'}")
    for name, fn in rows:
        t = _time(fn, args.repeats)
        med, p90 = np.median(t), np.percentile(t, 90)
        line = f"{name:20s} median {med:7.3f} ms  p90 {p90:7.3f} ms"
        if name == "fk+projection":
            line += f"  ratio to {TARGET_MS:g} ms target: {med / TARGET_MS:.2f}"
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
