"""Benchmark: how much each kind of detector error (``tracking/corruption.py``) costs each tracker.

Per recording, corruption kind and seed, the recording's keypoints are corrupted
(``tracking.corruption.corrupt``), written to a temporary copy (``write_recording``) and
every tracker is run on it (``handreplay.replay.pipeline.run``). Prints the wrist-aligned
error (mm, pooled over frames, recordings and seeds) per corruption kind x tracker, with its
ratio to the same tracker on the clean keypoints, and the corrupted keypoints' own mean
distance to the clean ones (px, reported keypoints), so that the tracker's damage can be set
against the detector's.

The corruption draws from a third child of the run's seed, ``SeedSequence(seed).spawn(3)[2]``
(the tracker and occlusion streams, ``replay.runner.rngs``, are the first two), which is where
``replay run --corrupt`` is to draw from: the figures are meant to match such a run.

Training subjects only (settings chosen here must not be tuned on test subjects): the bundled
synthetic recordings/train/synth-s00..s05 with the bundled priors (trained on them), and, with
``--dexycb DATA``, DexYCB subjects 01-07 imported with ``recorder import joints`` (the five
objects of experiments/results.toml, 1 px noise; minutes, cached in ``--cache``) with priors
trained on those recordings.

    PYTHONPATH=. python benchmarks/bench_detector_errors.py [--seeds 0 1] [--frames 200] \\
        [--kind outliers=outliers=0.05:30-80 ...] [--dexycb ../shared/data --cache /tmp/hr-dexycb]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from handreplay.formats.recording_io import read_recording, write_recording
from handreplay.replay.pipeline import BUNDLED_PRIORS, RunSpec, TrainSpec, run, train
from handreplay.tracking.corruption import corrupt, parse_corruption
from handreplay.tracking.registry import uses_priors

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = tuple(ROOT / "recordings" / "train" / f"synth-s{i:02d}.mcap" for i in range(6))
TRACKERS = ("lm-free", "lm", "pf-free", "pf")
KINDS = {
    "clean": "none",
    "outliers": "outliers=0.05:30-80",
    "tip swaps": "swap=0.1:tips:index-middle",
    "finger swaps": "swap=0.1:fingers",
    "left/right flips": "flip=0.05",
    "jitter": "jitter=3:5",
    "missed frames": "misses=0.1:8",
    "confidence": "confidence=shuffle",
    "detector": "swap=0.05,jitter=2:5,outliers=0.03:30-80,misses=0.05:4",
}
"""The default corruption kinds, by name: one term each at the issue's sizes, and a mixture of them."""
DEXYCB_OBJECTS = "002_master_chef_can,011_banana,025_mug,037_scissors,040_large_marker"
DEXYCB_TRAIN_SUBJECTS = "1,2,3,4,5,6,7"


def corruption_rng(seed: int) -> np.random.Generator:
    """The corruption's generator of a run's seed: independent of the tracker's and the occlusion's."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[2])


@dataclass
class Pool:
    """A sum and a count, pooled exactly over runs."""

    total: float = 0.0
    count: int = 0

    def add(self, total: float, count: int) -> None:
        self.total += total
        self.count += count

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else float("nan")


def corrupted_copy(path: Path, spec_text: str, seed: int, out: Path) -> tuple[Path, Pool]:
    """``path`` with its keypoints corrupted, written to ``out``; the corrupted keypoints' distance to the clean ones."""
    recording = read_recording(path)
    keypoints = recording.keypoints
    result = corrupt(parse_corruption(spec_text), keypoints[..., :2], keypoints[..., 2], corruption_rng(seed))
    dirty = np.concatenate([result.keypoints, result.confidence[..., None]], axis=2).astype(keypoints.dtype)
    write_recording(out, replace(recording, keypoints=dirty), overwrite=True)
    reported = (result.confidence > 0) & (keypoints[..., 2] > 0)
    distance = np.linalg.norm(result.keypoints - keypoints[..., :2], axis=2)[reported]
    return out, Pool(float(distance.sum()), int(distance.size))


def measure(recordings: list[tuple[Path, Path | None]], kinds: dict[str, str], trackers: list[str], seeds: list[int],
            frames: int | None, particles: int, workdir: Path,
            outliers: bool = True) -> tuple[dict[tuple[str, str], Pool], dict[str, Pool]]:
    """WA error pools per (kind, tracker) and keypoint-distance pools per kind; recordings are (path, priors)."""
    errors: dict[tuple[str, str], Pool] = {}
    pixels: dict[str, Pool] = {}
    t0 = time.perf_counter()
    for path, priors in recordings:
        for name, spec_text in kinds.items():
            for seed in seeds:
                if parse_corruption(spec_text).empty:
                    source, moved = path, Pool(0.0, 1)
                else:
                    source, moved = corrupted_copy(path, spec_text, seed, workdir / "corrupted.mcap")
                pixels.setdefault(name, Pool()).add(moved.total, moved.count)
                for tracker in trackers:
                    spec = RunSpec(source, tracker, priors=priors if uses_priors(tracker) else None,
                                   particles=particles, seed=seed, frames=f"0:{frames}" if frames else None,
                                   out=workdir / "run.mcap", rerun="none", foxglove=False, save_particles=False,
                                   timings=False, force=True, outliers=outliers)
                    summary = run(spec)
                    total, count = summary.sums.get("aligned_mm", (0.0, 0))
                    errors.setdefault((name, tracker), Pool()).add(total, int(count))
                print(f"[{time.perf_counter() - t0:6.0f} s] {path.name} {name} seed {seed}", file=sys.stderr, flush=True)
    return errors, pixels


