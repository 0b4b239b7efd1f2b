"""``recorder live SOURCE --out OUT.mcap``: log a camera, stream or video file through MediaPipe as frames come.

The capture thread, the bounded queue, the crash-safe stream: ``recorder/live.py``.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from handreplay.common.errors import InputError
from handreplay.recorder.importers.options import add_camera_arguments


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "live",
        help="log a camera, RTSP/HTTP stream or video file through MediaPipe as its frames come (extra 'detect')",
        description=(
            "Read SOURCE with OpenCV (a camera index such as 0, a video file, an rtsp:// or http:// URL), detect "
            "the hand in each frame with MediaPipe and write the recording as frames arrive: chunk by chunk to "
            "OUT.partial.mcap, which `replay recover OUT.partial.mcap OUT.mcap` restores if the recorder is "
            "killed; on a clean end (the source ends, --duration, Ctrl-C) OUT.mcap is written and the partial "
            "file removed. When detection falls behind, the oldest queued frame is dropped (counted, reported, "
            "stored in the recording's handreplay.extra record). Needs pip install 'handreplay[detect]'."
        ),
    )
    p.add_argument("source", help="camera index (0, 1, ...), video file, or rtsp:// / http:// URL")
    p.add_argument("--out", type=Path, required=True, help="output .mcap file")
    p.add_argument("--detector", choices=("mediapipe",), default="mediapipe", help="2D detector (default mediapipe)")
    p.add_argument("--realtime", action="store_true",
                   help="read a video file at its own frame rate, as a camera delivers frames (default: as fast "
                   "as detection goes)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: the source's end)")
    p.add_argument("--queue", type=int, default=2, metavar="N",
                   help="frames waiting for the detector before the oldest is dropped (default 2: a frame waits "
                   "behind at most 2 others; more absorbs longer stalls, at the cost of latency)")
    p.add_argument("--images", choices=("jpeg", "png", "none"), default="jpeg",
                   help="store each frame as JPEG (default), PNG (lossless) or not at all")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality (default 90)")
    p.add_argument("--hand", choices=("any", "right", "left"), default="any",
                   help="which hand: the person's right or left, or any (highest handedness score; default)")
    p.add_argument("--selfie", action="store_true", help="the images are mirrored (selfie camera)")
    p.add_argument("--min-detection-confidence", type=float, default=0.5, help="MediaPipe's threshold (default 0.5)")
    p.add_argument("--model-complexity", type=int, choices=(0, 1), default=1, help="MediaPipe model (default 1)")
    p.add_argument("--fps", type=float, help="frame rate (default: the source's, else 30)")
    p.add_argument("--subject", default="unknown", help="subject name stored")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    add_camera_arguments(p, calibration=True)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.source.isdigit() and "://" not in args.source and not Path(args.source).is_file():
        # a missing file: one line at once, before MediaPipe loads
        raise InputError("no such video file (a camera is a number, a stream a URL)", args.source)
    # The recorder loads numpy, cv2 and mediapipe: imported here, so that --help and argument errors answer at once.
    from handreplay.recorder.importers import shared, video
    from handreplay.recorder.live import LiveOptions, record_live

    camera = None
    if any(getattr(args, k) is not None for k in ("calibration", "fx", "fy", "cx", "cy", "width", "height")):
        camera = shared.camera_from_args(args)
    settings = {"static_image_mode": False, "min_detection_confidence": args.min_detection_confidence,
                "model_complexity": args.model_complexity, "max_num_hands": 2}
    options = LiveOptions(hand=args.hand, selfie=args.selfie, fps=args.fps, camera=camera,
                          images=args.images != "none", image_format="png" if args.images == "png" else "jpeg",
                          jpeg_quality=args.jpeg_quality, duration=args.duration, realtime=args.realtime,
                          queue=args.queue, subject=args.subject, detector_settings=settings, force=args.force)
    detect, close = video.mediapipe_detector(False, min_detection_confidence=args.min_detection_confidence,
                                             model_complexity=args.model_complexity)
    try:
        result = record_live(args.source, args.out, detect, options)
    finally:
        close()
    print(f"wrote {result.out}: {result.frames} frames ({result.stopped}), hand found in {result.frames_with_hand}; "
          f"{result.dropped} of {result.captured} captured frames dropped; detection {_spread(result.detect_ms)}, "
          f"capture to written {_spread(result.latency_ms)}")
    return 0


def _spread(ms: list[float]) -> str:
    """Median and 99th percentile of per-frame times."""
    ordered = sorted(ms)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return f"{statistics.median(ordered):.1f} ms median, {p99:.1f} ms p99"
