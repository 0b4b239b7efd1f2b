"""Speed and accuracy of the Levenberg-Marquardt trackers on recordings/demo.mcap.

Speed: frames per second of tracking alone (observations built beforehand), median of
``--runs`` runs, and the ratio to the 100 fps target of ``lm`` with free + 5 actions.
Accuracy (``--accuracy``): mean 3D joint error (absolute and wrist-aligned), 2D error, the
fraction of action frames whose decision names the labelled action, without occlusion,
with 40 % random per-frame dropout and with one finger hidden 15 frames at a time (the
error of the hidden keypoints reported separately).

    PYTHONPATH=. .venv/bin/python benchmarks/bench_lm.py [--frames N] [--runs 3] [--accuracy]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from recorder.mcap_io import read_recording
from replay.priors import load_priors
from tracking.hand_model import keep_heap_memory
from tracking.lm_tracker import LMTracker
from tracking.tracker import Observation

TARGET_FPS = 100.0


def occlusion(kind: str, n_frames: int, seed: int = 0) -> np.ndarray:
    """(T, 21) hidden masks: "none", "dropout" (40 % per frame) or "finger" (15-frame bursts, fingers in turn)."""
    hidden = np.zeros((n_frames, 21), dtype=bool)
    if kind == "dropout":
        hidden = np.random.default_rng(seed).random((n_frames, 21)) < 0.4
    elif kind == "finger":
        for i, start in enumerate(range(5, n_frames, 25)):
            finger = 1 + i % 4
            hidden[start:start + 15, 1 + 4 * finger:5 + 4 * finger] = True
    hidden[0] = False
    return hidden


def run(tracker: LMTracker, observations: list[Observation]) -> tuple[list, float]:
    t0 = time.perf_counter()
    estimates = [tracker.start(observations[0])] + [tracker.step(o) for o in observations[1:]]
    return estimates, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", default="recordings/demo.mcap")
    parser.add_argument("--priors", default="recordings/priors.npz")
    parser.add_argument("--frames", type=int, default=0, help="first N frames (0: all)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--accuracy", action="store_true")
    args = parser.parse_args()
    keep_heap_memory()
    rec = read_recording(args.recording)
    models = load_priors(args.priors).models()
    T = args.frames or rec.n_frames
    labels = np.array(rec.labels[:T])
    for name, mods in (("lm", models), ("lm-free", None)):
        obs = [Observation.from_array(rec.keypoints[i]) for i in range(T)]
        times = [run(LMTracker(rec.camera, rec.shape, mods), obs)[1] for _ in range(args.runs)]
        fps = T / float(np.median(times))
        print(f"{name:8s} {T} frames: {fps:6.1f} frames/s (median of {args.runs}), {fps / TARGET_FPS:.2f} x target")
    if not args.accuracy:
        return
    G = rec.joints[:T]
    for kind in ("none", "dropout", "finger"):
        hidden = occlusion(kind, T)
        obs = [Observation.from_array(rec.keypoints[i], hidden=hidden[i]) for i in range(T)]
        for name, mods in (("lm", models), ("lm-free", None)):
            est, _ = run(LMTracker(rec.camera, rec.shape, mods), obs)
            J = np.array([e.joints for e in est])
            err = np.linalg.norm(J - G, axis=-1) * 1000
            aligned = np.linalg.norm((J - J[:, :1]) - (G - G[:, :1]), axis=-1) * 1000
            px = np.linalg.norm(np.array([e.keypoints for e in est]) - rec.keypoints[:T, :, :2], axis=-1)
            decided = np.array([e.model for e in est])
            action = labels != "free"
            recog = float(np.mean(decided[action] == labels[action])) if action.any() else float("nan")
            occl = f"{aligned[hidden].mean():5.1f}" if hidden.any() else "  -  "
            print(f"{kind:8s} {name:8s} 3D {err.mean():5.1f} mm, aligned {aligned.mean():5.1f} mm, hidden aligned "
                  f"{occl} mm, 2D {px.mean():5.2f} px, action frames recognised {recog:.3f}, "
                  f"free frames free {np.mean(decided[~action] == 'free'):.3f}")


if __name__ == "__main__":
    main()
