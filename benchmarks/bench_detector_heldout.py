"""Benchmark: detector-like errors on held-out recordings, with bootstrap intervals over sequences.

The report side of ``bench_detector_errors.py`` (which works on training subjects, where settings
are chosen): nothing here chooses a setting. Per recording, corruption kind (``KINDS``), tracker and
seed, one run through the run API (``RunSpec(corruption=...)``, as ``replay run --corrupt`` does);
prints per kind x tracker the wrist-aligned error (mm, pooled over frames, recordings and seeds),
its ratio to the same tracker's clean error with a 95 % bootstrap interval over recordings, and
the lost-track recoveries summed over runs.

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
from pathlib import Path

import numpy as np

from handreplay.replay.pipeline import RunSpec, run
from handreplay.tracking.registry import DEFAULT_PARTICLES, uses_priors

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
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
    args = parser.parse_args()
    recordings = first_of_each_pair(args.recordings, 1) if args.first_of_pair else list(args.recordings)
    gate = not args.no_outlier_gate
    sums: dict[tuple[str, str], dict[str, list[float]]] = {}
    recoveries: dict[tuple[str, str], int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for path in recordings:
            for name, spec_text in KINDS.items():
                for tracker in args.trackers:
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
    print("| kind | " + " | ".join(args.trackers) + " |")
    print("|---|" + "---|" * len(args.trackers))
    for name in KINDS:
        cells = []
        for tracker in args.trackers:
            mm, ratio, lo, hi = ratio_interval(sums[("clean", tracker)], sums[(name, tracker)], rng)
            rec = recoveries[(name, tracker)]
            interval = "" if name == "clean" else f" (x{ratio:.2f} [{lo:.2f}, {hi:.2f}])"
            cells.append(f"{mm:.2f}{interval}, {rec} rec.")
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
