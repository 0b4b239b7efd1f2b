"""Compiled kernels: each against its numpy reference, compile and cache costs, import memory.

    python benchmarks/bench_kernels.py [--poses 1000] [--repeats 200] [--no-compile]

Speed (one run, so the ratios compare like with like on a shared machine): median time per call of each
kernel (``tracking.kernels`` through ``hand_model`` / ``keypoint_fit``) and of its numpy reference
(``tests/reference``: the speed table needs a checkout's tests/), their ratio, the target where one is
set and the arithmetic floor: the kernel's floating-point operations (counted from its code, below) at 10
GFLOP/s, what numba's compiled FK + projection reaches on this CPU (docs/DESIGN.md, "Compiled kernels").

Compilation (fresh processes with an empty, then a warm ``NUMBA_CACHE_DIR``): the first call
of every kernel, cold (numba compiles) and warm (loaded from the cache); target: a process
that runs one short command pays at most 1 s once the cache is warm. Memory: the resident
set after importing the hand model and after the first kernel call (which imports numba).
The load average is printed with the figures: other work on the machine slows all of them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the numpy references (tests/reference), as pytest finds them

from handreplay.tracking import hand_model as hm  # noqa: E402
from handreplay.tracking import keypoint_fit as kf  # noqa: E402
from handreplay.tracking.camera import default_camera  # noqa: E402
from handreplay.tracking.tracker import Observation  # noqa: E402

GFLOPS = 10.0
# Floating-point operations per pose, counted from tracking/kernels/hand.py (no joint tilts): cos and
# sin of 20 angles (~35 each), the rotation matrix (~45), 21 rotated points and axes (15 each),
# per finger the abduction (12) and three flexions (18 each).
FLOPS_FK = 20 * 35 + 45 + 21 * 15 + 5 * (12 + 3 * 18)
FLOPS_PROJECT = 21 * 5
FLOPS_LIKELIHOOD = 21 * 8
FLOPS_JACOBIAN = FLOPS_FK + 21 * (3 + 3 * 6) * 5 + 5 * 9 * 10  # columns: translation, rotation, angles; projected
FLOPS_INCREMENT = 60
TARGET_FK_PROJECTION_MS = 1.0  # 1000 poses (the first kernel benchmark's target)
TARGET_WARM_S = 1.0


def _load() -> str:
    return "load average {:.2f} {:.2f} {:.2f} on {} cores".format(*os.getloadavg(), os.cpu_count())


def _median_us(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def _poses(n: int, rng: np.random.Generator) -> np.ndarray:
    poses = np.empty((n, 27))
    poses[:, 0:2] = rng.uniform(-0.1, 0.1, (n, 2))
    poses[:, 2] = rng.uniform(0.4, 0.8, n)
    poses[:, 3:7] = rng.normal(size=(n, 4))
    poses[:, 7:] = rng.uniform(hm.POSE_LOWER[7:], hm.POSE_UPPER[7:], (n, 20))
    return poses


def speed(n: int, repeats: int) -> None:
    try:
        from reference import hand_model as ref_hm
        from reference import keypoint_fit as ref_kf
    except ImportError:  # an installed package without the repository's tests/
        print(f"speed: skipped, the numpy references are not here ({ROOT / 'tests' / 'reference'})")
        return
    rng = np.random.default_rng(0)
    poses, shape, camera = _poses(n, rng), hm.default_shape(), default_camera()
    delta = rng.normal(scale=0.01, size=(n, 26))
    obs = Observation(hm.project_keypoints(poses[0], camera, shape) + rng.normal(scale=3.0, size=(21, 2)),
                      rng.uniform(0.3, 1.0, 21))
    six, one = poses[:6], poses[:1]

    def likelihood_numpy() -> np.ndarray:
        return ref_kf.log_likelihood(ref_hm.project_keypoints(poses, camera, shape), obs)

    rows = [
        # name, kernel, reference, flops, target (us) or None
        (f"FK + projection, {n} poses", lambda: hm.project_keypoints(poses, camera, shape),
         lambda: ref_hm.project_keypoints(poses, camera, shape), n * (FLOPS_FK + FLOPS_PROJECT),
         TARGET_FK_PROJECTION_MS * 1e3 * n / 1000),
        (f"FK + projection + likelihood, {n}", lambda: kf.pose_log_likelihood(poses, obs, camera, shape),
         likelihood_numpy, n * (FLOPS_FK + FLOPS_PROJECT + FLOPS_LIKELIHOOD), None),
        ("FK + projection, 1 pose", lambda: hm.project_keypoints(one, camera, shape),
         lambda: ref_hm.project_keypoints(one, camera, shape), FLOPS_FK + FLOPS_PROJECT, None),
        (f"forward kinematics, {n} poses", lambda: hm.forward_kinematics(poses, shape),
         lambda: ref_hm.forward_kinematics(poses, shape), n * FLOPS_FK, None),
        ("projected Jacobian (local), 6 poses", lambda: hm.projected_jacobian_local(six, camera, shape),
         lambda: ref_hm.projected_jacobian_local(six, camera, shape), 6 * FLOPS_JACOBIAN, None),
        ("projected Jacobian (local), 1 pose", lambda: hm.projected_jacobian_local(one, camera, shape),
         lambda: ref_hm.projected_jacobian_local(one, camera, shape), FLOPS_JACOBIAN, None),
        (f"FK Jacobian (local), {n} poses", lambda: hm.forward_kinematics_jacobian_local(poses, shape),
         lambda: ref_hm.forward_kinematics_jacobian_local(poses, shape), n * FLOPS_JACOBIAN, None),
        (f"apply_increment, {n} poses", lambda: hm.apply_increment(poses, delta),
         lambda: ref_hm.apply_increment(poses, delta), n * FLOPS_INCREMENT, None),
    ]
    print(f"speed: median of {repeats} calls; floor = counted flops at {GFLOPS:g} GFLOP/s; {_load()}")
    print(f"{'':38s} {'kernel':>10s} {'numpy':>10s} {'speed-up':>9s} {'target':>10s} {'floor':>9s} {'x floor':>8s}")
    for name, kernel, reference, flops, target in rows:
        k_us, r_us = _median_us(kernel, repeats), _median_us(reference, max(repeats // 4, 5))
        floor = flops / (GFLOPS * 1e3)
        tgt = f"{target:8.0f}us" if target else f"{'-':>10s}"
        print(f"{name:38s} {k_us:8.1f}us {r_us:8.1f}us {r_us / k_us:8.1f}x {tgt} {floor:7.1f}us {k_us / floor:7.1f}x")
    print(_load())


_PROBE = """
import json, resource, sys, time
import numpy as np
t0 = time.perf_counter()
from handreplay.tracking import hand_model as hm, kernels, keypoint_fit as kf
from handreplay.tracking.camera import default_camera
from handreplay.tracking.tracker import Observation
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t_import = time.perf_counter() - t0
p = np.zeros((3, 27)); p[:, 2] = 0.5; p[:, 3] = 1.0
cam, shape = default_camera(), hm.default_shape()
obs = Observation(np.full((21, 2), 300.0), np.ones(21))
calls = {
    "forward_kinematics": lambda: hm.forward_kinematics(p, shape),
    "project": lambda: hm.project_keypoints(p, cam, shape),
    "jacobian": lambda: hm.projected_jacobian_local(p, cam, shape),
    "apply_increment": lambda: hm.apply_increment(p, np.zeros(26)),
    "keypoint_errors": lambda: kf.log_likelihood(hm.project_keypoints(p, cam, shape), obs),
    "project_log_likelihood": lambda: kf.pose_log_likelihood(p, obs, cam, shape),
    "damped_step": lambda: kernels.least_squares.damped_step(np.eye(3)[None], np.ones((1, 3)), np.ones(1),
                                                             np.ones((1, 3), dtype=bool), np.ones((1, 3)),
                                                             np.empty((1, 3))),
}
out = {"import_s": t_import, "rss_import_mb": rss0}
t = time.perf_counter()
import numba
out["import numba"] = time.perf_counter() - t
for name, fn in calls.items():
    t = time.perf_counter()
    fn()
    out[name] = time.perf_counter() - t
