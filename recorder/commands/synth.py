"""``recorder synth``: synthetic grasp recordings (ground truth, keypoints, labels, phase)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from handreplay.common.atomic import check_output
from handreplay.common.errors import InputError
from handreplay.common.progress import progress
from handreplay.recorder.synth.catalogue import (
    ACTION_DESCRIPTIONS,
    DEFAULT_SEED,
    PRESET_DESCRIPTIONS,
    PRESET_NAMES,
    describe_actions,
)

if TYPE_CHECKING:
    from handreplay.recorder.synth.presets import Preset

# The generator loads numpy and scipy, the writer mcap: the functions that use them import them, so that
# --help and argument errors answer at once.

_DESCRIPTION = """\
Generate synthetic grasp sequences: subjects with their own hand shape, posture style
(a few synergies per action: curl, thumb opposition, spread, ulnar-radial progression)
and speed execute grasps (18-36 frames each, non-uniform timing) between segments of
free hand motion, in front of the default 640x480 camera. Each file holds ground-truth
poses and 3D joints, noisy 2D keypoints with confidences, per-frame labels ("free" or
the action), the phase and the key-posture frames of every execution. Output is
byte-identical for identical options.

--out PATH: a path ending in .mcap is one file (one subject); any other path is a
directory that gets one file per subject, named synth-sNN.mcap (NN: subject index).
With --preset samples, --out is a directory that gets demo.mcap and train/ (the
bundled recordings/: `recorder synth --preset samples --out recordings --force`).

Presets set defaults that explicit options override:
  demo     {demo}
  train    {train}
  samples  demo.mcap (preset demo) and train/ (preset train)
