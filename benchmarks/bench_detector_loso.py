"""Benchmark: detector errors on DexYCB training subjects, leave one subject out (issue 21).

``bench_detector_errors.py --dexycb`` runs the training subjects with priors trained on those same
subjects, where a prior has seen every posture it is asked about; a test subject's postures it has
not. Here each fold holds one of the DexYCB training subjects 01-07 out: priors are trained
(``replay train``, as ``experiments/experiment_data.py`` trains an experiment's: every sequence of the
five objects) on the other six, and every tracker runs on the held-out subject's sequences, clean,
under each detector error (``--kind``, ``RunSpec(corruption=...)`` as ``replay run --corrupt``) and each
occlusion (``--occlusion``). Settings chosen here are chosen on training subjects only.

Prints, per tracker, the wrist-aligned error (mm, pooled over frames, sequences, folds and seeds) and
its ratio to the same tracker's clean error; under an occlusion the occluded keypoints' WA error
(``occ_wa_mpjpe_mm``) and its ratio to the free tracker's. Then the per-sequence comparison of each
prior tracker with its free one (lm / lm-free, pf / pf-free; each sequence's error pooled over its
seeds): the median ratio over sequences, its quartiles, and the share of sequences above x1.2.

``--variant NAME=BASE:KEY=VALUE,...`` adds a tracker for the run (BASE's description with those
settings, ``tracking.catalogue.TrackerInfo``), so that a setting can be compared with the default
without a new tracker name in the catalogue.

    recorder import joints DATA/dexycb-grasps --subject 1,2,3,4,5,6,7 \\
        --object 002_master_chef_can,011_banana,025_mug,037_scissors,040_large_marker --noise-px 1 --out CACHE/train
    PYTHONPATH=. python benchmarks/bench_detector_loso.py --data DATA --cache CACHE [--folds 5 6 7] \\
        [--per-pair 2] [--seeds 0 1] [--trackers lm-free lm] [--kind outliers=outliers=0.05:30-80] \\
        [--occlusion fingers=0.6:10] [--variant lm-x=lm:KEY=VALUE]

(the import is run into ``CACHE/train`` when that folder holds no recording; the priors of each fold are
cached as ``CACHE/loso-SS-priors.npz``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from experiment_grid import first_of_each_pair  # noqa: E402 - the experiments' own pairing of DexYCB names

from handreplay.replay.evaluate import RecordingCache, evaluate_file  # noqa: E402
from handreplay.replay.pipeline import RunSpec, TrainSpec, run, train  # noqa: E402
from handreplay.tracking import catalogue  # noqa: E402
from handreplay.tracking.corruption import parse_corruption  # noqa: E402
from handreplay.tracking.registry import describe, uses_priors  # noqa: E402

DEXYCB_OBJECTS = "002_master_chef_can,011_banana,025_mug,037_scissors,040_large_marker"
SUBJECTS = (1, 2, 3, 4, 5, 6, 7)
"""DexYCB's training subjects (the test subjects 08-10 are never used here)."""
FREE = {"lm": "lm-free", "pf": "pf-free"}
"""Each family's tracker without priors: what a prior tracker is compared with."""


@dataclass
class Cell:
    """Sums and counts of one metric per sequence (over seeds)."""

    per_sequence: dict[str, list[float]] = field(default_factory=dict)

    def add(self, name: str, value: float, count: int) -> None:
        if count:
            cell = self.per_sequence.setdefault(name, [0.0, 0.0])
            cell[0] += value * count
            cell[1] += count

    def pooled(self) -> float:
        total = sum(v[0] for v in self.per_sequence.values())
        count = sum(v[1] for v in self.per_sequence.values())
        return total / count if count else float("nan")

    def means(self) -> dict[str, float]:
        return {k: v[0] / v[1] for k, v in self.per_sequence.items() if v[1]}


def training_recordings(data: Path, cache: Path) -> list[Path]:
    """DexYCB subjects 01-07 (five objects, 1 px noise) imported into ``cache/train`` once."""
    from handreplay.recorder.cli import main as recorder

    folder = cache / "train"
    if not any(folder.glob("*.mcap")):
        folder.mkdir(parents=True, exist_ok=True)
        argv = ["import", "joints", str(data / "dexycb-grasps"), "--subject", ",".join(map(str, SUBJECTS)),
                "--object", DEXYCB_OBJECTS, "--noise-px", "1", "--out", str(folder), "--force", "--jobs", "1"]
        print("recorder " + " ".join(argv), file=sys.stderr, flush=True)
        if recorder(argv) != 0:
            raise SystemExit("recorder import joints failed")
    return sorted(folder.glob("*.mcap"))


def subject_of(path: Path) -> int:
    return int(path.name.split("_", 1)[0].removeprefix("subject-"))


def fold_priors(paths: list[Path], held_out: int, cache: Path) -> Path:
    """Priors trained on every recording but the held-out subject's (cached)."""
    priors = cache / f"loso-{held_out:02d}-priors.npz"
    if not priors.is_file():
        training = [p for p in paths if subject_of(p) != held_out]
        print(f"replay train ({len(training)} recordings, subject {held_out:02d} held out) -> {priors}",
              file=sys.stderr, flush=True)
        train(TrainSpec(tuple(training), priors, force=True))
    return priors