out["rss_kernels_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""


def compilation() -> None:
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        runs = {}
        for label in ("cold", "warm"):
            out = subprocess.run([sys.executable, "-c", _PROBE], env=env, cwd=ROOT, capture_output=True, text=True, check=True)
            runs[label] = json.loads(out.stdout)
    kernels = [k for k in runs["cold"] if k not in ("import_s", "rss_import_mb", "rss_kernels_mb")]
    print(f"first call of each kernel in a fresh process (after importing numba); {_load()}")
    print(f"{'':24s} {'cold cache':>11s} {'warm cache':>11s}")
    for k in kernels:
        print(f"{k:24s} {runs['cold'][k]:10.2f}s {runs['warm'][k]:10.3f}s")
    cold, warm = (sum(runs[lab][k] for k in kernels) for lab in ("cold", "warm"))
    print(f"{'all (numba + kernels)':24s} {cold:10.2f}s {warm:10.3f}s   warm target <= {TARGET_WARM_S:g} s: "
          f"{'met' if warm <= TARGET_WARM_S else 'NOT met'} ({warm / TARGET_WARM_S:.2f} x target)")
    w = runs["warm"]
    print(f"memory: {w['rss_import_mb']:.0f} MB after importing the hand model ({w['import_s']:.2f} s), "
          f"{w['rss_kernels_mb']:.0f} MB after the kernels' first calls (+{w['rss_kernels_mb'] - w['rss_import_mb']:.0f} MB: "
          "numba and LLVM)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--no-compile", action="store_true", help="skip the compile and cache measurement")
    args = parser.parse_args(argv)
    if not args.no_compile:
        compilation()
    speed(args.poses, args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
