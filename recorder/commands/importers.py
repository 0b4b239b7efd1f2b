"""``recorder import joints|stb|openpose``: recordings from real 3D joint data and 2D detections."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from handreplay.common.atomic import atomic_path, check_output
from handreplay.common.errors import EXIT_USER_ERROR, InputError
from handreplay.recorder.importers.options import add_camera_arguments

# The importers load numpy, scipy and mcap: each command's function imports them, so that --help and argument
# errors answer at once.


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "import",
        help="import real data: 3D joint archives (DexYCB layout), STB, OpenPose JSON",
        description="Import real hand data as MCAP recordings.",
    )
    sub = p.add_subparsers(dest="kind", metavar="KIND")
    p.set_defaults(func=lambda args: _no_kind(p))
    _add_joints(sub)
    _add_stb(sub)
    _add_openpose(sub)


def _no_kind(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return EXIT_USER_ERROR


def _add_simulation(p: argparse.ArgumentParser) -> None:
    p.add_argument("--noise-px", type=float, default=0.0,
                   help="std. dev. of Gaussian pixel noise added to the projected keypoints, 0..100 (default 0); "
                        "confidence = exp(-|noise|^2 / (8 sigma^2)), 0 outside the image")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise, >= 0 (default 0)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the data, 0.001..10000 (default 30)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")


def _add_joints(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "joints",
        help="3D joint-sequence archive (npz + index.csv, DexYCB-grasps layout): one MCAP per sequence",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Import an archive in the DexYCB-grasps layout (docs/DATASETS.md): an .npz with joints (N,21,3), "
            "valid (N,), seq_first_frame (S,), seq_frames (S,) and index.csv (seq, subject, side, label column, "
            "...). Invalid frames are dropped, left hands mirrored x -> -x, the hand shape calibrated and every "
            "frame fitted (ground-truth poses = fits, fit_residual stored), 2D keypoints simulated with the "
            "camera, and the key postures found automatically. Output: {subject}_{object}_{seq:04d}.mcap."
        ),
        epilog=_KEYPOSTURE_HELP,
    )
    p.add_argument("path", type=Path, help="archive folder (one .npz + index.csv) or the .npz file")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--index", type=Path, help="index CSV (default: index.csv beside the .npz)")
    p.add_argument("--subject", action="append", metavar="S",
                   help="keep these subjects (repeatable or comma list; '3' matches subject-03)")
    p.add_argument("--object", action="append", metavar="O",
                   help="keep these objects (repeatable or comma list; 'mug' matches 025_mug)")
    p.add_argument("--side", action="append", metavar="SIDE", help="keep right and/or left hands")
    p.add_argument("--limit", type=int, help="import at most N sequences (the first N that pass the filters)")
    p.add_argument("--label-column", default="object", help="index column holding the action name (default object)")
    p.add_argument("--source", default="dexycb", help="source name stored in the recordings (default dexycb)")
    p.add_argument("--skip-empty", action="store_true", help="skip sequences with fewer than 3 valid frames instead of failing")
    p.add_argument("--jobs", type=int, default=1, help="processes (default 1; output identical for any value)")
    p.add_argument("--summary-json", type=Path, help="also write the per-subject summary as JSON here")
    p.add_argument("--cameras", type=int, default=1, metavar="N",
                   help="cameras of the documented rig around each sequence's hand (default 1; "
                        "recorder/importers/joints.py, step 6)")
    _add_simulation(p)
    add_camera_arguments(p)
    p.set_defaults(func=_run_joints)


_KEYPOSTURE_HELP = """key postures (recorder/importers/keyposture.py):
  speed v = smoothed speed of the centroid of joints 0, 5, 9, 13, 17; aperture a = smoothed mean
  thumb-tip to fingertip distance.
  start  = first kept frame
  end    = grasp closure: after the most prominent minimum of v (the hand stops at the object),
           the first frame where v has risen 15 % of the way to the next speed peak (lift begins)
  middle = frame of largest a in start..end
  phase: 0 at start, 0.5 at middle, 1 at end (piecewise linear); frames after end (the lift)
  keep the action label with phase 1."""


def _run_joints(args: argparse.Namespace) -> int:
    from handreplay.recorder.importers import joints, shared

    if args.jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {args.jobs}")
    if not 1 <= args.cameras <= 64:
        raise InputError(f"--cameras must be 1 .. 64, got {args.cameras}")
    _check_simulation(args)
    if args.summary_json is not None:
        _check_summary(args.summary_json, args.out, args.force)
    options = joints.JointsImportOptions(
        camera=shared.camera_from_args(args),
        noise_px=args.noise_px,
        seed=args.seed,
        label_column=args.label_column,
        fps=args.fps,
        source=args.source,
        skip_empty=args.skip_empty,
        cameras=args.cameras,
    )
    archive = joints.load_archive(args.path, args.index)
    seqs = joints.select(
        archive,
        subjects=shared.parse_list(args.subject),
        objects=shared.parse_list(args.object),
        sides=[s.lower() for s in shared.parse_list(args.side)],
        limit=args.limit,
    )
    started = time.perf_counter()
    summary = joints.import_archive(archive, seqs, args.out, options, force=args.force, jobs=args.jobs)
    elapsed = time.perf_counter() - started
    print(summary.format())
    n_seq = sum(summary.sequences.values())
    n_frames = sum(summary.frames.values())
    print(f"wrote {n_seq} recordings ({n_frames} frames) to {args.out} in {elapsed:.1f} s "
          f"({n_seq / elapsed:.2f} sequences/s, {n_frames / elapsed:.0f} frames/s)")
    if args.summary_json is not None:
        payload = {"subjects": summary.rows(), "seconds": elapsed, "jobs": args.jobs}
        with atomic_path(args.summary_json, overwrite=args.force, what="JSON file") as tmp:
            tmp.write_text(json.dumps(payload, indent=2) + "\n")
    return 0


def _check_summary(path: Path, out_dir: Path, force: bool) -> None:
    """Refuse a bad ``--summary-json`` before the import runs (a folder, an existing file, no folder)."""
    if path.parent.resolve() == out_dir.resolve() and not out_dir.exists():
        return  # its folder is the output folder, made by the import
    check_output(path, overwrite=force, what="JSON file")


def _check_simulation(args: argparse.Namespace) -> None:
    from handreplay.recorder.importers import shared

    shared.check_noise(args.noise_px)
    shared.check_seed(args.seed)
    shared.check_fps(args.fps)


def _add_stb(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stb",
        help="STB sequence (npz with joints whose joint 0 is the palm centre, K_left): one free-motion MCAP",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Import an STB sequence as a free-motion recording (labels 'free', phase NaN) with the left camera's "
            "intrinsics K_left. Joint 0 of STB is the palm centre: the wrist is estimated as 2 * palm centre - "
            "mean(MCPs), the model's palm-centre definition, and stored as joint 0, declared not measured "
            "(wrist 'estimated' in the metadata): evaluation scores joints 1-20 aligned at the MCPs. With --side "
            "auto the joints' chirality decides whether to mirror x -> -x into the right-hand model."
        ),
    )
    p.add_argument("path", type=Path, help="the STB .npz (or a folder holding exactly one)")
    p.add_argument("--out", type=Path, required=True, help="output .mcap file")
    p.add_argument("--side", choices=("auto", "right", "left"), default="auto",
                   help="hand in the data; left is mirrored into a right hand (default auto: by chirality)")
    p.add_argument("--subject", default="stb", help="subject name stored (default stb)")
    p.add_argument("--stereo", action="store_true",
                   help="both cameras of the rectified pair: camera 1 (right) baseline_m along x, intrinsics K_left")
    _add_simulation(p)
    p.set_defaults(func=_run_stb)


def _run_stb(args: argparse.Namespace) -> int:
    import numpy as np

    from handreplay.formats.recording_io import write_recording
    from handreplay.recorder.importers import stb

    _check_simulation(args)
    seq = stb.load_stb(args.path)
    check_output(args.out, overwrite=args.force, what=".mcap file")
    options = stb.StbImportOptions(noise_px=args.noise_px, seed=args.seed, fps=args.fps, side=args.side,
                                   subject=args.subject, stereo=args.stereo)
    recording = stb.stb_recording(seq, options)
    write_recording(args.out, recording, overwrite=args.force)
    res, gen = recording.fit_residual, recording.info.generator
    assert res is not None  # an import fits the model to every frame
    print(f"wrote {args.out}: {recording.n_frames} frames, side {recording.info.extra['side']}"
          f"{' (mirrored)' if recording.info.extra['mirrored'] == 'true' else ''}, "
          f"fit residual mean {res.mean() * 1000:.2f} mm, p95 {float(np.percentile(res, 95)) * 1000:.2f} mm "
          f"(joints 1-20: mean {gen['fit_residual_joints_1_20_mean_m'] * 1000:.2f} mm, "
          f"p95 {gen['fit_residual_joints_1_20_p95_m'] * 1000:.2f} mm)")
    return 0


def _add_openpose(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "openpose",
        help="folder of OpenPose per-frame JSON (hand_right/left_keypoints_2d): one MCAP without ground truth",
        description=(
            "Import OpenPose --write_json output: one JSON file a frame (natural name order). Per frame the "
            "person with the largest total confidence of the chosen hand is taken; frames without one get "
            "confidence 0 everywhere. No ground truth is stored."
        ),
    )
    p.add_argument("folder", type=Path, help="folder of OpenPose .json files")
    p.add_argument("--out", type=Path, required=True, help="output .mcap file")
    p.add_argument("--hand", choices=("right", "left"), default="right", help="which hand array (default right)")
    p.add_argument("--mirror", action="store_true", help="mirror keypoints u -> 2 cx - u (a left hand for the right-hand model)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    p.add_argument("--subject", default="unknown", help="subject name stored")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    add_camera_arguments(p, calibration=True)
    p.set_defaults(func=_run_openpose)


def _run_openpose(args: argparse.Namespace) -> int:
    from handreplay.formats.recording_io import write_recording
    from handreplay.recorder.importers import openpose, shared

    shared.check_fps(args.fps)
    camera = shared.camera_from_args(args)
    check_output(args.out, overwrite=args.force, what=".mcap file")
    options = openpose.OpenPoseImportOptions(hand=args.hand, camera=camera, fps=args.fps, mirror=args.mirror,
                                             subject=args.subject)
    recording = openpose.openpose_recording(args.folder, options)
    write_recording(args.out, recording, overwrite=args.force)
    print(f"wrote {args.out}: {recording.n_frames} frames, {recording.info.extra['frames_with_hand']} with a "
          f"{args.hand} hand")
    return 0
