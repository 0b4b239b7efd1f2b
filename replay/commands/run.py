"""``replay run``: run a tracker over a recording; write the run (MCAP) and its Rerun log."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from handreplay.common.inputs import check_regular
from handreplay.common.progress import progress
from handreplay.formats.bundled import DEFAULT_PRIORS, DEFAULT_SHAPE_MODEL, DEMO_RECORDING
from handreplay.replay.defaults import KEPT_PARTICLES, KEPT_PER_MODEL
from handreplay.tracking.catalogue import DEFAULT_PARTICLES, DESCRIPTIONS, SHAPE_SOURCES, TRACKERS

if TYPE_CHECKING:
    from handreplay.replay.pipeline import Prepared, RunSpec
    from handreplay.replay.runner import Summary


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="run a tracker over a recording (writes RUN.mcap and a Rerun .rrd)",
        description="Run a hand tracker over a recording, deterministically from --seed, optionally hiding "
        "keypoints (--occlude). Writes the run (per frame: estimate, particle cloud or per-model fits, latent "
        "coordinates, switching decision with its evidence, compute time; lineage metadata) to RUN.mcap and "
        "logs everything to Rerun.",
        epilog="occlusion spec: comma-separated drop=R, burst=L, fingers=F:L, finger=NAME@A-B, blackouts=F:L, "
        "blackout=A-B (see tracking/occlusion.py), e.g. --occlude drop=0.4,burst=8 or --occlude "
        "finger=index@100-130. Detector error model: comma-separated flip=R, swap=R[:tips|fingers[:PAIR]], "
        "jitter=S[:TAU], confidence=shuffle|redraw:A-B, outliers=R:A-B[:C-D], misses=R[:L] (see docs/DETECTORS.md), "
        "e.g. --corrupt outliers=0.05:30-80,swap=0.1. Open the Rerun log with: rerun RUN.rrd",
    )
    p.add_argument("recording", type=Path, nargs="?", help=f"input recording (.mcap; default: the bundled "
                   f"{DEMO_RECORDING}, installed with the package)")
    p.add_argument("--tracker", choices=TRACKERS, default="pf", metavar="NAME",
                   help="tracker (default: pf): " + "; ".join(f"{name}: {info.description}"
                                                              for name, info in DESCRIPTIONS.items()))
    p.add_argument("--priors", type=Path, help=f"action priors (.npz) for pf and lm (default: the bundled "
                   f"{DEFAULT_PRIORS}, trained on the bundled synthetic recordings)")
    p.add_argument("--shape", choices=SHAPE_SOURCES,
                   help="hand shape: the recording's own, the default adult hand, or estimated from the keypoints "
                        "(default: the recording's where it is ground truth, as in synthetic and DexYCB recordings; "
                        "estimate where it is not, as after recorder video or import openpose)")
    p.add_argument("--shape-model", type=Path, metavar="FILE",
                   help=f"shape model (.npz) for --shape estimate (default: the bundled {DEFAULT_SHAPE_MODEL}; "
                        "make one with replay train-shape)")
    p.add_argument("--hand-length", type=float, metavar="MM",
                   help="the hand's length in mm, wrist to the tip of the middle finger, if you know it: one camera "
                        "cannot see a hand's size, so an estimated shape otherwise takes a typical size and its "
                        "depth is off by as much as the size is")
    p.add_argument("--cameras", type=int, metavar="N",
                   help="fuse the recording's first N cameras (default: all; 1: camera 0 alone, as a one-camera "
                        "recording is tracked)")
    p.add_argument("--no-recovery", action="store_true",
                   help="do not detect and re-initialise lost tracks (a start from a few keypoints may then stay "
                        "on a pose with the palm the wrong way round)")
    p.add_argument("--no-outlier-gate", action="store_true",
                   help="trust every keypoint as detected: no per-keypoint outlier process gating the keypoints "
                        "against the last estimate (docs/DETECTORS.md; for ablations)")
    p.add_argument("--smooth", nargs="?", const="interval", metavar="interval|lag=N",
                   help="also write a smoothed estimate of every frame beside the filtered one (pf, lm): "
                        "`--smooth` alone or `--smooth interval` uses the whole run (Rauch-Tung-Striebel), "
                        "`--smooth lag=N` frames up to N ahead (near-live with an N-frame delay; lag=0 is the filter itself)")
    p.add_argument("--particles", type=int, default=DEFAULT_PARTICLES, metavar="N",
                   help=f"particles of pf and pf-free (default: {DEFAULT_PARTICLES})")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (default: 0)")
    p.add_argument("--occlude", default="none", metavar="SPEC", help="keypoints to hide from the tracker (default: none)")
    p.add_argument("--corrupt", default="none", metavar="SPEC",
                   help="give the tracker the keypoints a real detector might have reported: confident outliers, "
                        "finger and left/right swaps, whole-hand jitter, missed frames, uncalibrated confidence, "
                        "drawn from --seed (docs/DETECTORS.md; default: none)")
    p.add_argument("--confidence-calibration", type=Path, metavar="FILE",
                   help="replace each keypoint's confidence (after --corrupt) by the probability that a keypoint "
                        "of that confidence is an inlier, learnt by replay calibrate on labelled recordings, before "
                        "the outlier gate and the tracker see it (docs/DETECTORS.md; default: the confidences as "
                        "given)")
    p.add_argument("--frames", metavar="A:B", help="replay frames A..B-1 only (either side may be left out)")
    p.add_argument("--out", type=Path, metavar="RUN.mcap",
                   help="run file to write (default: RECORDING-TRACKER.run.mcap in the current directory)")
    view = p.add_mutually_exclusive_group()
    view.add_argument("--rrd", type=Path, metavar="RUN.rrd", help="Rerun file to write (default: beside the run file)")
    view.add_argument("--spawn", action="store_true", help="stream to a new Rerun viewer instead of a file")
    view.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer (e.g. "
                      "rerun+http://127.0.0.1:9876/proxy)")
    view.add_argument("--no-rrd", action="store_true", help="no Rerun output")
    p.add_argument("--no-particles", action="store_true", help="leave the particle clouds out of the run file")
    p.add_argument("--full-particles", action="store_true",
                   help=f"keep every particle of each cloud (default: the {KEPT_PARTICLES} heaviest, at least "
                   f"{KEPT_PER_MODEL} of each model; ~{KEPT_PARTICLES * 140 // 1000} kB a frame instead of ~110 kB for 1000)")
    p.add_argument("--no-foxglove", action="store_true",
                   help="leave out the Foxglove views (/tf, /run/scene, /run/keypoints/annotations, /run/scalars)")
    p.add_argument("--scene-particles", type=int, default=0, metavar="K",
                   help="also draw the K heaviest particles as skeletons in the run file's Foxglove scene "
                   "(/run/scene; default: 0, the estimate and the ground truth only)")
    p.add_argument("--no-timings", action="store_true",
                   help="record compute times as 0, so identical runs give identical bytes")
    p.add_argument("--realtime", action="store_true",
                   help="replay at the recording's own rate, dropping the frames the tracker falls behind on, as "
                   "live (counted, listed in the run summary); which frames drop depends on the machine: not "
                   "reproducible")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.set_defaults(func=run)


def spec_from_args(args: argparse.Namespace) -> RunSpec:
    """The run ``replay run`` is asked for."""
    from handreplay.replay.pipeline import RunSpec

    rerun = "spawn" if args.spawn else "connect" if args.connect else "none" if args.no_rrd else "file"
    return RunSpec(recording=args.recording, tracker=args.tracker, priors=args.priors, particles=args.particles,
                   seed=args.seed, occlusion=args.occlude, corruption=args.corrupt,
                   confidence_calibration=args.confidence_calibration, frames=args.frames, out=args.out,
                   rerun=rerun, rrd=args.rrd, connect=args.connect, save_particles=not args.no_particles,
                   kept_particles=None if args.full_particles else KEPT_PARTICLES,
                   timings=not args.no_timings, foxglove=not args.no_foxglove, scene_particles=args.scene_particles,
                   shape=args.shape, shape_model=args.shape_model,
                   hand_length=None if args.hand_length is None else args.hand_length / 1000.0,
                   recovery=not args.no_recovery, outliers=not args.no_outlier_gate, smooth=args.smooth,
                   realtime=args.realtime, force=args.force, cameras=args.cameras)


def run(args: argparse.Namespace) -> int:
    if args.recording is not None:  # a missing input: one line at once, before the imports below
        check_regular(args.recording, ".mcap file")
    # numpy, numba, mcap and rerun load with the library: here, so that --help and argument errors answer at once.
    from handreplay.replay.pipeline import execute, prepare

    prepared = prepare(spec_from_args(args))
    spec = prepared.spec
    assert spec.recording is not None  # prepare() names the recording it replays
    _print_notes(prepared.notes)
    before = len(prepared.notes)
    # before the progress display opens: the compile is announced, and neither its elapsed time nor its estimate counts it
    prepared.compile(announce=lambda line: print(f"replay run: {line}", file=sys.stderr, flush=True))
    with progress(prepared.frame_range[1] - prepared.frame_range[0], f"{spec.tracker} {spec.recording.name}",
                  "frame") as bar:
        summary = execute(prepared, progress=bar.update)
    _print_notes(prepared.notes[before:])
    _print_summary(summary, prepared)
    return 0


def _print_notes(notes: list[str]) -> None:
    for note in notes:
        print(f"replay run: {note}", file=sys.stderr)


def _print_summary(summary: Summary, prepared: Prepared) -> None:
    s = summary.to_dict()
    spec, out, rrd = prepared.spec, prepared.out, prepared.rrd
    assert spec.recording is not None
    fps = f"{s['tracking_fps']:.0f}" if s["tracking_fps"] else "-"
    wall = f"{s['wall_fps']:.0f}" if s["wall_fps"] else "-"
    print(f"{spec.tracker} on {spec.recording.name}: {s['frames']} frames, {fps} frames/s tracking, "
          f"{wall} frames/s with outputs, {s['switches']} switches")
    shares = ", ".join(f"{m} {100 * f:.0f}%" for m, f in s["model_fraction"].items() if f > 0)
    print(f"time in each model: {shares}")
    if s["mean_error_mm"] is not None:
        print(f"mean 3D joint error {s['mean_error_mm']:.1f} mm (wrist-aligned {s['mean_wrist_aligned_error_mm']:.1f} mm), "
              f"2D {s['mean_pixel_error']:.1f} px")
    elif s["mean_pixel_error"] is not None:
        print(f"mean 2D error against the visible observations {s['mean_pixel_error']:.1f} px")
    if s["shape"] is not None:
        shape = s["shape"]
        updates = f", {shape['updates']} updates from the keypoints" if shape["source"] == "estimate" else ""
        fused = prepared.tracker.views
        size = " (size: the shape model's typical hand, one camera cannot see it)" if (
            shape["source"] == "estimate" and spec.hand_length is None and fused == 1) else \
            f" (size seen by {fused} cameras)" if shape["source"] == "estimate" and spec.hand_length is None else ""
        print(f"hand shape: {shape['source']}, hand length {shape['hand_length_mm']:.1f} mm{size}{updates}")
    if s["recoveries"]:
        print(f"lost track recovered {s['recoveries']} time(s) (see the run's /run/recovery and the Rerun decision log)")
    print(f"wrote {out}" + (f" and {rrd}; open it with: rerun {rrd}" if rrd else ""))
