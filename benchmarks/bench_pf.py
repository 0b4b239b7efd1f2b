"""Benchmark: particle filter speed (frames/s), accuracy and recognition on recordings, ``pf`` and ``pf-free``.

Speed (default): ``replay run --tracker NAME`` on recordings/demo.mcap, through the command's own
path (``benchmarks/replay_speed.py``: supervisor, reading, run file, .rrd), and the two figures it
prints: frames/s tracking and frames/s with outputs. Prints the median of several runs (round
robin over the trackers), the range, the ratio to the target (issue 26: pf 400 frames/s as
``replay run`` prints it, pf-free 500) and to the arithmetic floor measured in the same run
(``benchmarks/floors.py``: the compiled work a step cannot avoid), and the load average (others
share the machine).

Accuracy (``--accuracy``): per recording and occlusion spec, mean 3D joint error (mm,
absolute and wrist-aligned), 2D error (px, against the ground-truth projection), the
wrist-aligned error of the occluded keypoints alone, the fraction of labelled action
frames decided as the right action and of free frames decided free. Occlusion masks are
``replay run --occlude SPEC --seed S``'s (``replay.runner.rngs`` / ``run_mask``), so the
figures match a replay with the same seed. ``--set KEY=VALUE`` overrides a
``ParticleFilter`` setting (tuning on recordings/train only; the demo subject is held out).

Recognition bound (``--bound``): how many action frames could an online recogniser name at
all? Per labelled action frame, each action model's PPCA density (eq. 3.5) of the
ground-truth angles, with Gaussian noise of ``--angle-noise`` rad (a tracker's angle
error), at the phase that suits each model best (``MotionModel.project_pose``); the frame
counts when its own action is likeliest. Printed per phase decile: from where on do the
models separate? (With the true phase and no noise every model separates from phase 0.)

    PYTHONPATH=. python benchmarks/bench_pf.py [--particles 1000] [--runs 3] [--frames 806] [--only pf]
    PYTHONPATH=. python benchmarks/bench_pf.py --accuracy --recording recordings/train/synth-s00.mcap \\
        --occlude none --occlude drop=0.4 --seeds 0 1 2 [--set sigma_px=6]
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
from floors import pf_step_floor_us
from replay_speed import load, replay_run_fps

from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording_io import read_recording
from handreplay.replay.runner import rngs, run_mask
from handreplay.tracking.metrics import FREE, joint_errors, pixel_errors, wrist_aligned_errors
from handreplay.tracking.occlusion import parse_occlusion
from handreplay.tracking.particle_filter import ParticleFilter
from handreplay.tracking.tracker import Observation

TARGET_FPS = {"pf": 400.0, "pf-free": 500.0}


def _speed(args, rec, n: int) -> None:
    # pf: the learnt prior's filter on its estimate; pf-thesis: the same filter without it.
    names = [name for name in ("pf", "pf-thesis", "pf-free") if not args.only or name == args.only]
    observation = Observation.from_array(rec.keypoints[0])
    floors = {name: pf_step_floor_us(rec.camera, rec.shape, rec.poses[0], observation, args.particles,
                                     1 + (0 if name == "pf-free" else len(args.models))) for name in names}
    tracking: dict[str, list[float]] = {name: [] for name in names}
    outputs: dict[str, list[float]] = {name: [] for name in names}
    loads = []
    for _ in range(args.runs):  # round robin: load changes on a shared machine hit every tracker alike
        for name in names:
            fps, wall = replay_run_fps(args.recording[0], name, particles=args.particles, frames=n)
            tracking[name].append(fps)
            outputs[name].append(wall)
            loads.append(os.getloadavg()[0])
    for name in names:
        med = float(np.median(tracking[name]))
        floor_fps = 1e6 / floors[name]["total"]
        target = TARGET_FPS.get(name, TARGET_FPS["pf"])
        print(f"{name:9s} replay run: {med:6.1f} frames/s tracking ({1e3 / med:.2f} ms/frame; runs "
              f"{', '.join(f'{r:.0f}' for r in tracking[name])}), {np.median(outputs[name]):.0f} with outputs  "
              f"target {target:g}: {med / target:.2f}x  floor {floor_fps:.0f} frames/s: {med / floor_fps:.2f}x  "
              f"load(1 min) {np.median(loads):.2f}")
        print(f"{'':9s} floor of a step (us): " + ", ".join(f"{k} {v:.0f}" for k, v in floors[name].items()))
    if "pf" in tracking and "pf-thesis" in tracking:
        print(f"prior's cost: pf / pf-thesis frames/s = {np.median(tracking['pf']) / np.median(tracking['pf-thesis']):.3f}")


def _accuracy_run(rec, models, n: int, spec_text: str, seed: int, n_particles: int, overrides: dict) -> dict:
    tracker_rng, occlusion_rng = rngs(seed)
    mask = run_mask(parse_occlusion(spec_text), rec.keypoints.shape[0], 0, occlusion_rng)[:n]
    pf = ParticleFilter(rec.camera, rec.shape, models, tracker_rng, n_particles=n_particles, **overrides)
    obs = [Observation.from_array(rec.keypoints[i], hidden=mask[i]) for i in range(n)]
    ests = [pf.start(obs[0])] + [pf.step(o) for o in obs[1:]]
    J = np.array([e.joints for e in ests])
    truth = rec.joints[:n]
    aligned = wrist_aligned_errors(J, truth) * 1e3
    px = pixel_errors(np.array([e.keypoints for e in ests]), rec.camera.project(truth))
    labels = np.array(rec.labels[:n])
    decided = np.array([e.decision.model for e in ests])
    act = labels != FREE
    return {
        "abs_mm": float(joint_errors(J, truth).mean() * 1e3),
        "aligned_mm": float(aligned.mean()),
        "px": float(px.mean()),
        "occluded_aligned_mm": float(aligned[mask].mean()) if mask.any() else float("nan"),
        "recognised": float(np.mean(decided[act] == labels[act])) if act.any() else float("nan"),
        "free_stays_free": float(np.mean(decided[~act] == FREE)) if (~act).any() else float("nan"),
        "median_ess": float(np.median([e.particles.ess for e in ests])),
    }


def _accuracy(args, models, overrides: dict) -> None:
    for path in args.recording:
        rec = read_recording(path)
        n = rec.keypoints.shape[0] if args.frames is None else min(args.frames, rec.keypoints.shape[0])
        for name, mods, kw in (("pf", models, {}), ("pf-thesis", models, {"prior": "thesis"}), ("pf-free", None, {})):
            if args.only and name != args.only:
                continue
            opts = {**overrides, **kw} if mods else {k: v for k, v in overrides.items() if k != "pose_prior"}
            for spec in args.occlude:
                rows = [_accuracy_run(rec, mods, n, spec, s, args.particles, opts) for s in args.seeds]
                mean = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
                print(json.dumps({"recording": path, "tracker": name, "occlude": spec, "seeds": args.seeds,
                                  **{k: round(v, 3) for k, v in mean.items()}, "load": round(os.getloadavg()[0], 2)}))


def _bound(args, models) -> None:
    names = list(models)
    rng = np.random.default_rng(0)
    for noise in args.angle_noise:
        hits, phases = [], []
        for path in args.recording:
            rec = read_recording(path)
            labels = np.array(rec.labels)
            y = rec.poses[:, 7:] + noise * rng.standard_normal(rec.poses[:, 7:].shape)
            for t in np.flatnonzero(labels != FREE):
                cost = [models[m].project_pose(y[t]).cost for m in names]
                hits.append(names[int(np.argmin(cost))] == labels[t])
                phases.append(rec.phase[t])
        hits_a, decile = np.array(hits), np.minimum((np.array(phases) * 10).astype(int), 9)
        by_decile = " ".join(f"{hits_a[decile == i].mean():.2f}" for i in range(10))
        print(f"angle noise {noise:.3f} rad: {hits_a.mean():.3f} of {hits_a.size} action frames; by phase decile {by_decile}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", action="append", default=None)
    parser.add_argument("--priors", default="recordings/priors.npz")
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--frames", type=int, default=None, help="first N frames only (default: all)")
    parser.add_argument("--only", choices=("pf", "pf-thesis", "pf-free"), default=None)
    parser.add_argument("--accuracy", action="store_true", help="accuracy and recognition instead of speed")
    parser.add_argument("--occlude", action="append", default=None, help="occlusion spec (repeatable; default none)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="ParticleFilter setting")
    parser.add_argument("--bound", action="store_true", help="the recognition bound from ground-truth angles")
    parser.add_argument("--angle-noise", type=float, nargs="+", default=[0.0, 0.03, 0.05, 0.1])
    args = parser.parse_args(argv)
    args.recording = args.recording or ["recordings/demo.mcap"]
    args.occlude = args.occlude or ["none"]
    overrides = {k: json.loads(v) for k, _, v in (s.partition("=") for s in args.set)}
    speed = not (args.accuracy or args.bound)
    if speed and (overrides or args.priors != parser.get_default("priors")):
        parser.error("--set and --priors are for --accuracy and --bound: the speed is replay run's, with its defaults")
    priors = load_priors(args.priors)
    models = args.models = priors.models()
    args.pose_prior = priors.pose_prior()
    overrides.setdefault("pose_prior", args.pose_prior)
    shown = {k: ("the priors' pose prior" if k == "pose_prior" else v) for k, v in overrides.items()}  # not its arrays
    print(f"{args.particles} particles, {load()}" + ("" if speed else f", settings {shown}"))
    if args.accuracy:
        _accuracy(args, models, overrides)
        return 0
    if args.bound:
        _bound(args, models)
        return 0
    rec = read_recording(args.recording[0])
    n = rec.keypoints.shape[0] if args.frames is None else min(args.frames, rec.keypoints.shape[0])
    print(f"{args.recording[0]}: {n} frames, {args.runs} runs of replay run --tracker NAME (run file and .rrd)")
    _speed(args, rec, n)
    print(load())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
