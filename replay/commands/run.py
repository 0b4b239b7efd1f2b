"""``replay run``: run a tracker over a recording; write the run (MCAP) and its Rerun log."""

from __future__ import annotations

import argparse
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import rerun as rr
from tqdm import tqdm

import handreplay.schemas as S
from handreplay.recorder.atomic import atomic_path, check_output
from handreplay.recorder.bundled import DEFAULT_PRIORS, DEMO_RECORDING, bundled_file
from handreplay.recorder.dataset import check_membership, sha256_file
from handreplay.recorder.errors import InputError
from handreplay.recorder.mcap_io import RecordingReader
from handreplay.replay.priors import load_priors
from handreplay.replay.provenance import code_version
from handreplay.replay.rerun_log import open_stream
from handreplay.replay.run_io import open_run
from handreplay.replay.run_rerun import RerunRunLogger, run_blueprint
from handreplay.replay.runner import Summary, replay_frames, rngs, run_id, run_mask
from handreplay.tracking.occlusion import parse_occlusion
from handreplay.tracking.trackers import DEFAULT_PARTICLES, TRACKERS, make_tracker, uses_priors

BUNDLED_PRIORS = bundled_file(DEFAULT_PRIORS)
"""Priors trained on the bundled synthetic recordings (package data; None where this install lacks them)."""
BUNDLED_DEMO = bundled_file(DEMO_RECORDING)
"""The demo recording (package data): what ``replay run`` replays when given no recording."""
LIVE_BLOCK_FRAMES = 8
"""Frames per Rerun batch when streaming to a viewer: small, so the viewer keeps up with the run."""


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


def parse_frame_range(text: str | None, n_frames: int, path: Path) -> tuple[int, int]:
    """``--frames A:B`` as [start, stop) within the recording (``replay sweep`` shares it)."""
    if text is None:
        return 0, n_frames
    a, sep, b = text.partition(":")
    try:
        start = int(a) if a.strip() else 0
        stop = int(b) if b.strip() else n_frames
    except ValueError:
        raise InputError(f"--frames {text!r} is not A:B") from None
    if not sep or not 0 <= start < stop <= n_frames:
        raise InputError(f"--frames {text!r} must be A:B with 0 <= A < B <= {n_frames} (frames in the recording)", path)
    return start, stop


def priors_path_of(args: argparse.Namespace) -> Path | None:
    """The priors file a run uses: ``--priors``, else the bundled one; None for the ``-free`` trackers."""
    if not uses_priors(args.tracker):
        if args.priors is not None:
            print(f"replay run: note: {args.tracker} uses no priors; --priors is ignored", file=sys.stderr)
        return None
    if args.priors is not None:
        return args.priors
    if BUNDLED_PRIORS is not None:
        return BUNDLED_PRIORS
    raise InputError(f"tracker {args.tracker} needs action priors: give --priors FILE.npz (make one with replay train)")


def recording_of(args: argparse.Namespace) -> Path:
    """The recording to replay: the one given, else the bundled demo."""
    if args.recording is not None:
        return args.recording
    if BUNDLED_DEMO is None:
        raise InputError("give a recording (.mcap): this install has no bundled demo recording")
    return BUNDLED_DEMO


def _outputs(args: argparse.Namespace) -> tuple[Path, Path | None]:
    out = args.out or Path(f"{args.recording.stem}-{args.tracker}.run.mcap")
    if out.suffix != ".mcap":
        raise InputError("the run file must end in .mcap", out)
    rrd = None
    if not (args.spawn or args.connect or args.no_rrd):
        rrd = args.rrd or out.with_name(out.name.removesuffix(".mcap") + ".rrd")
        if rrd.suffix != ".rrd":
            raise InputError("the Rerun file must end in .rrd", rrd)
    return out, rrd


def run(args: argparse.Namespace) -> int:
    args.recording = recording_of(args)
    if args.particles < 1:
        raise InputError(f"--particles must be at least 1, got {args.particles}")
    if args.seed < 0:
        raise InputError(f"--seed must be a non-negative integer, got {args.seed}")
    if getattr(args, "scene_particles", 0) < 0:
        raise InputError(f"--scene-particles must be 0 or more, got {args.scene_particles}")
    try:
        occlusion = parse_occlusion(args.occlude)
    except ValueError as error:
        raise InputError(f"--occlude: {error}") from None
    out, rrd = _outputs(args)
    priors_path = priors_path_of(args)
    # Inputs are never outputs, whatever --force says: the recording and the priors in use.
    inputs = [args.recording] + ([priors_path] if priors_path else [])
    check_output(out, overwrite=args.force, what="run file", inputs=inputs)
    if rrd is not None:
        if rrd.resolve() == out.resolve():
            raise InputError("the run file and the Rerun file must differ", rrd)
        check_output(rrd, overwrite=args.force, what=".rrd file", inputs=inputs)
    priors = load_priors(priors_path) if priors_path else None
    with RecordingReader(args.recording) as reader:
        frame_range = parse_frame_range(args.frames, reader.n_frames, args.recording)
        tracker_rng, occlusion_rng = rngs(args.seed)
        models = priors.models() if priors else None
        try:
            tracker = make_tracker(args.tracker, reader.camera, reader.shape, models, tracker_rng,
                                   n_particles=args.particles)
        except ValueError as error:
            raise InputError(str(error)) from None
        lineage = run_lineage(args, reader, priors_path, tracker.settings(), str(occlusion), occlusion.to_dict(),
                           frame_range)
        mask = run_mask(occlusion, reader.n_frames, frame_range[0], occlusion_rng)
        timings = not args.no_timings
        with ExitStack() as stack:
            writer = stack.enter_context(open_run(
                out, lineage=lineage, camera=reader.camera, model_names=tracker.model_names,
                particles=args.tracker.startswith("pf") and not args.no_particles,
                fits=args.tracker.startswith("lm"), timings=timings, overwrite=args.force, inputs=inputs,
                foxglove=not getattr(args, "no_foxglove", False), scene_particles=getattr(args, "scene_particles", 0),
                shape=reader.shape))
            sinks: list[Any] = [writer]
            logger = _rerun_logger(args, stack, rrd, lineage, reader, tracker.model_names, timings, inputs + [out])
            if logger is not None:
                sinks.append(logger)
            total = frame_range[1] - frame_range[0]
            with tqdm(total=total, unit="frame", desc=f"{args.tracker} {args.recording.name}", file=sys.stderr,
                      disable=None, leave=False) as bar:
                try:
                    summary = replay_frames(reader.frames(), tracker, mask, sinks, frame_range=frame_range,
                                            camera_project=reader.camera.project, progress=bar.update)
                except InputError as error:
                    raise InputError(error.message, error.path or args.recording) from None
            if logger is not None:
                logger.close()
                try:
                    logger.stream.flush()
                except RuntimeError as error:  # a viewer that went away must not cost the run file
                    print(f"replay run: warning: Rerun stream failed ({error}); the run file is complete",
                          file=sys.stderr)
            writer.finish(summary.to_dict(timings=timings))
    _print_summary(summary, out, rrd, args)
    return 0


