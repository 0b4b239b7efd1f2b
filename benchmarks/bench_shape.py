"""What shape estimation and lost-track recovery cost: frames per second of each tracker with and without them.

For every tracker and recording, three configurations run over the same observations (built
beforehand; no I/O is timed): ``bare`` (the tracker alone, with the recording's shape), ``recovery``
(``tracking.supervisor`` with the recovery checks, the recording's shape) and ``estimate`` (the shape
estimated from the keypoints, with recovery: what ``replay run`` does on a recording without a
measured shape). Each configuration's time is the median of ``--runs`` runs; the script prints
frames per second, the ratio to ``bare`` (issue 17's target: at least 0.85, i.e. at most 15 % of the
frames per second), the split of the supervised time between the tracker, the shape estimation and
the recovery (``Supervisor.seconds``), and the machine's load average (other work slows every figure:
compare the ratios, measured within one run of this script).

    PYTHONPATH=. .venv/bin/python benchmarks/bench_shape.py [--recording R ...] [--frames N] [--runs 3]
        [--trackers lm-free,pf-free,lm,pf] [--particles 300] [--priors P] [--shape-model M]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording_io import read_recording
from handreplay.formats.shape_file import BUNDLED_SHAPE_MODEL, load_shape_model
from handreplay.tracking.registry import make_tracker, uses_priors
from handreplay.tracking.supervisor import supervise
from handreplay.tracking.tracker import Observation

ROOT = Path(__file__).resolve().parents[1]


def _observations(path: Path, frames: int | None) -> tuple[object, list[Observation]]:
    rec = read_recording(path)
    kp = rec.keypoints
    first = int(((kp[:, :, 2] > 0).sum(axis=1) >= 4).argmax())  # where replay run starts
    stop = rec.n_frames if frames is None else min(rec.n_frames, first + frames)
    return rec, [Observation.from_array(kp[i]) for i in range(first, stop)]


def _time(make, observations: list[Observation], runs: int) -> tuple[float, dict[str, float]]:
    times, split = [], {}
    warm = make()  # compiled kernels and caches warm before anything is timed
    warm.start(observations[0])
    for obs in observations[1:20]:
        warm.step(obs)
    for _ in range(runs):
        tracker = make()
        t0 = time.perf_counter()
        tracker.start(observations[0])
        for obs in observations[1:]:
            tracker.step(obs)
        times.append(time.perf_counter() - t0)
        split = dict(getattr(tracker, "seconds", {}))
    return float(np.median(times)), split


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recording", type=Path, action="append", help="recordings (default: recordings/demo.mcap)")
    ap.add_argument("--frames", type=int, help="frames of each recording from where replay run starts (default: all)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--trackers", default="lm-free,pf-free,lm,pf")
    ap.add_argument("--particles", type=int, default=300)
    ap.add_argument("--priors", type=Path, default=ROOT / "recordings" / "priors.npz")
    ap.add_argument("--shape-model", type=Path, default=BUNDLED_SHAPE_MODEL)
    args = ap.parse_args()
    file = load_shape_model(args.shape_model)
    priors = load_priors(args.priors)
    models, pose_prior = priors.models(), priors.pose_prior()
    recordings = args.recording or [ROOT / "recordings" / "demo.mcap"]
    loaded = [_observations(p, args.frames) for p in recordings]
    n = sum(len(o) for _, o in loaded)
    print(f"{len(recordings)} recording(s), {n} frames; load average {os.getloadavg()[0]:.1f}")
    print("tracker   config      frames/s  vs bare   tracker / shape / recovery share of the time")
    for name in [t.strip() for t in args.trackers.split(",") if t.strip()]:
        totals: dict[str, float] = {}
        splits: dict[str, dict[str, float]] = {}
        for config in ("bare", "recovery", "estimate"):
            seconds, split_sum = 0.0, {}
            for rec, observations in loaded:
                def make(rec=rec, config=config, name=name):
                    prior = uses_priors(name)
                    tracker = make_tracker(name, rec.camera, rec.shape, models if prior else None,
                                           np.random.default_rng(0), n_particles=args.particles,
                                           pose_prior=pose_prior if prior else None)
                    if config == "bare":
                        return tracker
                    return supervise(tracker, source="estimate" if config == "estimate" else "recording",
                                     model=file.model if config == "estimate" else None,
                                     finger_prior=file.finger_prior)
                s, split = _time(make, observations, args.runs)
                seconds += s
                for k, v in split.items():
                    split_sum[k] = split_sum.get(k, 0.0) + v
            totals[config], splits[config] = seconds, split_sum
        for config in ("bare", "recovery", "estimate"):
            fps = n / totals[config]
            ratio = totals["bare"] / totals[config]
            split = splits[config]
            share = ("" if not split else " / ".join(f"{100 * split[k] / sum(split.values()):.0f} %"
                                                     for k in ("tracker", "shape", "recovery")))
            print(f"{name:9s} {config:10s} {fps:9.0f}  {ratio:6.2f}   {share}")
    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
