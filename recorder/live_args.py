"""The capture's command-line options, shared by ``recorder live`` and ``replay live`` (a command may not
import another: tests/test_command_leaves.py). Light: parsing them imports neither numpy nor OpenCV."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from handreplay.common.errors import InputError
from handreplay.recorder.importers.options import add_camera_arguments

if TYPE_CHECKING:
    from handreplay.recorder.live import LiveOptions


def add_capture_arguments(p: argparse.ArgumentParser) -> None:
    """The source, the output and the capture's options (``recorder live``'s, which ``replay live`` shares)."""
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


def check_source(args: argparse.Namespace) -> None:
    """A missing video file: one line at once, before MediaPipe loads."""
    if not args.source.isdigit() and "://" not in args.source and not Path(args.source).is_file():
        raise InputError("no such video file (a camera is a number, a stream a URL)", args.source)


def capture_options(args: argparse.Namespace) -> LiveOptions:
    """The ``LiveOptions`` of the parsed capture arguments (``add_capture_arguments``)."""
    from handreplay.recorder.importers import shared
    from handreplay.recorder.live import LiveOptions

    camera = None
    if any(getattr(args, k) is not None for k in ("calibration", "fx", "fy", "cx", "cy", "width", "height")):
        camera = shared.camera_from_args(args)
    settings = {"static_image_mode": False, "min_detection_confidence": args.min_detection_confidence,
                "model_complexity": args.model_complexity, "max_num_hands": 2}
    options = LiveOptions(hand=args.hand, selfie=args.selfie, fps=args.fps, camera=camera,
                          images=args.images != "none", image_format="png" if args.images == "png" else "jpeg",
                          jpeg_quality=args.jpeg_quality, duration=args.duration, realtime=args.realtime,
                          queue=args.queue, subject=args.subject, detector_settings=settings, force=args.force)
    return options
