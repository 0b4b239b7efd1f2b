"""Benchmark: detector-like errors on held-out recordings, with bootstrap intervals over sequences.

The report side of ``bench_detector_errors.py`` (which works on training subjects, where settings
are chosen): nothing here chooses a setting. Per recording, corruption kind (``KINDS``), tracker and
seed, one run through the run API (``RunSpec(corruption=...)``, as ``replay run --corrupt`` does);
prints per kind x tracker the wrist-aligned error (mm, pooled over frames, recordings and seeds),
its ratio to the same tracker's clean error with a 95 % bootstrap interval over recordings, and
the lost-track recoveries summed over runs; then per recording each prior tracker's error over its
free tracker's (median, quartiles and the share above x1.2 over recordings). ``--kinds`` runs a subset
of ``KINDS``; ``--occlusion SPEC`` adds the occluded keypoints' WA error under that occlusion (clean
keypoints), against the free tracker's; ``--variant NAME=BASE:KEY=VALUE,...`` adds a tracker with other
settings (``bench_detector_loso.register_variant``), e.g. an ablation.

DexYCB test subjects (the first sequence of each subject-object pair, the issue's protocol) need the
recordings and priors trained on subjects 01-07:

    recorder import joints DATA/dexycb-grasps --subject 8,9,10 \\
        --object 002_master_chef_can,011_banana,025_mug,037_scissors,040_large_marker --noise-px 1 --out /tmp/dex-test
    PYTHONPATH=. python benchmarks/bench_detector_heldout.py /tmp/dex-test/*.mcap --first-of-pair \\
        --priors PRIORS_01_07.npz [--no-outlier-gate] [--seeds 0 1]

(``bench_detector_errors.py --dexycb DATA`` trains such priors into its cache). The bundled demo (a
held-out synthetic subject, the bundled priors): ``bench_detector_heldout.py recordings/demo.mcap
--frames 0:400``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handreplay.replay.evaluate import RecordingCache, evaluate_file
from handreplay.replay.pipeline import RunSpec, run
from handreplay.tracking.registry import DEFAULT_PARTICLES, uses_priors

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_detector_loso import free_of, register_variant  # noqa: E402
from experiment_grid import first_of_each_pair  # noqa: E402 - the experiments' own pairing of DexYCB names

KINDS = {
    "clean": "none",
    "5 % outliers": "outliers=0.05:30-80",
    "10 % outliers": "outliers=0.1:30-80",
    "tip swaps": "swap=0.1:tips:index-middle",
    "jitter 3 px": "jitter=3:5",
}


def ratio_interval(clean: dict[str, list[float]], kind: dict[str, list[float]], rng: np.random.Generator,
                   n_boot: int = 2000) -> tuple[float, float, float, float]:
    """(pooled error, ratio to clean, 2.5 and 97.5 percentiles of the ratio, resampling recordings)."""
    names = sorted(clean)
    c = np.array([clean[n] for n in names])
    k = np.array([kind[n] for n in names])
    ratio = (k[:, 0].sum() / k[:, 1].sum()) / (c[:, 0].sum() / c[:, 1].sum())
    boot = []
    for _ in range(n_boot):
        i = rng.integers(0, len(names), len(names))
        boot.append((k[i, 0].sum() / k[i, 1].sum()) / (c[i, 0].sum() / c[i, 1].sum()))
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(k[:, 0].sum() / k[:, 1].sum()), float(ratio), float(lo), float(hi)


def print_table(rows: list[str], columns: list[str], cell: Callable[[str, str], str]) -> None:
    """A Markdown table: one row a kind, one column a tracker, ``cell(kind, tracker)`` in each."""
    print("| kind | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    for name in rows:
        print(f"| {name} | " + " | ".join(cell(name, column) for column in columns) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recordings", nargs="+", type=Path)
    parser.add_argument("--first-of-pair", action="store_true", help="only the first sequence of each subject-object pair")
    parser.add_argument("--priors", type=Path, help="action priors for pf and lm (default: the bundled ones)")
    parser.add_argument("--trackers", nargs="+", default=["lm-free", "lm", "pf-free", "pf"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--frames", help="A:B of each recording (default: all)")
    parser.add_argument("--particles", type=int, default=DEFAULT_PARTICLES, help="pf particles (default: replay run's)")
    parser.add_argument("--no-outlier-gate", action="store_true", help="runs without the keypoint gate (ablation)")
    parser.add_argument("--kinds", nargs="+", choices=list(KINDS), default=list(KINDS), metavar="KIND",
                        help=f"the detector errors to run (default all: {', '.join(KINDS)}; clean always)")
    parser.add_argument("--occlusion", nargs="*", default=[],
                        help="occlusion specs: the occluded keypoints' WA error, against the free tracker's")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=BASE:KEY=VALUE,...",
                        help="a tracker with other settings (bench_detector_loso.py's --variant)")
    args = parser.parse_args()
    kinds = {name: KINDS[name] for name in KINDS if name == "clean" or name in args.kinds}
    trackers = list(args.trackers) + [register_variant(v) for v in args.variant]
    recordings = first_of_each_pair(args.recordings, 1) if args.first_of_pair else list(args.recordings)
    gate = not args.no_outlier_gate
    sums: dict[tuple[str, str], dict[str, list[float]]] = {}
    recoveries: dict[tuple[str, str], int] = {}
    hidden: dict[tuple[str, str], list[float]] = {}
    cache = RecordingCache()
    with tempfile.TemporaryDirectory() as tmp:
        for path in recordings:
            for occlusion in args.occlusion:
                for tracker in trackers:
                    for seed in args.seeds:
                        out = Path(tmp) / "run.mcap"
                        run(RunSpec(path, tracker, priors=args.priors if uses_priors(tracker) else None,
                                    particles=args.particles, seed=seed, frames=args.frames, occlusion=occlusion,
                                    out=out, rerun="none", foxglove=False, save_particles=False, timings=False,
                                    force=True, outliers=gate))
                        row = evaluate_file(out, cache=cache)
                        n = row.counts.get("occ_wa_mpjpe_mm", 0)
                        cell = hidden.setdefault((occlusion, tracker), [0.0, 0.0])
                        cell[0] += row.values["occ_wa_mpjpe_mm"] * n if n else 0.0
                        cell[1] += n
            for name, spec_text in kinds.items():
                for tracker in trackers:
                    for seed in args.seeds:
                        spec = RunSpec(path, tracker, priors=args.priors if uses_priors(tracker) else None,
                                       particles=args.particles, seed=seed, frames=args.frames, corruption=spec_text,
                                       out=Path(tmp) / "run.mcap", rerun="none", foxglove=False, save_particles=False,
                                       timings=False, force=True, outliers=gate)
                        summary = run(spec)
                        total, count = summary.sums["aligned_mm"]
                        cell = sums.setdefault((name, tracker), {}).setdefault(path.name, [0.0, 0.0])
                        cell[0] += total
                        cell[1] += count
                        recoveries[(name, tracker)] = recoveries.get((name, tracker), 0) + summary.recoveries
            print(f"{path.name} done", file=sys.stderr, flush=True)
    rng = np.random.default_rng(0)
    print(f"# {len(recordings)} recordings, seeds {args.seeds}, frames {args.frames or 'all'}, "
          f"{'outlier gate' if gate else 'no outlier gate'}; WA mm (x clean [95 % bootstrap over recordings]), "
          "recoveries over all runs\n")

    def pooled_cell(name: str, tracker: str) -> str:
        mm, ratio, lo, hi = ratio_interval(sums[("clean", tracker)], sums[(name, tracker)], rng)
        interval = "" if name == "clean" else f" (x{ratio:.2f} [{lo:.2f}, {hi:.2f}])"
        return f"{mm:.2f}{interval}, {recoveries[(name, tracker)]} rec."

    def per_recording_cell(name: str, tracker: str) -> str:
        mine, free = sums[(name, tracker)], sums[(name, free_of(tracker))]
        ratio = np.array([(mine[k][0] / mine[k][1]) / (free[k][0] / free[k][1]) for k in sorted(mine)])
        q1, med, q3 = np.percentile(ratio, [25, 50, 75])
        return f"x{med:.3f} [{q1:.2f}, {q3:.2f}], {np.mean(ratio > 1.2):.0%}"

    print_table(list(kinds), trackers, pooled_cell)
    priored = [t for t in trackers if uses_priors(t) and free_of(t) in trackers]
    if priored:
        print("\nPer recording (pooled over seeds): prior tracker / its free tracker, median [quartiles], share above "
              "x1.2\n")
        print_table(list(kinds), priored, per_recording_cell)
    if args.occlusion:
        print()
    for occlusion in args.occlusion:
        cells = []
        for tracker in trackers:
            total, count = hidden[(occlusion, tracker)]
            free_total, free_count = hidden.get((occlusion, free_of(tracker)), (float("nan"), 1.0))
            mm = total / count if count else float("nan")
            versus = "" if free_of(tracker) == tracker or not free_count else \
                f" (x{mm / (free_total / free_count):.3f} {free_of(tracker)})"
            cells.append(f"{mm:.2f}{versus}")
        print(f"| `{occlusion}`, occluded keypoints | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
