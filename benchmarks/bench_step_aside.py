"""Benchmark: priors that step aside (issue 21, item 3), each part on and off.

Runs trackers over recordings as ``replay run`` does (the recording's true shape, lost-track recovery
with the bundled shape model's finger prior, the occlusion mask of the seed, a start on the first frame
of the range that shows a hand) and prints, per recording set x variant x tracker x occlusion, the
wrist-aligned (WA) error pooled over frames (mm), the occluded keypoints' WA error, the mean of the
per-run WA errors with their spread (min-max over runs: sequences and seeds), recoveries per 100
frames and lost runs (WA above 30 mm for 10 frames, docs/METRICS.md), with each tracker's change
against its free variant (lm against lm-free, pf against pf-free) under the same masks.

The variants switch each part of the change on and off:

- ``step_aside``: the learnt prior's filter widens its marginal where the fit's posture lies beyond
  it (``tracking.prior_fusion``, ``LMSettings.step_aside``); ``inf``: never (the old filter);
- ``broad_weight``: the recovery's finger prior is a mixture with a broad component over the
  joint-limit box (``tracking.finger_prior``); 0: the grasp Gaussian alone (the old prior);
- ``posture_margin``: how much worse a refitted finger posture may fit the keypoints and still
  replace an implausible one because it is likelier (``tracking.track_recovery``); 0.2 was the old;
- ``anatomy``: 1 (the default) doubts the fingers ``tracking.finger_anatomy`` finds anatomically odd and
  those beyond the finger prior's training quantile while the grasps explain the hand (``implausible="aside"``),
  0 those beyond the quantile on every frame (the test before issue 21).

A set is ``NAME=PRIORS:RECORDING[,RECORDING...][@A:B]`` (frames A..B-1 of each recording; the priors
are those the pf and lm trackers use). A variant is ``NAME=KEY:VALUE[,KEY:VALUE...]``. Settings are
to be chosen on training subjects only: synthetic training subjects with priors trained without
them, DexYCB subjects 01-07 with priors trained without the evaluated one, STB frames 0-299.

    PYTHONPATH=. python benchmarks/bench_step_aside.py \\
        --set stb=dexycb-priors.npz:stb.mcap@0:300 --trackers lm,lm-free --occlude none --occlude drop=0.4 \\
        --seeds 0 1 --variant old=step_aside:inf,broad_weight:0,posture_margin:0.2,anatomy:0 --variant new=
"""

from __future__ import annotations

import argparse
import copy
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording_io import read_recording
from handreplay.formats.shape_file import load_shape_model
from handreplay.replay.runner import rngs, run_mask
from handreplay.tracking.keypoint_fit import MIN_START_KEYPOINTS
from handreplay.tracking.metrics import lost_frames, wrist_aligned_errors
from handreplay.tracking.occlusion import parse_occlusion
from handreplay.tracking.registry import describe, make_tracker
from handreplay.tracking.supervisor import Supervisor
from handreplay.tracking.track_recovery import TrackRecovery
from handreplay.tracking.tracker import Observation

ROOT = Path(__file__).resolve().parents[1]
RECOVERY_KEYS = ("broad_weight", "posture_margin", "anatomy")
"""Variant keys of the recovery; every other key is a tracker setting (for the trackers with priors)."""


@dataclass
class Pool:
    """Totals of the runs of one cell."""

    wa: float = 0.0
    frames: int = 0
    occ: float = 0.0
    occ_n: int = 0
    recoveries: int = 0
    lost: int = 0
    runs: list[float] = field(default_factory=list)


def parse_set(text: str) -> tuple[str, Path, list[Path], tuple[int, int] | None]:
    name, rest = text.split("=", 1)
    priors, rest = rest.split(":", 1)
    frames = None
    if "@" in rest:
        rest, span = rest.rsplit("@", 1)
        a, b = span.split(":")
        frames = (int(a), int(b))
    return name, Path(priors), [Path(p) for p in rest.split(",")], frames


def parse_variant(text: str) -> tuple[str, dict[str, float]]:
    name, _, rest = text.partition("=")
    values = {}
    for item in filter(None, rest.split(",")):
        key, value = item.split(":")
        values[key] = float(value)
    return name, values


