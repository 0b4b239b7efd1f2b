"""``recorder live SOURCE --out OUT.mcap``: log a camera, stream or video file through MediaPipe as frames come.

The capture thread, the bounded queue, the crash-safe stream: ``recorder/live.py``.
"""

from __future__ import annotations

import argparse
import statistics

from handreplay.recorder.live_args import add_capture_arguments, capture_options, check_source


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
    add_capture_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_source(args)
    # The recorder loads numpy, cv2 and mediapipe: imported here, so that --help and argument errors answer at once.
    from handreplay.recorder.importers import video
    from handreplay.recorder.live import record_live

    options = capture_options(args)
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
