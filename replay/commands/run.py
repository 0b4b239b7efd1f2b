"""``replay run``: run a tracker over a recording; write the run (MCAP) and its Rerun log."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from handreplay.recorder.bundled import DEFAULT_PRIORS, DEMO_RECORDING
from handreplay.replay.pipeline import Prepared, RunSpec, execute, prepare
from handreplay.replay.runner import Summary
from handreplay.tracking.trackers import DEFAULT_PARTICLES, TRACKERS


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
        "finger=index@100-130. Open the Rerun log with: rerun RUN.rrd",
    )
    p.add_argument("recording", type=Path, nargs="?", help=f"input recording (.mcap; default: the bundled "
                   f"{DEMO_RECORDING}, installed with the package)")
    p.add_argument("--tracker", choices=TRACKERS, default="pf", help="tracker (default: pf)")
    p.add_argument("--priors", type=Path, help=f"action priors (.npz) for pf and lm (default: the bundled "
                   f"{DEFAULT_PRIORS}, trained on the bundled synthetic recordings)")
    p.add_argument("--particles", type=int, default=DEFAULT_PARTICLES, metavar="N",
                   help=f"particles of pf and pf-free (default: {DEFAULT_PARTICLES})")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (default: 0)")
    p.add_argument("--occlude", default="none", metavar="SPEC", help="keypoints to hide from the tracker (default: none)")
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
    p.add_argument("--no-foxglove", action="store_true",
                   help="leave out the Foxglove views (/tf, /run/scene, /run/keypoints/annotations, /run/scalars)")
    p.add_argument("--scene-particles", type=int, default=0, metavar="K",
                   help="also draw the K heaviest particles as skeletons in the run file's Foxglove scene "
                   "(/run/scene; default: 0, the estimate and the ground truth only)")
    p.add_argument("--no-timings", action="store_true",
                   help="record compute times as 0, so identical runs give identical bytes")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.set_defaults(func=run)


def spec_from_args(args: argparse.Namespace) -> RunSpec:
    """The run ``replay run`` is asked for."""
    rerun = "spawn" if args.spawn else "connect" if args.connect else "none" if args.no_rrd else "file"
    return RunSpec(recording=args.recording, tracker=args.tracker, priors=args.priors, particles=args.particles,
                   seed=args.seed, occlusion=args.occlude, frames=args.frames, out=args.out, rerun=rerun,
                   rrd=args.rrd, connect=args.connect, save_particles=not args.no_particles,
                   timings=not args.no_timings, foxglove=not args.no_foxglove, scene_particles=args.scene_particles,
                   force=args.force)


def run(args: argparse.Namespace) -> int:
    prepared = prepare(spec_from_args(args))
    spec = prepared.spec
    _print_notes(prepared.notes)
    before = len(prepared.notes)
    with tqdm(total=prepared.frame_range[1] - prepared.frame_range[0], unit="frame",
              desc=f"{spec.tracker} {spec.recording.name}", file=sys.stderr, disable=None, leave=False) as bar:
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
    print(f"wrote {out}" + (f" and {rrd}; open it with: rerun {rrd}" if rrd else ""))
