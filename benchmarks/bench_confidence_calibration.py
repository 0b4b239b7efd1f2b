"""Benchmark: runs on corrupted keypoints with and without a confidence calibration (``--confidence-calibration``).

Per detector error model ``NAME=SPEC`` (``--spec``, repeatable) with its calibration file ``NAME=FILE``
(``--calibration``: learnt with ``replay calibrate TRAINING --corrupt SPEC`` on training subjects only), per
recording, tracker and seed, two runs through the run API: the corrupted keypoints as the detector reports
them, and the same with the calibration. Prints per spec x tracker the wrist-aligned error (mm; per
recording pooled over its frames and the seeds, then the mean over recordings with their standard
deviation), the calibrated over the uncalibrated error (pooled, with a 95 % bootstrap interval over
recordings), the share of recordings the calibration helps and the lost-track recoveries; ``--clean`` adds
the clean runs for reference. ``--json FILE`` writes every run's figures.

DexYCB test subjects (the first sequence of each subject-object pair):

    recorder import joints DATA/dexycb-grasps --subject 8,9,10 \\
        --object 002_master_chef_can,011_banana,025_mug,037_scissors,040_large_marker --noise-px 1 --out /tmp/dex-test
    replay calibrate DEXYCB_TRAIN_01_07 --corrupt SPEC --out cal.npz
    PYTHONPATH=. python benchmarks/bench_confidence_calibration.py /tmp/dex-test/*.mcap --first-of-pair \\
        --priors PRIORS_01_07.npz --spec mixed=SPEC --calibration mixed=cal.npz
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from handreplay.replay.pipeline import RunSpec, run
from handreplay.tracking.registry import uses_priors

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from experiment_grid import first_of_each_pair  # noqa: E402 - the experiments' own pairing of DexYCB names


def _named(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name or not value:
            raise SystemExit(f"{what} {item!r}: expected NAME=VALUE")
        out[name] = value
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recordings", nargs="+", type=Path)
    parser.add_argument("--first-of-pair", action="store_true", help="only the first sequence of each subject-object pair")
    parser.add_argument("--priors", type=Path, help="action priors for pf and lm (default: the bundled ones)")
    parser.add_argument("--trackers", nargs="+", default=["lm-free", "lm"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--spec", action="append", default=[], metavar="NAME=SPEC", help="a detector error model")
    parser.add_argument("--calibration", action="append", default=[], metavar="NAME=FILE",
                        help="the calibration file of spec NAME")
    parser.add_argument("--clean", action="store_true", help="also the clean runs (no corruption, no calibration)")
    parser.add_argument("--json", type=Path, help="write every run's figures here")
    args = parser.parse_args()
    specs, files = _named(args.spec, "--spec"), _named(args.calibration, "--calibration")
    if set(specs) != set(files):
        raise SystemExit("give one --calibration NAME=FILE for every --spec NAME=SPEC")
    recordings = first_of_each_pair(args.recordings, 1) if args.first_of_pair else list(args.recordings)
    cases: list[tuple[str, str, Path | None]] = [("clean", "none", None)] if args.clean else []
    for name, text in specs.items():
        cases += [(name, text, None), (name, text, Path(files[name]))]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in recordings:
            for name, text, calibration in cases:
                for tracker in args.trackers:
                    for seed in args.seeds:
                        summary = run(RunSpec(path, tracker, priors=args.priors if uses_priors(tracker) else None,
                                              seed=seed, corruption=text, confidence_calibration=calibration,
                                              out=Path(tmp) / "run.mcap", rerun="none", foxglove=False,
                                              save_particles=False, timings=False, force=True))
                        total, count = summary.sums["aligned_mm"]
                        rows.append({"recording": path.name, "case": name, "spec": text,
                                     "calibrated": calibration is not None, "tracker": tracker, "seed": seed,
                                     "wa_sum_mm": total, "wa_count": count, "recoveries": summary.recoveries})
            print(f"{path.name} done", file=sys.stderr, flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    report(rows, [r.name for r in recordings], args.seeds)


def per_recording(rows: list[dict], case: str, calibrated: bool, tracker: str, names: list[str]) -> np.ndarray:
    """(n_recordings, 2) WA sums and counts, pooled over seeds."""
    out = np.zeros((len(names), 2))
    for r in rows:
        if r["case"] == case and r["calibrated"] == calibrated and r["tracker"] == tracker:
            i = names.index(r["recording"])
            out[i] += (r["wa_sum_mm"], r["wa_count"])
    return out


def report(rows: list[dict], names: list[str], seeds: list[int]) -> None:
    rng = np.random.default_rng(0)
    trackers = sorted({r["tracker"] for r in rows}, key=lambda t: (uses_priors(t), t))
    cases = list(dict.fromkeys(r["case"] for r in rows))
    print(f"# {len(names)} recordings, seeds {seeds}; WA mm: mean over recordings +- std over recordings "
          "(each pooled over its frames and seeds); calibrated / not: pooled ratio [95 % bootstrap over "
          "recordings], share of recordings better; recoveries over all runs\n")
    print("| case | tracker | uncalibrated | calibrated | ratio | better | recoveries (unc. / cal.) |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for case in cases:
        for tracker in trackers:
            plain = per_recording(rows, case, False, tracker, names)
            rec = {c: sum(r["recoveries"] for r in rows if r["case"] == case and r["tracker"] == tracker
                          and r["calibrated"] == c) for c in (False, True)}
            m0 = plain[:, 0] / plain[:, 1]
            if case == "clean":
                print(f"| {case} | {tracker} | {m0.mean():.2f} +- {m0.std(ddof=1):.2f} | - | - | - | {rec[False]} |")
                continue
            cal = per_recording(rows, case, True, tracker, names)
            m1 = cal[:, 0] / cal[:, 1]
            ratio = (cal[:, 0].sum() / cal[:, 1].sum()) / (plain[:, 0].sum() / plain[:, 1].sum())
            boot = []
            for _ in range(2000):
                i = rng.integers(0, len(names), len(names))
                boot.append((cal[i, 0].sum() / cal[i, 1].sum()) / (plain[i, 0].sum() / plain[i, 1].sum()))
            lo, hi = np.percentile(boot, [2.5, 97.5])
            print(f"| {case} | {tracker} | {m0.mean():.2f} +- {m0.std(ddof=1):.2f} | {m1.mean():.2f} +- "
                  f"{m1.std(ddof=1):.2f} | x{ratio:.3f} [{lo:.3f}, {hi:.3f}] | {np.mean(m1 < m0):.0%} | "
                  f"{rec[False]} / {rec[True]} |")


if __name__ == "__main__":
    main()
