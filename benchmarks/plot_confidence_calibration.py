"""Plot confidence calibrations (``replay calibrate``): the learnt curve confidence -> inlier probability, and
the training pairs' own inlier share in confidence bins, one panel a calibration file.

    PYTHONPATH=. python benchmarks/plot_confidence_calibration.py TRAINING... --calibration NAME=FILE ... --out PNG

The pairs are drawn again from the training recordings under each file's own corruption spec and seed
(``replay.calibration.recording_pairs``), so the points are what the curve was fitted to (each subject weighing
the same, as in the fit); the bars below show how many keypoints each bin holds.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from handreplay.formats.calibration_file import load_calibration
from handreplay.replay.calibration import recording_pairs
from handreplay.replay.pipeline import expand_mcaps
from handreplay.tracking.corruption import parse_corruption

BINS = 20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recordings", nargs="+", type=Path, help="the training recordings the files were learnt on")
    parser.add_argument("--calibration", action="append", required=True, metavar="NAME=FILE")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    paths = expand_mcaps(args.recordings)
    named = [item.partition("=")[::2] for item in args.calibration]
    fig, axes = plt.subplots(2, len(named), figsize=(4.2 * len(named), 4.6), squeeze=False,
                             gridspec_kw={"height_ratios": [3, 1]}, sharex=True)
    for k, (name, file_name) in enumerate(named):
        file = load_calibration(file_name)
        cal = file.calibration
        spec = parse_corruption(file.corruption["spec"] if file.corruption else "none")
        pairs = [recording_pairs(p, spec, file.seed) for p in paths]
        conf = np.concatenate([p.confidence for p in pairs])
        inlier = np.concatenate([p.error_px for p in pairs]) < cal.threshold_px_
        subjects = np.concatenate([np.full(p.confidence.size, p.subject) for p in pairs])
        _, group, counts = np.unique(subjects, return_inverse=True, return_counts=True)
        w = 1.0 / counts[group]
        edges = np.linspace(0, 1, BINS + 1)
        at = np.clip(np.digitize(conf, edges) - 1, 0, BINS - 1)
        weight = np.bincount(at, weights=w, minlength=BINS)
        share = np.bincount(at, weights=w * inlier, minlength=BINS) / np.where(weight > 0, weight, 1)
        centres = 0.5 * (edges[1:] + edges[:-1])
        top, bottom = axes[0, k], axes[1, k]
        grid = np.linspace(0.0005, 1, 1000)
        top.plot(grid, cal.transform(grid), color="C0", lw=2, label="calibrated confidence p(c)")
        top.plot(centres[weight > 0], share[weight > 0], "o", color="C1", ms=4, label="training inlier share (bin)")
        top.plot([0, 1], [0, 1], ":", color="grey", lw=1, label="identity (c taken as given)")
        top.set_ylim(-0.02, 1.02)
        top.set_title(f"{name}\n{spec}", fontsize=8)
        top.set_ylabel(f"P(error < {cal.threshold_px_:.1f} px)" if k == 0 else "")
        if k == 0:
            top.legend(fontsize=7, loc="lower right")
        bottom.bar(centres, np.bincount(at, minlength=BINS), width=1 / BINS, color="C2")
        bottom.set_xlabel("detector confidence c")
        bottom.set_ylabel("keypoints" if k == 0 else "")
    fig.suptitle(f"Confidence calibration on {len(paths)} training recordings "
                 f"({len({p.subject for p in pairs})} subjects)", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
