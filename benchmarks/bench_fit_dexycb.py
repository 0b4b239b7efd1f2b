"""Benchmark: calibrate a shape and fit poses to every DexYCB grasp sequence.

Per sequence: drop invalid frames, mirror left hands (x -> -x), ``calibrate_shape``,
then ``fit_poses``. Prints per-subject mean and 95th-percentile residual (mean joint
distance per frame, mm), the overall figures and the speed (frames/s, calibration
included and fitting alone). With ``--stb`` also fits the STB counting sequence
(joint 0 there is the palm centre: it is turned into the implied wrist for fitting
and excluded from the residual), both as given and mirrored.

    PYTHONPATH=. python benchmarks/bench_fit_dexycb.py --data ../shared/data [--limit N] [--stb]
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np

from handreplay.tracking.hand_model import FINGER_NAMES, POSE_LOWER, POSE_UPPER, forward_kinematics
from handreplay.tracking.ik import calibrate_shape, fit_poses, wrist_from_palm_centre


def _default_data() -> Path:
    env = os.environ.get("HANDREPLAY_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _progress(iterable, total: int):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return iterable
    return tqdm(iterable, total=total, file=sys.stderr, disable=None)


def run_dexycb(root: Path, limit: int | None, step: int) -> int:
    npz = root / "dexycb-grasps" / "dexycb_grasps.npz"
    index = root / "dexycb-grasps" / "index.csv"
    data = np.load(npz)
    joints_all = data["joints"].astype(np.float64)
    valid_all = data["valid"]
    with open(index, newline="") as f:
        rows = list(csv.DictReader(f))
    rows = rows[::step]
    if limit is not None:
        rows = rows[:limit]
    per_subject: dict[str, list[np.ndarray]] = {}
    t_cal = t_fit = 0.0
    frames = 0
    at_limit: list[np.ndarray] = []
    for row in _progress(rows, len(rows)):
        a = int(row["first_frame"])
        b = a + int(row["frames"])
        j = joints_all[a:b][valid_all[a:b]]
        if len(j) == 0:
            continue
        if row["side"] == "left":
            j = j * np.array([-1.0, 1.0, 1.0])
        t0 = time.perf_counter()
        shape = calibrate_shape(j)
        t1 = time.perf_counter()
        poses, res = fit_poses(j, shape)
        t2 = time.perf_counter()
        at_limit.append((poses[:, 7:] <= POSE_LOWER[7:] + 1e-9) | (poses[:, 7:] >= POSE_UPPER[7:] - 1e-9))
        t_cal += t1 - t0
        t_fit += t2 - t1
        frames += len(j)
        per_subject.setdefault(row["subject"], []).append(res)
    print(f"DexYCB: {sum(len(v) for v in per_subject.values())} sequences, {frames} valid frames")
    print(f"{'subject':12s} {'seqs':>5s} {'frames':>7s} {'mean mm':>8s} {'p95 mm':>8s} {'max mm':>8s}")
    for subject in sorted(per_subject):
        r = np.concatenate(per_subject[subject]) * 1e3
        print(f"{subject:12s} {len(per_subject[subject]):5d} {len(r):7d} {r.mean():8.3f} "
              f"{np.percentile(r, 95):8.3f} {r.max():8.3f}")
    r = np.concatenate([x for v in per_subject.values() for x in v]) * 1e3
    print(f"{'overall':12s} {'':5s} {len(r):7d} {r.mean():8.3f} {np.percentile(r, 95):8.3f} {r.max():8.3f}")
    print(f"target mean <= 5 mm: ratio {r.mean() / 5.0:.3f}")
    lim = np.concatenate(at_limit).mean(axis=0).reshape(5, 4) * 100
    print("fitted angles at a joint limit (% of frames), rows thumb..little, cols abd/base/middle/distal:")
    for f, name in enumerate(FINGER_NAMES):
        print(f"  {name:7s} " + " ".join(f"{v:5.1f}" for v in lim[f]))
    total = t_cal + t_fit
    print(
        f"speed: {frames / total:.0f} frames/s with calibration ({total:.1f} s), "
        f"fit alone {frames / t_fit:.0f} frames/s, calibration {1e3 * t_cal / frames:.3f} ms/frame"
    )
    return 0


def run_stb(root: Path) -> int:
    data = np.load(root / "stb-counting" / "stb_b1counting.npz")
    raw = data["joints"].astype(np.float64)
    weights = np.ones(21)
    weights[0] = 0.0
    # The sequence holds what this model calls a left hand (thumb on the image's left
    # with the palm towards the camera): the mirrored fit is the meaningful one.
    for label, sign in (("as given (right hand)", 1.0), ("mirrored x -> -x (left hand)", -1.0)):
        given = raw * np.array([sign, 1.0, 1.0])
        joints = wrist_from_palm_centre(given)
        t0 = time.perf_counter()
        shape = calibrate_shape(joints)
        poses, res = fit_poses(joints, shape, weights=weights)
        dt = time.perf_counter() - t0
        r = res * 1e3
        palm = np.linalg.norm(poses[:, 0:3] - given[:, 0], axis=-1) * 1e3
        per_joint = np.linalg.norm(forward_kinematics(poses, shape) - joints, axis=-1).mean(axis=0) * 1e3
        print(
            f"STB B1Counting {label}: {len(r)} frames, joints 1-20 mean {r.mean():.3f} mm, "
            f"p95 {np.percentile(r, 95):.3f} mm, max {r.max():.3f} mm; {len(r) / dt:.0f} frames/s with calibration"
        )
        print("  per-joint mean mm (1-20): " + " ".join(f"{v:.1f}" for v in per_joint[1:]))
        print(f"  palm centre (model t vs STB joint 0, not fitted): mean {palm.mean():.3f} mm, max {palm.max():.3f} mm")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="data root (default $HANDREPLAY_DATA or ../shared/data)")
    parser.add_argument("--limit", type=int, default=None, help="fit only the first N sequences")
    parser.add_argument("--step", type=int, default=1, help="take every STEP-th sequence")
    parser.add_argument("--stb", action="store_true", help="also fit the STB counting sequence")
    args = parser.parse_args(argv)
    root = args.data if args.data is not None else _default_data()
    if not (root / "dexycb-grasps" / "dexycb_grasps.npz").exists():
        print(f"no DexYCB data under {root}", file=sys.stderr)
        return 2
    run_dexycb(root, args.limit, args.step)
    if args.stb:
        run_stb(root)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
