"""Benchmark: trackers fusing one camera against two, with the recording's and the estimated hand shape.

Per recording set (the synthetic held-out demo subject in two views, DexYCB test subjects in two
views), tracker, number of fused cameras (``RunSpec.cameras``, as ``replay run --cameras``) and shape
source (``--shape recording`` / ``estimate``), one run through the run API; then the same two-view
runs with a finger hidden in camera 1 only (``--occlude cam1:finger=...``). Prints per case the
wrist-aligned error (WA) and the absolute MPJPE (mm, pooled over frames and recordings), the time
per frame (the runs' own tracking time, ``Summary.compute_seconds``), and the issue's ratios:

- 2 views, estimated shape: WA against the true (recording's) shape's        target <= 1.15
- 2 views: absolute MPJPE against WA                                         target <= 1.5
- a finger hidden in one of two views: WA against the unoccluded two views   target <= 1.2
- time per frame, 2 views against 1                                         target <= 1.6 lm, 1.8 pf

The time ratio comes from a pass of its own on the set's first recording with the true shape: one
and two views alternately, ``--repeats`` times each, the fastest of each (the machine's load moves
between runs; the fastest run is the one least disturbed). Inputs (made the way ``recordings/demo.mcap`` was, docs/DATASETS.md):

    recorder synth --preset demo --cameras 2 --out /tmp/demo2.mcap
    recorder import joints DATA/dexycb-grasps --subject 8,9,10 --cameras 2 --noise-px 1 \\
        --object 002_master_chef_can,011_banana,025_mug,037_scissors,040_large_marker --out /tmp/dex2
    PYTHONPATH=. python benchmarks/bench_views.py --demo /tmp/demo2.mcap --frames 0:400 \\
        --dexycb /tmp/dex2 --dexycb-priors PRIORS_01_07.npz

(the DexYCB runs need priors trained on subjects 01-07, e.g. ``bench_detector_errors.py --dexycb``'s).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from handreplay.replay.pipeline import RunSpec, run

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from experiment_grid import first_of_each_pair  # noqa: E402 - the experiments' own pairing of DexYCB names

ROOT = Path(__file__).resolve().parents[1]
HIDDEN_FINGER = "index"
COST_TARGETS = {"lm": 1.6, "pf": 1.8}


@dataclass
class Pooled:
    """Sums over a case's runs: frames, errors (mm x frames), tracking seconds."""

    frames: int = 0
    wa: float = 0.0
    mpjpe: float = 0.0
    seconds: float = 0.0
    recoveries: int = 0
    lengths: list[float] = field(default_factory=list)

    def add(self, summary: dict, seconds: float) -> None:
        n = int(summary["frames"])
        self.frames += n
        self.wa += n * float(summary["mean_wrist_aligned_error_mm"])
        self.mpjpe += n * float(summary["mean_error_mm"])
        self.seconds += seconds
        self.recoveries += int(summary["recoveries"])
        if summary.get("shape"):
            self.lengths.append(float(summary["shape"]["hand_length_mm"]))

    @property
    def mean_wa(self) -> float:
        return self.wa / max(self.frames, 1)

    @property
    def mean_mpjpe(self) -> float:
        return self.mpjpe / max(self.frames, 1)

    @property
    def ms_per_frame(self) -> float:
        return 1000.0 * self.seconds / max(self.frames, 1)


def one_run(path: Path, tracker: str, priors: Path, cameras: int, shape: str, frames: str | None,
            occlusion: str, out: Path) -> tuple[dict, float]:
    spec = RunSpec(recording=path, tracker=tracker, priors=priors, cameras=cameras, shape=shape,
                   shape_model=ROOT / "recordings/shape_model.npz" if shape == "estimate" else None,
                   frames=frames, occlusion=occlusion, out=out, rerun="none", foxglove=False, force=True)
    summary = run(spec)
    return summary.to_dict(), summary.compute_seconds


def timing(path: Path, tracker: str, priors: Path, frames: str | None, repeats: int, out: Path) -> dict[int, float]:
    """Fastest ms/frame of one and of two views, run alternately ``repeats`` times each (true shape, no occlusion)."""
    best = {1: float("inf"), 2: float("inf")}
    for _ in range(repeats):
        for cameras in (1, 2):
            summary, seconds = one_run(path, tracker, priors, cameras, "recording", frames, "none", out)
            best[cameras] = min(best[cameras], 1000.0 * seconds / max(int(summary["frames"]), 1))
    return best


