"""Speed and accuracy of the Levenberg-Marquardt trackers ``lm`` and ``lm-free``.

Speed: ``replay run --tracker NAME`` through the command's own path (``benchmarks/replay_speed.py``:
supervisor, reading, run file, .rrd) and the frames/s tracking it prints (and frames/s with outputs),
median of ``--runs`` runs, its ratio to the target (issue 26: lm with free + 5 actions 450 frames/s,
lm-free 1000, as ``replay run`` prints them) and to the arithmetic floor measured in the same run
(``benchmarks/floors.py``), and the machine's load average (other work on the machine slows every
figure).
Accuracy (``--accuracy``): mean 3D joint error (absolute and wrist-aligned: joint 0
subtracted from both), the wrist-aligned error of the hidden keypoints alone, 2D error, the
fraction of action frames whose decision names the labelled action and the fraction of
free frames decided into an action, under each occlusion spec (``tracking.occlusion``,
masks drawn exactly as ``replay run --occlude SPEC --seed SEED`` draws them), and the
ratio of lm's hidden-keypoint error to lm-free's.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_lm.py [--recording R] [--priors P] [--frames N]
        [--runs 5] [--accuracy] [--occlude none --occlude drop=0.4 ...] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from floors import lm_step_floor_us
from replay_speed import load, replay_run_fps

from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording_io import read_recording
from handreplay.replay.runner import rngs, run_mask
from handreplay.tracking.lm_tracker import LMTracker
from handreplay.tracking.occlusion import parse_occlusion
from handreplay.tracking.tracker import MODEL_FREE, Observation

TARGET_FPS = {"lm": 450.0, "lm-free": 1000.0}
SPECS = ("none", "drop=0.4", "fingers=0.3:15", "drop=0.4,burst=8")


def run(tracker: LMTracker, observations: list[Observation]) -> tuple[list, float]:
    t0 = time.perf_counter()
    estimates = [tracker.start(observations[0])] + [tracker.step(o) for o in observations[1:]]
    return estimates, time.perf_counter() - t0


def accuracy(rec, est: list, hidden: np.ndarray, T: int) -> dict[str, float]:
    """Errors, recognition and free frames kept free of one run."""
    J = np.array([e.joints for e in est])
    G = rec.joints[:T]
    aligned = np.linalg.norm((J - J[:, :1]) - (G - G[:, :1]), axis=-1) * 1000
    labels = np.array(rec.labels[:T])
    decided = np.array([e.model for e in est])
    action = labels != MODEL_FREE
    return {
        "err": float((np.linalg.norm(J - G, axis=-1) * 1000).mean()),
        "aligned": float(aligned.mean()),
        "hidden": float(aligned[hidden].mean()) if hidden.any() else float("nan"),
        "px": float(np.linalg.norm(np.array([e.keypoints for e in est]) - rec.keypoints[:T, :, :2], axis=-1).mean()),
        "recognised": float(np.mean(decided[action] == labels[action])) if action.any() else float("nan"),
        "switched": float(np.mean(decided[~action] != MODEL_FREE)) if (~action).any() else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", default="recordings/demo.mcap")
    parser.add_argument("--priors", default="recordings/priors.npz")
    parser.add_argument("--frames", type=int, default=0, help="first N frames (0: all)")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--accuracy", action="store_true")
    parser.add_argument("--occlude", action="append", help=f"occlusion spec (repeatable; default {', '.join(SPECS)})")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rec = read_recording(args.recording)
    priors = load_priors(args.priors)
    models = priors.models()
    T = args.frames or rec.n_frames
    # lm: the learnt prior's filter on every frame; lm-thesis: the same tracker without it (the thesis's fusion).
    pose = priors.pose_prior()
    trackers = (("lm", models, {"pose_prior": pose}), ("lm-thesis", models, {"prior": "thesis"}), ("lm-free", None, {}))
    print(f"{args.recording}: {T} frames, {args.runs} runs of replay run --tracker NAME (run file and .rrd); {load()}")
    tracking: dict[str, list[float]] = {name: [] for name, _, _ in trackers}
    outputs: dict[str, list[float]] = {name: [] for name, _, _ in trackers}
    for _ in range(args.runs):  # round robin: load changes on a shared machine hit every tracker alike
        for name, _, _ in trackers:
            fps, wall = replay_run_fps(args.recording, name, frames=T)
            tracking[name].append(fps)
            outputs[name].append(wall)
    fps = {name: float(np.median(t)) for name, t in tracking.items()}
    for name, mods, _ in trackers:
        t = tracking[name]
        floor = lm_step_floor_us(rec.camera, rec.shape, rec.poses[0], len(mods or {}))
        floor_fps = 1e6 / floor["total"]
        target = TARGET_FPS.get(name, TARGET_FPS["lm"])
        print(f"{name:9s} replay run, {T} frames: {fps[name]:6.1f} frames/s tracking (median of {args.runs}, range "
              f"{min(t):.0f}-{max(t):.0f}), {np.median(outputs[name]):.0f} with outputs, target {target:g}: "
              f"{fps[name] / target:.2f}x, floor {floor_fps:.0f} frames/s: {fps[name] / floor_fps:.2f}x; "
              f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(f"{'':9s} floor of a step (us): " + ", ".join(f"{k} {v:.0f}" for k, v in floor.items()))
    print(f"prior's cost: lm / lm-thesis frames/s = {fps['lm'] / fps['lm-thesis']:.3f} "
          f"(per-run ratios {', '.join(f'{a / b:.3f}' for a, b in zip(tracking['lm'], tracking['lm-thesis']))})")
    if not args.accuracy:
        return
    for spec in args.occlude or SPECS:
        hidden = run_mask(parse_occlusion(spec), T, 0, rngs(args.seed)[1])
        obs = [Observation.from_array(rec.keypoints[i], hidden=hidden[i]) for i in range(T)]
        result = {}
        for name, mods, kw in trackers:
            est, _ = run(LMTracker(rec.camera, rec.shape, mods, **kw), obs)
            m = result[name] = accuracy(rec, est, hidden, T)
            occl = f"{m['hidden']:5.1f}" if hidden.any() else "  -  "
            print(f"{spec:18s} {name:8s} 3D {m['err']:5.1f} mm, aligned {m['aligned']:5.2f} mm, hidden aligned "
                  f"{occl} mm, 2D {m['px']:5.2f} px, action frames recognised {m['recognised']:.3f}, "
                  f"free frames switched {m['switched']:.3f}")
        key = "hidden" if hidden.any() else "aligned"
        print(f"{spec:18s} lm / lm-free {key} error: {result['lm'][key] / result['lm-free'][key]:.3f}")


if __name__ == "__main__":
    main()
