"""``replay live SOURCE --out OUT.mcap [--track lm] [--spawn]``: record live, track as it comes, watch in Rerun.

The capture is ``recorder live``'s (its options too); the tracking and the view: ``replay/live.py``,
``replay/live_view.py``; docs/LIVE.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from handreplay.common.errors import InputError
from handreplay.recorder.live_args import add_capture_arguments, capture_options, check_source
from handreplay.tracking.catalogue import DEFAULT_PARTICLES, SHAPE_SOURCES, TRACKERS


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "live",
        help="record a camera, stream or video file live (as recorder live), track it as it comes (--track) and "
             "watch it in Rerun (--spawn, --connect, --serve-web, --rrd)",
        description=(
            "Record SOURCE as `recorder live` does (MediaPipe; OUT.partial.mcap while recording, OUT.mcap at a clean "
            "end). With --track, the tracker follows each frame as it is written and its run file is written beside "
            "the recording (OUT-TRACKER.run.mcap) with the lineage `replay run OUT.mcap` gives, and each frame's "
            "latency from capture to estimate. A live view never holds the capture up: a bounded queue drops the "
            "oldest frame from the view when the viewer is behind (docs/LIVE.md). Needs the detect extra."
        ),
    )
    add_capture_arguments(p)
    p.add_argument("--track", choices=TRACKERS, metavar="NAME", help="track the stream with NAME (e.g. lm, pf)")
    p.add_argument("--smooth", metavar="lag=N",
                   help="also a fixed-lag smoothed estimate, N frames behind (shown live, stored in the run file)")
    p.add_argument("--priors", type=Path, help="action priors (.npz) for pf and lm (default: the bundled ones)")
    p.add_argument("--particles", type=int, default=DEFAULT_PARTICLES, metavar="N",
                   help=f"particles of pf (default: {DEFAULT_PARTICLES})")
    p.add_argument("--seed", type=int, default=0, help="seed of the tracker's draws (default: 0)")
    p.add_argument("--shape", choices=SHAPE_SOURCES, help="hand shape (default: estimate, as replay run for a live "
                   "recording)")
    p.add_argument("--shape-model", type=Path, metavar="FILE", help="shape model (.npz) for --shape estimate")
    p.add_argument("--hand-length", type=float, metavar="MM", help="the hand's length in mm, when known")
    p.add_argument("--run-out", type=Path, metavar="RUN.mcap",
                   help="the run file (default: OUT-TRACKER.run.mcap beside the recording)")
    view = p.add_mutually_exclusive_group()
    view.add_argument("--spawn", action="store_true", help="show it live in a new Rerun viewer")
    view.add_argument("--connect", metavar="URL", help="show it live in a running Rerun viewer (e.g. "
                      "rerun+http://127.0.0.1:9876/proxy)")
    view.add_argument("--serve-web", action="store_true",
                      help="serve it live to a web browser (Rerun's web viewer; the address is printed)")
    view.add_argument("--rrd", type=Path, metavar="LIVE.rrd", help="write the live view to a Rerun file as it goes")
    p.add_argument("--web-port", type=int, default=9090, metavar="PORT", help="--serve-web: the web viewer's port "
                   "(default 9090)")
    p.add_argument("--grpc-port", type=int, default=9876, metavar="PORT",
                   help="--serve-web: the port of the gRPC server the web viewer reads (default 9876)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_source(args)
    if args.smooth is not None and args.track is None:
        raise InputError("--smooth needs --track (the smoothing is of the live estimate)")
    # numpy, cv2, mediapipe, numba and rerun: imported here, so that --help and argument errors answer at once.
    from handreplay.recorder.importers import video
    from handreplay.replay.live import spread, track_live
    from handreplay.replay.live_view import ViewSpec
    from handreplay.replay.pipeline import RunSpec

    options = capture_options(args)
    spec = None
    if args.track is not None:
        spec = RunSpec(tracker=args.track, priors=args.priors, particles=args.particles, seed=args.seed,
                       smooth=args.smooth, shape=args.shape, shape_model=args.shape_model,
                       hand_length=None if args.hand_length is None else args.hand_length / 1000.0,
                       out=args.run_out, force=args.force)
    mode = ("spawn" if args.spawn else "connect" if args.connect else "serve-web" if args.serve_web
            else "rrd" if args.rrd else "none")
    view = ViewSpec(mode, connect=args.connect, rrd=args.rrd, web_port=args.web_port, grpc_port=args.grpc_port)
    detect, close = video.mediapipe_detector(False, min_detection_confidence=args.min_detection_confidence,
                                             model_complexity=args.model_complexity)
    try:
        result = track_live(args.source, args.out, detect, options, spec, view,
                            announce=lambda line: print(f"replay live: {line}", file=sys.stderr, flush=True))
    finally:
        close()
    for note in result.notes[result.reported:]:
        print(f"replay live: {note}", file=sys.stderr)
    rec = result.recording
    print(f"wrote {rec.out}: {rec.frames} frames ({rec.stopped}), hand found in {rec.frames_with_hand}; {rec.dropped} "
          f"of {rec.captured} captured frames dropped; detection {spread(rec.detect_ms)}")
    if result.run_file is not None:
        print(f"wrote {result.run_file}: {len(result.latency_ms)} frames tracked by {args.track}; capture to estimate "
              f"{spread(result.latency_ms)}, beyond detection {spread(result.beyond_detection_ms)}")
    if result.viewed:
        where = result.url or (str(args.rrd) if args.rrd else view.mode)
        print(f"live view ({where}): {result.view_dropped} frames left out of the view (the viewer was behind)")
    return 0