Without a preset: the five default actions, 1 subject, seed 0, 1 execution per action.
"""

_EPILOG = "actions:\n" + "\n".join("  " + line for line in describe_actions().splitlines())


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "synth",
        help="generate synthetic grasp recordings",
        description=_DESCRIPTION.format(demo=PRESET_DESCRIPTIONS["demo"], train=PRESET_DESCRIPTIONS["train"]),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="PATH", help="output .mcap file or directory (see above)")
    p.add_argument("--preset", metavar="NAME", help=f"one of {', '.join(PRESET_NAMES)}")
    p.add_argument("--actions", metavar="A,B,...", help="comma-separated action names (listed below)")
    p.add_argument("--subjects", metavar="N", help="number of subjects, one sequence each")
    p.add_argument("--first-subject", metavar="I", help="index of the first subject (default 0)")
    p.add_argument("--seed", metavar="S", help=f"root random seed, an integer >= 0 (default {DEFAULT_SEED})")
    p.add_argument("--executions-per-action", metavar="K", help="executions of each action per sequence")
    p.add_argument(
        "--free-frames",
        metavar="MIN[,MAX]",
        help="length range of each free-motion segment in frames (>= 2; default 30,75)",
    )
    p.add_argument("--cameras", metavar="N", help="cameras of a seeded rig around the hand (default 1: the generator's "
                   "camera alone; camera 0 is always that camera, with the keypoints of a one-camera file)")
    p.add_argument("--no-annotations", action="store_true", help="leave out the foxglove.ImageAnnotations topic")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.set_defaults(func=run)


@dataclass(frozen=True)
class _Job:
    path: Path
    seed: int
    subject: int
    preset: Preset


def run(args: argparse.Namespace) -> int:
    jobs = plan_jobs(args)
    for job in jobs:
        if job.path.exists() and (not args.force or job.path.is_dir()):
            what = "is a directory" if job.path.is_dir() else "output exists already (use --force to overwrite)"
            raise InputError(what, job.path)
    for parent in sorted({job.path.parent for job in jobs}):
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise InputError(f"cannot create output directory: {error.strerror}", parent) from None
    for job in jobs:  # the output policy (a regular file or absent, names that fit) before any work
        check_output(job.path, overwrite=args.force, what=".mcap file")
    frames = 0
    with progress(len(jobs), "synth", "file") as bar:
        for job in jobs:
            frames += _write_job(job, args.force)
            bar.update(1)
    print(f"wrote {len(jobs)} file(s), {frames} frames, to {args.out}")
    return 0


def _write_job(job: _Job, force: bool) -> int:
    """Generate and write one file; its frame count."""
    from handreplay.formats.recording_io import write_recording
    from handreplay.recorder.synth.generator import generate_sequence, make_subject
    from handreplay.recorder.synth.rig import with_cameras

    p = job.preset
    recording = generate_sequence(
        make_subject(job.seed, job.subject, p.settings),
        p.actions,
        executions_per_action=p.executions_per_action,
        extra_info={"preset": p.name},
    )
    recording = with_cameras(recording, p.cameras, seed=job.seed, subject=job.subject, settings=p.settings)
    write_recording(job.path, recording, overwrite=force, annotations=p.annotations)
    return recording.n_frames


def plan_jobs(args: argparse.Namespace) -> list[_Job]:
    """The files to write, from the parsed options (``InputError`` on bad options)."""
    out = Path(args.out)
    seed = _int(args.seed, "--seed", 0) if args.seed is not None else DEFAULT_SEED
    name = args.preset
    if name is not None and name not in PRESET_NAMES:
        raise InputError(f"--preset: unknown preset {name!r}; known: {', '.join(PRESET_NAMES)}")
    from handreplay.recorder.synth.presets import PRESETS, SAMPLES, Preset

    if name == "samples":
        if out.suffix.lower() == ".mcap":
            raise InputError("--preset samples writes several files: --out must be a directory", out)
        jobs = []
        for rel, preset_name in SAMPLES:
            preset = _override(PRESETS[preset_name], args)
            jobs += _jobs_for(out / rel, preset, seed)
        return jobs
    base = PRESETS[name] if name is not None else Preset("custom", "command-line options")
    return _jobs_for(out, _override(base, args), seed)


def _jobs_for(out: Path, preset: Preset, seed: int) -> list[_Job]:
    from handreplay.recorder.synth.generator import subject_name

    if out.suffix.lower() == ".mcap":
        if preset.subjects != 1:
            raise InputError(f"one .mcap file holds one subject, got --subjects {preset.subjects}; "
                             "give a directory to write one file per subject", out)
        return [_Job(out, seed, preset.first_subject, preset)]
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a directory (a path without .mcap is an output directory)", out)
    indices = range(preset.first_subject, preset.first_subject + preset.subjects)
    return [_Job(out / f"{subject_name(i)}.mcap", seed, i, preset) for i in indices]


def _override(preset: Preset, args: argparse.Namespace) -> Preset:
    changes: dict[str, Any] = {}
    if args.actions is not None:
        changes["actions"] = _actions(args.actions)
    if args.subjects is not None:
        changes["subjects"] = _int(args.subjects, "--subjects", 1)
    if args.first_subject is not None:
        changes["first_subject"] = _int(args.first_subject, "--first-subject", 0)
    if args.executions_per_action is not None:
        changes["executions_per_action"] = _int(args.executions_per_action, "--executions-per-action", 1)
    if args.free_frames is not None:
        changes["settings"] = replace(preset.settings, free_frames=_free_frames(args.free_frames))
    if args.no_annotations:
        changes["annotations"] = False
    if args.cameras is not None:
        from handreplay.formats.recording import MAX_CAMERAS

        changes["cameras"] = _int(args.cameras, "--cameras", 1)
        if changes["cameras"] > MAX_CAMERAS:
            raise InputError(f"--cameras: at most {MAX_CAMERAS}, got {changes['cameras']}")
    return replace(preset, **changes)


def _actions(text: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    if not names:
        raise InputError("--actions: no action given")
    unknown = [name for name in names if name not in ACTION_DESCRIPTIONS]
    if unknown:
        raise InputError(f"--actions: unknown action {unknown[0]!r}; known: {', '.join(ACTION_DESCRIPTIONS)}")
    if len(set(names)) != len(names):
        raise InputError("--actions: an action is listed twice (use --executions-per-action)")
    return names


def _int(text: str, option: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"{option}: expected an integer, got {text!r}") from None
    if value < minimum:
        raise InputError(f"{option}: must be >= {minimum}, got {value}")
    return value


def _free_frames(text: str) -> tuple[int, int]:
    parts = text.split(",")
    if len(parts) > 2:
        raise InputError(f"--free-frames: expected MIN or MIN,MAX, got {text!r}")
    lo = _int(parts[0], "--free-frames", 2)
    hi = _int(parts[1], "--free-frames", 2) if len(parts) == 2 else lo
    if hi < lo:
        raise InputError(f"--free-frames: MAX {hi} is below MIN {lo}")
    return lo, hi