def table(errors: dict[tuple[str, str], Pool], pixels: dict[str, Pool], kinds: dict[str, str],
          trackers: list[str]) -> list[str]:
    """The Markdown table: per kind, each tracker's WA error and its ratio to the clean run."""
    clean = next(name for name, text in kinds.items() if parse_corruption(text).empty)
    lines = ["| corruption | spec | keypoint error px | " + " | ".join(trackers) + " |",
             "|---|---|---|" + "---|" * len(trackers)]
    for name, text in kinds.items():
        cells = []
        for tracker in trackers:
            value, base = errors[(name, tracker)].mean, errors[(clean, tracker)].mean
            cells.append(f"{value:.2f}" + ("" if name == clean else f" (x{value / base:.2f})"))
        lines.append(f"| {name} | `{str(parse_corruption(text))}` | {pixels[name].mean:.1f} | " + " | ".join(cells) + " |")
    return lines


def dexycb_recordings(data: Path, cache: Path, limit: int | None) -> tuple[list[Path], Path]:
    """DexYCB subjects 01-07 imported into ``cache`` (once) and priors trained on them (once)."""
    from handreplay.recorder.cli import main as recorder

    folder = cache / "dexycb-train"
    if not any(folder.glob("*.mcap")):
        folder.mkdir(parents=True, exist_ok=True)
        argv = ["import", "joints", str(data / "dexycb-grasps"), "--subject", DEXYCB_TRAIN_SUBJECTS,
                "--object", DEXYCB_OBJECTS, "--noise-px", "1", "--out", str(folder), "--force"]
        print("recorder " + " ".join(argv), file=sys.stderr, flush=True)
        if recorder(argv) != 0:
            raise SystemExit("recorder import joints failed")
    paths = sorted(folder.glob("*.mcap"))
    priors = cache / "dexycb-train-priors.npz"
    if not priors.is_file():
        print(f"replay train ({len(paths)} recordings) -> {priors}", file=sys.stderr, flush=True)
        train(TrainSpec(tuple(paths), priors, force=True))
    return paths[:limit] if limit else paths, priors


def _kind(text: str) -> tuple[str, str]:
    name, sep, spec = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=SPEC, got {text!r}")
    try:
        parse_corruption(spec)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return name, spec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--recordings", nargs="+", type=Path, default=list(SYNTHETIC),
                        help="synthetic training recordings (default synth-s00..s05; bundled priors)")
    parser.add_argument("--kind", action="append", type=_kind, metavar="NAME=SPEC",
                        help="a corruption kind to measure (repeatable; default: the KINDS table; clean is always in)")
    parser.add_argument("--trackers", nargs="+", default=list(TRACKERS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--frames", type=int, default=200, help="frames of each recording (0: all)")
    parser.add_argument("--particles", type=int, default=300)
    parser.add_argument("--dexycb", type=Path, metavar="DATA", help="also DexYCB subjects 01-07 from DATA/dexycb-grasps")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "handreplay-bench-dexycb")
    parser.add_argument("--dexycb-limit", type=int, default=None, help="at most this many DexYCB recordings")
    parser.add_argument("--no-synthetic", action="store_true", help="only the DexYCB recordings of --dexycb")
    parser.add_argument("--no-outlier-gate", action="store_true", help="runs without the keypoint gate (ablation)")
    args = parser.parse_args()
    kinds = {"clean": "none", **dict(args.kind)} if args.kind else dict(KINDS)
    sets = {} if args.no_synthetic else {"synthetic": [(p, BUNDLED_PRIORS) for p in args.recordings]}
    if args.dexycb is not None:
        paths, priors = dexycb_recordings(args.dexycb, args.cache, args.dexycb_limit)
        sets["DexYCB 01-07"] = [(p, priors) for p in paths]
    print(f"# Detector errors: WA error (mm) per corruption x tracker, ratio to clean; seeds {args.seeds}, "
          f"frames 0:{args.frames or 'all'}, {args.particles} particles, "
          f"{'no outlier gate' if args.no_outlier_gate else 'outlier gate'}; load {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        for label, recordings in sets.items():
            t0 = time.perf_counter()
            errors, pixels = measure(recordings, kinds, args.trackers, args.seeds, args.frames or None,
                                     args.particles, Path(tmp), outliers=not args.no_outlier_gate)
            print(f"\n## {label}: {len(recordings)} recordings ({time.perf_counter() - t0:.0f} s)\n")
            print("\n".join(table(errors, pixels, kinds, args.trackers)))


if __name__ == "__main__":
    main()