def run_one(path: Path, priors: Path, tracker: str, occlusion: str, seed: int, frames: tuple[int, int] | None,
            variant: dict[str, float], particles: int) -> tuple[np.ndarray, float, int, int]:
    """Per-frame WA errors (mm), the occluded keypoints' summed WA error and count, and the recoveries."""
    rec = read_recording(path)
    n = len(rec.keypoints)
    a, b = frames if frames else (0, n)
    tracker_rng, occlusion_rng = rngs(seed)
    info = describe(tracker)
    models = pose_prior = None
    settings = {k: v for k, v in variant.items() if k not in RECOVERY_KEYS} if info.uses_priors else {}
    if info.uses_priors:
        loaded = load_priors(priors)
        models, pose_prior = loaded.models(), loaded.pose_prior()
    extra = {"n_particles": particles} if info.has_particles else {}
    inner = make_tracker(tracker, rec.camera, rec.shape, models, tracker_rng, pose_prior=pose_prior, **extra,
                         **settings)
    finger = copy.copy(load_shape_model(ROOT / "recordings" / "shape_model.npz").finger_prior)
    if finger is not None and "broad_weight" in variant:
        finger.broad_weight = variant["broad_weight"]
    margin = {"posture_margin": variant["posture_margin"]} if "posture_margin" in variant else {}
    test = "aside" if variant.get("anatomy", 1.0) else "prior"
    sup = Supervisor(inner, source="recording",
                     recovery=TrackRecovery(rec.camera, finger_prior=finger, implausible=test, **margin))
    kp = rec.keypoints
    start = next(i for i in range(a, b) if np.count_nonzero(kp[i, :, 2] > 0) >= MIN_START_KEYPOINTS)
    mask = run_mask(parse_occlusion(occlusion), n, start, occlusion_rng)
    errors, occ, occ_n, recoveries = [], 0.0, 0, 0
    for i in range(start, b):
        hidden = mask[i] if i > start else np.zeros(kp.shape[1], dtype=bool)
        obs = Observation.from_array(kp[i], hidden=hidden)
        estimate = sup.start(obs) if i == start else sup.step(obs)
        wa = 1000.0 * wrist_aligned_errors(estimate.joints, rec.joints[i])[1:]
        errors.append(float(wa.mean()))
        occ += float(wa[hidden[1:]].sum())
        occ_n += int(hidden[1:].sum())
        recoveries += int(estimate.recovery is not None)
    return np.array(errors), occ, occ_n, recoveries


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", dest="sets", action="append", required=True, help="NAME=PRIORS:REC[,REC...][@A:B]")
    ap.add_argument("--trackers", default="lm,lm-free,pf,pf-free")
    ap.add_argument("--occlude", action="append", default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--particles", type=int, default=300)
    ap.add_argument("--variant", action="append", default=None, help="NAME=KEY:VALUE,... (empty: the defaults)")
    args = ap.parse_args()
    occlusions = args.occlude or ["none"]
    variants = [parse_variant(v) for v in (args.variant or ["default="])]
    trackers = args.trackers.split(",")
    pools: dict[tuple[str, str, str, str], Pool] = {}
    t0 = time.perf_counter()
    for set_text in args.sets:
        name, priors, paths, frames = parse_set(set_text)
        for vname, variant in variants:
            for tracker in trackers:
                for occlusion in occlusions:
                    pool = pools.setdefault((name, vname, tracker, occlusion), Pool())
                    for seed in args.seeds:
                        if not describe(tracker).has_particles and occlusion == "none" and seed != args.seeds[0]:
                            continue  # lm is deterministic given the mask, and "none" has no mask
                        for path in paths:
                            errors, occ, occ_n, recoveries = run_one(path, priors, tracker, occlusion, seed, frames,
                                                                     variant, args.particles)
                            pool.wa += float(errors.sum())
                            pool.frames += len(errors)
                            pool.occ += occ
                            pool.occ_n += occ_n
                            pool.recoveries += recoveries
                            pool.lost += int(lost_frames(errors).any())
                            pool.runs.append(float(errors.mean()))
    print(f"# {time.perf_counter() - t0:.0f} s; seeds {args.seeds}; {args.particles} particles")
    print("| set | variant | tracker | occlusion | WA mm | vs free | occluded WA mm | vs free | runs' WA min-max "
          "| recoveries /100 frames | lost runs |")
    print("|---|---|---|---|---:|---:|---:|---:|---|---:|---:|")
    for (name, vname, tracker, occlusion), p in pools.items():
        free = pools.get((name, vname, f"{describe(tracker).family}-free", occlusion))
        wa = p.wa / p.frames
        occ = p.occ / p.occ_n if p.occ_n else float("nan")

        def change(mine: float, theirs: float) -> str:
            return f"{100.0 * (mine / theirs - 1.0):+.1f} %" if np.isfinite(theirs) and theirs > 0 else "-"

        vs = change(wa, free.wa / free.frames) if free is not None and free is not p else "-"
        vs_occ = change(occ, free.occ / free.occ_n) if free is not None and free is not p and free.occ_n else "-"
        print(f"| {name} | {vname} | {tracker} | {occlusion} | {wa:.2f} | {vs} | {occ:.2f} | {vs_occ} | "
              f"{min(p.runs):.1f}-{max(p.runs):.1f} | {100.0 * p.recoveries / p.frames:.1f} | {p.lost}/{len(p.runs)} |")


if __name__ == "__main__":
    from handreplay.common.errors import InputError

    try:
        main()
    except InputError as error:  # a missing priors file or recording: one line, as the commands give it
        raise SystemExit(f"bench_step_aside.py: error: {error}") from None
