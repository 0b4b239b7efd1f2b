"""``replay view``: write a recording, or a finished run, to a Rerun .rrd file for timeline review."""

from __future__ import annotations

import argparse
from pathlib import Path

from handreplay.common.atomic import check_output
from handreplay.common.errors import InputError
from handreplay.common.inputs import check_regular
from handreplay.common.progress import counted, progress
from handreplay.formats.bundled import DEMO_RECORDING, demo_recording


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "view",
        help="log a recording or a run file to a Rerun .rrd file (open it with `rerun FILE.rrd`)",
        description="Log a recording's keypoints (coloured by confidence), ground-truth 3D joints, labels "
        "and phase to a Rerun .rrd file on the recording's frame and time timelines. Given a run file "
        "(RUN.mcap from `replay run` or `replay sweep`), render the run as `replay run` would have, without "
        "rerunning the tracker: the recording is found from the run's lineage (sha256 checked).",
    )
    p.add_argument("recording", type=Path, nargs="?", metavar="FILE.mcap",
                   help=f"input recording or run file (.mcap; default: the bundled {DEMO_RECORDING}, installed "
                   "with the package)")
    p.add_argument("--out", type=Path,
                   help="output .rrd (default: the input's name with .rrd, in the current directory, as `replay run`)")
    p.add_argument("--recordings", type=Path, metavar="DIR",
                   help="run files: look for the recording here by file name (before the lineage's path)")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.set_defaults(func=run)


def default_out(recording: Path) -> Path:
    """Where ``replay view`` writes without ``--out``: the input's name with .rrd, in the current directory
    (where ``replay run`` writes too), never beside the input (a read-only install, a shared data folder)."""
    return Path(recording.name).with_suffix(".rrd")


def run(args: argparse.Namespace) -> int:
    if args.recording is None:
        args.recording = demo_recording()
    out = args.out or default_out(args.recording)
    # --force replaces an old output, never the file being read
    check_output(out, overwrite=args.force, what=".rrd file", inputs=[args.recording])
    if out.suffix != ".rrd":
        raise InputError("the Rerun file must end in .rrd", out)
    check_regular(args.recording, ".mcap file")  # a missing input: one line at once, before the imports below
    # The library loads numpy, mcap, rerun and more: imported here, so that --help and argument errors answer at once.
    from handreplay.formats.recording_io import RecordingReader
    from handreplay.formats.run_file import is_run_file, read_lineage
    from handreplay.replay.rerun_recording import write_rrd
    from handreplay.replay.rerun_run import write_run_rrd
    if is_run_file(args.recording):
        first, stop = read_lineage(args.recording)["frames"]
        with progress(stop - first, f"view {args.recording.name}", "frame") as bar:
            count = write_run_rrd(args.recording, out, recordings_dir=args.recordings, overwrite=args.force,
                                  progress=bar.update)
        print(f"wrote {out} ({count} frames of the run); open it with: rerun {out}")
        return 0
    with RecordingReader(args.recording, sha256=True) as reader:
        # The recording id is a digest of the input, so the same file always maps to the same recording.
        recording_id = str(reader.sha256)[:32]
        with progress(reader.n_frames, f"view {args.recording.name}", "frame") as bar:
            count = write_rrd(out, recording_id, reader.camera, counted(reader.frames(), bar),
                              image_format=reader.image_format, overwrite=args.force, inputs=[args.recording],
                              rig=reader.rig)
    print(f"wrote {out} ({count} frames); open it with: rerun {out}")
    return 0