def register_variant(text: str) -> str:
    """``NAME=BASE:KEY=VALUE,...``: BASE's description with the settings, under NAME, for this process."""
    name, _, rest = text.partition("=")
    base, _, settings = rest.partition(":")
    info = describe(base)
    overrides = dict(info.overrides)
    for item in filter(None, settings.split(",")):
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    catalogue.DESCRIPTIONS[name] = catalogue.TrackerInfo(name, info.family, info.uses_priors,
                                                         f"{base} with {settings}", overrides)
    return name


def free_of(tracker: str) -> str:
    return FREE[describe(tracker).family]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the folder holding dexycb-grasps/")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "handreplay-bench-loso")
    parser.add_argument("--folds", nargs="+", type=int, default=list(SUBJECTS), help="held-out subjects (01-07)")
    parser.add_argument("--per-pair", type=int, default=0, help="sequences of each held-out (subject, object) pair "
                                                                 "(0: all)")
    parser.add_argument("--trackers", nargs="+", default=["lm-free", "lm"])
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=BASE:KEY=VALUE,...")
    parser.add_argument("--kind", nargs="*", default=["outliers=0.05:30-80"], help="detector error specs")
    parser.add_argument("--occlusion", nargs="*", default=[], help="occlusion specs (hidden keypoints' error)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--particles", type=int, default=300)
    parser.add_argument("--no-clean", action="store_true", help="leave the clean runs out (only with no --kind)")
    args = parser.parse_args()
    if args.no_clean and args.kind:
        raise SystemExit("--no-clean: the detector errors' ratios need the clean runs (give --kind with no spec)")
    if any(f not in SUBJECTS for f in args.folds):
        raise SystemExit(f"--folds: training subjects only ({SUBJECTS})")
    trackers = list(args.trackers) + [register_variant(v) for v in args.variant]
    for tracker in list(trackers):
        if uses_priors(tracker) and free_of(tracker) not in trackers:
            trackers.insert(0, free_of(tracker))
    for spec in args.kind:
        parse_corruption(spec)
    cases = ([] if args.no_clean else [("clean", "none", "none")]) + [(k, "none", k) for k in args.kind] + \
        [(o, o, "none") for o in args.occlusion]
    paths = training_recordings(args.data, args.cache)
    cells: dict[tuple[str, str], Cell] = {}
    cache, t0 = RecordingCache(), time.perf_counter()
    n_sequences = 0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.mcap"
        for held_out in args.folds:
            priors = fold_priors(paths, held_out, args.cache)
            recordings = first_of_each_pair([p for p in paths if subject_of(p) == held_out], args.per_pair or None)
            n_sequences += len(recordings)
            for path in recordings:
                for case, occlusion, corruption in cases:
                    metric = "wa_mpjpe_mm" if occlusion == "none" else "occ_wa_mpjpe_mm"
                    for tracker in trackers:
                        for seed in args.seeds:
                            run(RunSpec(path, tracker, priors=priors if uses_priors(tracker) else None,
                                        particles=args.particles, seed=seed, occlusion=occlusion,
                                        corruption=corruption, out=out, rerun="none", foxglove=False,
                                        save_particles=False, timings=False, force=True))
                            row = evaluate_file(out, cache=cache)
                            cells.setdefault((case, tracker), Cell()).add(path.name, row.values[metric],
                                                                          row.counts.get(metric, 0))
                print(f"[{time.perf_counter() - t0:6.0f} s] fold {held_out:02d} {path.name}", file=sys.stderr,
                      flush=True)
    print(f"# Leave one subject out, DexYCB folds {args.folds} ({n_sequences} sequences, "
          f"{args.per_pair or 'all'} a pair), seeds {args.seeds}, {args.particles} particles\n")
    print("WA mm pooled (x clean); under an occlusion the occluded keypoints' WA mm (x the free tracker's)\n")
    print("| case | " + " | ".join(trackers) + " |")
    print("|---|" + "---|" * len(trackers))
    for case, occlusion, _ in cases:
        row = []
        for tracker in trackers:
            value = cells[(case, tracker)].pooled()
            if case == "clean":
                row.append(f"{value:.2f}")
            elif occlusion != "none":
                row.append(f"{value:.2f} (x{value / cells[(case, free_of(tracker))].pooled():.3f})")
            else:
                row.append(f"{value:.2f} (x{value / cells[('clean', tracker)].pooled():.3f})")
        print(f"| {case} | " + " | ".join(row) + " |")
    print("\nPer sequence: prior tracker / free tracker, median [quartiles], share of sequences above x1.2\n")
    print("| case | " + " | ".join(t for t in trackers if uses_priors(t)) + " |")
    print("|---|" + "---|" * sum(uses_priors(t) for t in trackers))
    for case, _, _ in cases:
        row = []
        for tracker in trackers:
            if not uses_priors(tracker):
                continue
            mine, free = cells[(case, tracker)].means(), cells[(case, free_of(tracker))].means()
            ratio = np.array([mine[k] / free[k] for k in sorted(mine) if k in free])
            q1, med, q3 = np.percentile(ratio, [25, 50, 75])
            row.append(f"x{med:.3f} [{q1:.2f}, {q3:.2f}], {np.mean(ratio > 1.2):.0%}")
        print(f"| {case} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
