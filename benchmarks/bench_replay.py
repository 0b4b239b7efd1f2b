"""Speed of a full ``replay run`` (tracking + run file + Rerun log) against tracking alone, and its memory.

Run from the repository root: ``python benchmarks/bench_replay.py [--tracker pf] [--repeats 3]``.

- tracking alone: the tracker stepping over recordings/demo.mcap, nothing written (median of
  ``--repeats`` runs, frames per second);
- full run: ``replay run`` with the run file and the .rrd written (same recording), through the
  command's path (``benchmarks/replay_speed.py``): the frames/s tracking and the frames/s with outputs
  it prints, and the latter's ratio to tracking alone (target >= 0.8, issue 26), and the run file's
  size a frame (target <= 15 kB for pf);
- memory: peak RSS of a full run over a long recording (the demo tiled to ``--long`` frames)
  against one over ``--long / 5`` frames, each in a fresh process: flat means the run streams.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from replay_speed import replay_run_fps  # noqa: E402  (beside this script)

from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording import SequenceInfo
from handreplay.formats.recording_io import RecordingReader, read_recording, write_recording
from handreplay.replay.pipeline import BUNDLED_PRIORS
from handreplay.replay.runner import rngs
from handreplay.tracking.registry import make_tracker, uses_priors
from handreplay.tracking.tracker import Observation

DEMO = ROOT / "recordings" / "demo.mcap"
TARGET_RATIO = 0.8
TARGET_KB_PER_FRAME = 15.0


def tracking_alone(tracker_name: str, particles: int) -> float:
    """Frames per second of the tracker's steps alone over the demo (observations prepared beforehand)."""
    with RecordingReader(DEMO) as reader:
        observations = [Observation.from_array(f.keypoints) for f in reader.frames()]
        camera, shape = reader.camera, reader.shape
    priors = load_priors(BUNDLED_PRIORS) if uses_priors(tracker_name) else None
    models, pose_prior = (priors.models(), priors.pose_prior()) if priors is not None else (None, None)
    tracker = make_tracker(tracker_name, camera, shape, models, rngs(0)[0], n_particles=particles, pose_prior=pose_prior)
    tracker.start(observations[0])
    t0 = time.perf_counter()
    for obs in observations[1:]:
        tracker.step(obs)
    return (len(observations) - 1) / (time.perf_counter() - t0)


def long_recording(path: Path, frames: int) -> None:
    """The demo tiled to ``frames`` frames (continuous timestamps; labels kept)."""
    rec = read_recording(DEMO)
    reps = -(-frames // rec.n_frames)
    idx = np.tile(np.arange(rec.n_frames), reps)[:frames]
    dt = int(np.median(np.diff(rec.timestamps_ns)))
    long = dataclasses.replace(
        rec, keypoints=rec.keypoints[idx], timestamps_ns=np.arange(frames, dtype=np.int64) * dt,
        poses=rec.poses[idx], joints=rec.joints[idx], labels=[rec.labels[i] for i in idx], phase=rec.phase[idx],
        fit_residual=None, images=None, info=SequenceInfo(subject=rec.info.subject, source="bench (tiled demo)",
                                                            actions=rec.info.actions))
    write_recording(path, long, overwrite=True, annotations=False)


def peak_rss_mb(tracker_name: str, particles: int, recording: Path, out_dir: Path, *,
                smooth: str | None = None) -> float:
    """Peak resident memory (MB) of a fresh process running ``replay run`` over ``recording``
    (with its .rrd; without one and with ``--smooth SMOOTH`` when ``smooth`` is given)."""
    options = f"rerun='none', smooth={smooth!r}" if smooth else f"rrd={str(out_dir / 'mem.rrd')!r}"
    code = (
        "import resource; from handreplay.replay.pipeline import RunSpec, run; "
        "run(RunSpec({!r}, {!r}, particles={!r}, out={!r}, {}, force=True)); "
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)"
    ).format(str(recording), tracker_name, particles, str(out_dir / "mem.run.mcap"), options)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def memory_test(tracker_name: str, particles: int, tmp_dir: Path, long: int, *, smooth: str | None = None) -> None:
    """Print the peak RSS of runs over the demo tiled to ``long`` and to ``long / 5`` frames, and their ratio."""
    sizes = (long // 5, long)
    rss = []
    for n in sizes:
        path = tmp_dir / f"long{n}.mcap"
        long_recording(path, n)
        rss.append(peak_rss_mb(tracker_name, particles, path, tmp_dir, smooth=smooth))
        print(f"  peak RSS{', --smooth ' + smooth if smooth else ''}, {n:6d} frames: {rss[-1]:7.1f} MB "
              f"(run file {(tmp_dir / 'mem.run.mcap').stat().st_size / 1e6:.0f} MB)")
    print(f"  memory ratio {sizes[1]}/{sizes[0]} frames: {rss[1] / rss[0]:.2f} (flat = 1)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracker", default="pf")
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--long", type=int, default=10_000, help="frames of the memory test (0: skip it)")
    args = parser.parse_args()
    alone = [tracking_alone(args.tracker, args.particles) for _ in range(args.repeats)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp_dir = Path(tmp)
        both = [replay_run_fps(DEMO, args.tracker, particles=args.particles, out_dir=tmp_dir) for _ in range(args.repeats)]
        tracking, runs = [t for t, _ in both], [w for _, w in both]
        a, t, r = statistics.median(alone), statistics.median(tracking), statistics.median(runs)
        frames = read_recording(DEMO).n_frames
        print(f"{args.tracker}, {args.particles} particles, {DEMO.name}; load average {os.getloadavg()[0]:.2f}:")
        print(f"  tracking alone     {a:7.1f} frames/s (the tracker's steps, no supervisor; runs: "
              f"{', '.join(f'{x:.0f}' for x in alone)})")
        print(f"  replay run         {t:7.1f} frames/s tracking, as it prints it (runs: "
              f"{', '.join(f'{x:.0f}' for x in tracking)})")
        print(f"  replay run         {r:7.1f} frames/s with run file + .rrd (runs: {', '.join(f'{x:.0f}' for x in runs)})")
        print(f"  ratio              {r / a:7.2f} with outputs / tracking alone (target >= {TARGET_RATIO}); "
              f"tracking {t / a:.2f}")
        kb = (tmp_dir / "bench.run.mcap").stat().st_size / frames / 1e3
        rrd_kb = (tmp_dir / "bench.rrd").stat().st_size / frames / 1e3
        print(f"  run file           {kb:7.1f} kB a frame (target <= {TARGET_KB_PER_FRAME:g} for pf); "
              f".rrd {rrd_kb:.1f} kB a frame")
        if args.long:
            memory_test(args.tracker, args.particles, tmp_dir, args.long)


if __name__ == "__main__":
    main()