def bench(name: str, paths: list[Path], priors: Path, trackers: list[str], frames: str | None,
          repeats: int = 3) -> None:
    cases: dict[tuple[str, int, str, bool], Pooled] = {}
    # a finger hidden from camera 1 for the whole run (frames beyond a recording's end hide nothing)
    occluded = f"cam1:finger={HIDDEN_FINGER}@0-10000000"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.mcap"
        times = {tracker: timing(paths[0], tracker, priors, frames, repeats, out) for tracker in trackers}
        for path in paths:
            for tracker in trackers:
                for shape in ("recording", "estimate"):
                    for cameras in (1, 2):  # back to back: the cost ratio under the same load
                        summary, seconds = one_run(path, tracker, priors, cameras, shape, frames, "none", out)
                        cases.setdefault((tracker, cameras, shape, False), Pooled()).add(summary, seconds)
                    summary, seconds = one_run(path, tracker, priors, 2, shape, frames, occluded, out)
                    cases.setdefault((tracker, 2, shape, True), Pooled()).add(summary, seconds)
    print(f"\n## {name}: {len(paths)} recording(s), frames {frames or 'all'}", flush=True)
    print(f"{'tracker':8} {'views':>5} {'shape':10} {'occluded':>8} {'frames':>6} {'WA mm':>7} {'MPJPE mm':>8} "
          f"{'ms/frame':>8} {'recov':>5} {'length mm':>9}")
    for (tracker, cameras, shape, occ), p in sorted(cases.items()):
        length = f"{sum(p.lengths) / len(p.lengths):.1f}" if p.lengths else "-"
        print(f"{tracker:8} {cameras:>5} {shape:10} {('cam1 ' + HIDDEN_FINGER) if occ else '-':>8} {p.frames:>6} "
              f"{p.mean_wa:7.2f} {p.mean_mpjpe:8.2f} {p.ms_per_frame:8.2f} {p.recoveries:>5} {length:>9}")
    print("ratios (target):")
    for tracker in trackers:
        family = "pf" if tracker.startswith("pf") else "lm"
        rec2, est2 = cases[(tracker, 2, "recording", False)], cases[(tracker, 2, "estimate", False)]
        rec1, est1 = cases[(tracker, 1, "recording", False)], cases[(tracker, 1, "estimate", False)]
        occ2 = cases[(tracker, 2, "recording", True)]
        cost = times[tracker][2] / times[tracker][1]
        for label, value, target in (
            ("2 views, estimate WA / recording WA", est2.mean_wa / rec2.mean_wa, 1.15),
            ("1 view,  estimate WA / recording WA", est1.mean_wa / rec1.mean_wa, None),
            ("2 views, recording MPJPE / WA", rec2.mean_mpjpe / rec2.mean_wa, 1.5),
            ("2 views, estimate MPJPE / WA", est2.mean_mpjpe / est2.mean_wa, 1.5),
            ("1 view,  recording MPJPE / WA", rec1.mean_mpjpe / rec1.mean_wa, None),
            (f"2 views, {HIDDEN_FINGER} hidden in cam1 WA / unoccluded", occ2.mean_wa / rec2.mean_wa, 1.2),
            (f"time per frame, 2 views / 1 view ({times[tracker][1]:.2f} ms 1 view)", cost, COST_TARGETS[family]),
        ):
            verdict = "" if target is None else ("  met" if value <= target else "  MISSED") + f" (<= {target})"
            print(f"  {tracker:8} {label:52} {value:6.3f}{verdict}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demo", type=Path, help="the demo subject in two views (recorder synth --preset demo --cameras 2)")
    parser.add_argument("--frames", help="A:B of the demo (default: all)")
    parser.add_argument("--dexycb", type=Path, help="folder of DexYCB test recordings imported with --cameras 2")
    parser.add_argument("--dexycb-priors", type=Path, help="priors trained on DexYCB subjects 01-07")
    parser.add_argument("--priors", type=Path, default=ROOT / "recordings/priors.npz", help="the demo's priors")
    parser.add_argument("--trackers", nargs="+", default=["lm", "pf"])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each view count in the timing pass")
    args = parser.parse_args()
    if args.demo is None and args.dexycb is None:
        parser.error("give --demo and/or --dexycb")
    if args.demo is not None:
        bench("synthetic demo subject", [args.demo], args.priors, args.trackers, args.frames, args.repeats)
    if args.dexycb is not None:
        if args.dexycb_priors is None:
            parser.error("--dexycb needs --dexycb-priors")
        paths = first_of_each_pair(sorted(args.dexycb.glob("*.mcap")), 1)
        bench("DexYCB subjects 08-10, first sequence of each subject-object pair", paths, args.dexycb_priors,
              args.trackers, None, args.repeats)


if __name__ == "__main__":
    main()
