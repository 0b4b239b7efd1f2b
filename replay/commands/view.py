"""``replay view``: write a recording to a Rerun .rrd file for timeline review."""

from __future__ import annotations

import argparse
from pathlib import Path

from handreplay.recorder.atomic import check_output
from handreplay.recorder.mcap_io import RecordingReader
from handreplay.replay.rerun_log import write_rrd


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "view",
        help="log a recording to a Rerun .rrd file (open it with `rerun FILE.rrd`)",
        description="Log a recording's keypoints (coloured by confidence), ground-truth 3D joints, labels "
        "and phase to a Rerun .rrd file on the recording's frame and time timelines.",
    )
    p.add_argument("recording", type=Path, help="input recording (.mcap)")
    p.add_argument("--out", type=Path, help="output .rrd (default: the recording's name with .rrd)")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = args.out or args.recording.with_suffix(".rrd")
    # --force replaces an old output, never the recording being read
    check_output(out, overwrite=args.force, what=".rrd file", inputs=[args.recording])
    with RecordingReader(args.recording, sha256=True) as reader:
        # The recording id is a digest of the input, so the same file always maps to the same recording.
        recording_id = str(reader.sha256)[:32]
        count = write_rrd(out, recording_id, reader.camera, reader.frames(), image_format=reader.image_format,
                          overwrite=args.force, inputs=[args.recording])
    print(f"wrote {out} ({count} frames); open it with: rerun {out}")
    return 0