def run_lineage(args: argparse.Namespace, reader: RecordingReader, priors_path: Path | None, settings: dict[str, Any],
                spec: str, occlusion: dict[str, Any], frame_range: tuple[int, int]) -> dict[str, Any]:
    """The run's lineage record (schemas/RUNS.md); warns when the recording left its dataset version."""
    digest = sha256_file(args.recording)
    claim, matches = check_membership(args.recording, digest)
    if not matches:
        print(f"replay run: warning: {args.recording} has changed since dataset version "
              f"{claim['version'][:12]} of {claim['root']} (sha256 {digest[:12]}, the version holds "
              f"{claim['sha256_expected'][:12]}); run `recorder dataset status --root {claim['root']}`",
              file=sys.stderr)
    lineage: dict[str, Any] = {
        "format": S.RUN_FORMAT,
        "format_version": S.RUN_FORMAT_VERSION,
        "input": {"path": str(args.recording), "resolved_path": str(args.recording.resolve()), "sha256": digest,
                  "dataset": claim,
                  "schema_version": reader.schema_version, "subject": reader.info.subject,
                  "source": reader.info.source},
        "priors": {"path": str(priors_path), "sha256": sha256_file(priors_path)} if priors_path else None,
        "tracker": args.tracker,
        "settings": settings,
        "seed": args.seed,
        "occlusion": {"spec": spec, **occlusion},
        "frames": list(frame_range),
        "code_version": code_version(),
        "timings": not args.no_timings,
    }
    lineage["run_id"] = run_id(lineage)
    return lineage


def _rerun_logger(args: argparse.Namespace, stack: ExitStack, rrd: Path | None, lineage: dict[str, Any],
                  reader: RecordingReader, model_names: tuple[str, ...], timings: bool,
                  inputs: list[Path]) -> RerunRunLogger | None:
    if args.no_rrd:
        return None
    stream = open_stream(lineage["run_id"])
    blueprint = run_blueprint(model_names, reader.has_joints)
    block = 256
    if rrd is not None:
        tmp = stack.enter_context(atomic_path(rrd, overwrite=args.force, what=".rrd file", inputs=inputs))
        stream.set_sinks(rr.FileSink(str(tmp)), default_blueprint=blueprint)
        # Disconnect before the rename: the sink writes from its own thread until then.
        stack.callback(stream.disconnect)
    elif args.spawn:
        stream.spawn(default_blueprint=blueprint)
        block = LIVE_BLOCK_FRAMES
    else:
        try:
            stream.connect_grpc(args.connect, default_blueprint=blueprint)
        except RuntimeError as error:
            raise InputError(f"--connect {args.connect}: {str(error).splitlines()[0]}") from None
        block = LIVE_BLOCK_FRAMES
    return RerunRunLogger(stream, reader.camera, model_names, image_format=reader.image_format, timings=timings,
                          block_frames=block, t0_ns=reader.start_ns)


def _print_summary(summary: Summary, out: Path, rrd: Path | None, args: argparse.Namespace) -> None:
    s = summary.to_dict()
    fps = f"{s['tracking_fps']:.0f}" if s["tracking_fps"] else "-"
    wall = f"{s['wall_fps']:.0f}" if s["wall_fps"] else "-"
    print(f"{args.tracker} on {args.recording.name}: {s['frames']} frames, {fps} frames/s tracking, "
          f"{wall} frames/s with outputs, {s['switches']} switches")
    shares = ", ".join(f"{m} {100 * f:.0f}%" for m, f in s["model_fraction"].items() if f > 0)
    print(f"time in each model: {shares}")
    if s["mean_error_mm"] is not None:
        print(f"mean 3D joint error {s['mean_error_mm']:.1f} mm (wrist-aligned {s['mean_wrist_aligned_error_mm']:.1f} mm), "
              f"2D {s['mean_pixel_error']:.1f} px")
    elif s["mean_pixel_error"] is not None:
        print(f"mean 2D error against the visible observations {s['mean_pixel_error']:.1f} px")
    print(f"wrote {out}" + (f" and {rrd}; open it with: rerun {rrd}" if rrd else ""))
