"""Benchmark: the outlier gate's widening of unseen keypoints (``GateSettings.unseen_growth``), on training subjects.

How ``unseen_growth`` was chosen (tracking/outliers.py, docs/TRACKERS.md). For each growth g, and without
the gate, every tracker runs on the synthetic training subjects synth-s00..s05 (frames 0:300) and, with
``--dexycb``, on the first sequence of every third (subject, object) pair of DexYCB 01-07 (12 sequences, with
priors trained on 01-07), under the occlusions (``--occlusion``, the keypoints a spec hides are what the
prior must fill in) and the detector errors (``--corrupt``, what the gate is for). Prints, per case, the
wrist-aligned error of the hidden keypoints (occlusions) or of every keypoint (detector errors), mm, pooled
over recordings and seeds, and the gate's rejections (a keypoint's inlier probability below 0.5) on the
occlusions' clean keypoints, where every rejection is false: split by the keypoint's reference, the
estimate (unseen on the last frame) or its own last observation.

    PYTHONPATH=. python benchmarks/bench_gate.py [--growth 0 1 4 16] [--trackers lm pf] \\
        [--dexycb ../shared/data --cache /tmp/hr-dexycb] [--frames 300]

Test subjects (the demo's synth-s100, DexYCB 08-10) are never used here.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_detector_errors import SYNTHETIC, dexycb_recordings  # noqa: E402

import handreplay.tracking.outliers as outliers  # noqa: E402
from handreplay.replay.evaluate import RecordingCache, evaluate_file, pooled  # noqa: E402
from handreplay.replay.pipeline import RunSpec, run  # noqa: E402
from handreplay.tracking.registry import uses_priors  # noqa: E402
from handreplay.tracking.tracker import Observation  # noqa: E402

NO_GATE = -1.0
"""The growth value that stands for a run without the gate (``--no-outlier-gate``)."""


@dataclasses.dataclass
class Rejections:
    """The gate's rejections of visible keypoints, by reference: the last estimate, or the last observation."""

    estimate: int = 0
    estimate_seen: int = 0
    observation: int = 0
    observation_seen: int = 0

    def line(self) -> str:
        return (f"rejected {self.estimate / max(self.estimate_seen, 1):.2%} of {self.estimate_seen} judged against the "
                f"estimate, {self.observation / max(self.observation_seen, 1):.2%} of {self.observation_seen} against "
                "their last observation")


@contextmanager
def gate_growth(growth: float, tally: Rejections | None) -> Iterator[None]:
    """Every gate made inside runs with ``unseen_growth = growth`` (and counts its rejections into ``tally``)."""
    settings, gate = outliers.GateSettings, outliers.KeypointGate.gate

    def counting(self: outliers.KeypointGate, observation: Observation, predicted: np.ndarray) -> Observation:
        trusted = self._trusted.copy() if self._last is not None else np.zeros(21, dtype=bool)
        out = gate(self, observation, predicted)
        if tally is not None:
            vis, rejected = observation.visible, self.gamma_ < 0.5
            tally.estimate += int((rejected & vis & ~trusted).sum())
            tally.estimate_seen += int((vis & ~trusted).sum())
            tally.observation += int((rejected & vis & trusted).sum())
            tally.observation_seen += int((vis & trusted).sum())
        return out

    outliers.GateSettings = lambda **kw: settings(**{"unseen_growth": growth, **kw})  # type: ignore[assignment,misc]
    outliers.KeypointGate.gate = counting  # type: ignore[method-assign]
    try:
        yield
    finally:
        outliers.GateSettings = settings  # type: ignore[misc]
        outliers.KeypointGate.gate = gate  # type: ignore[method-assign]


def measure(recordings: list[tuple[Path, Path | None, str | None]], tracker: str, growth: float, occlusion: str,
            corruption: str, seeds: list[int], workdir: Path, cache: RecordingCache) -> tuple[float, Rejections]:
    """Pooled error (hidden keypoints' WA under an occlusion, else every keypoint's) and the gate's rejections."""
    tally = Rejections()
    rows = []
    with gate_growth(max(growth, 0.0), tally if corruption == "none" else None):
        for path, priors, frames in recordings:
            for seed in seeds:
                out = workdir / "run.mcap"
                run(RunSpec(path, tracker, priors=priors if uses_priors(tracker) else None, particles=300, seed=seed,
                            frames=frames, occlusion=occlusion, corruption=corruption, out=out, rerun="none",
                            foxglove=False, save_particles=False, timings=False, force=True,
                            outliers=growth != NO_GATE))
                rows.append(evaluate_file(out, cache=cache))
    metric = "occ_wa_mpjpe_mm" if occlusion != "none" else "wa_mpjpe_mm"
    return pooled(rows, metric)[0], tally


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--growth", nargs="+", type=float, default=[0.0, 1.0, 4.0, 16.0])
    parser.add_argument("--trackers", nargs="+", default=["lm", "pf"])
    parser.add_argument("--occlusion", nargs="+", default=["drop=0.4", "fingers=0.6:15"])
    parser.add_argument("--corrupt", nargs="+", default=["outliers=0.05:30-80", "outliers=0.1:30-80"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--frames", type=int, default=300, help="frames of each synthetic recording")
    parser.add_argument("--dexycb", type=Path, metavar="DATA", help="also DexYCB subjects 01-07 from DATA/dexycb-grasps")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "handreplay-bench-dexycb")
    parser.add_argument("--no-gate", action="store_true", help="also the runs without the gate")
    args = parser.parse_args()
    sets: dict[str, list[tuple[Path, Path | None, str | None]]] = {
        "synthetic": [(p, None, f"0:{args.frames}") for p in SYNTHETIC]}
    if args.dexycb:
        paths, priors = dexycb_recordings(args.dexycb, args.cache, None)
        firsts: dict[str, Path] = {}
        for p in paths:  # the first sequence of each (subject, object) pair
            firsts.setdefault(p.stem.rsplit("_", 1)[0], p)
        sets["dexycb"] = [(p, priors, None) for p in list(firsts.values())[::3]]
    growths = ([NO_GATE] if args.no_gate else []) + list(args.growth)
    cache, t0 = RecordingCache(), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for tracker in args.trackers:
            print(f"\n{tracker}: mm (hidden keypoints' WA under an occlusion, every keypoint's WA under a detector "
                  "error), pooled over recordings and seeds")
            cases = [(o, "none") for o in args.occlusion] + [("none", c) for c in args.corrupt]
            print("| growth | " + " | ".join(f"{s} {o if c == 'none' else c}" for s in sets for o, c in cases) + " |")
            print("|---" * (1 + len(sets) * len(cases)) + "|")
            for growth in growths:
                cells, notes = [], []
                for name, recordings in sets.items():
                    for occlusion, corruption in cases:
                        error, tally = measure(recordings, tracker, growth, occlusion, corruption, args.seeds,
                                               Path(tmp), cache)
                        cells.append(f"{error:.2f}")
                        if corruption == "none" and growth != NO_GATE:
                            notes.append(f"{name} {occlusion}: {tally.line()}")
                label = "no gate" if growth == NO_GATE else f"{growth:g}"
                print(f"| {label} | " + " | ".join(cells) + " |", flush=True)
                for note in notes:
                    print(f"    g = {label}, {note}", flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
