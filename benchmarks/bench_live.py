"""``recorder live --realtime`` on a video file: frames dropped, detection time, and the latency from
capture to the written frame beyond detection (issue 25's targets: no drop while detection keeps up;
median <= 30 ms, p99 <= 100 ms beyond detection).

Run from the repository root: ``python benchmarks/bench_live.py [VIDEO] [--loops 5] [--model-complexity 0]``.
Default video: recordings/samples/clip.mp4 (a hand, 30 fps), played ``--loops`` times in a row. Needs
the detect extra (MediaPipe). Prints the machine's load: on a loaded machine detection falls behind
and frames drop, which is the policy working, not a fault.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from handreplay.recorder.importers.video import mediapipe_detector  # noqa: E402
from handreplay.recorder.live import LiveOptions, record_live  # noqa: E402

CLIP = Path(__file__).resolve().parent.parent / "recordings" / "samples" / "clip.mp4"


def _looped(src: Path, loops: int, out: Path) -> tuple[int, float]:
    capture = cv2.VideoCapture(str(src))
    fps = float(capture.get(cv2.CAP_PROP_FPS) or 30.0)
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(image)
    capture.release()
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    for _ in range(loops):
        for image in frames:
            writer.write(image)
    writer.release()
    return len(frames) * loops, fps


def _spread(values: list[float]) -> str:
    ordered = sorted(values)
    return f"median {statistics.median(ordered):.1f} ms, p99 {np.percentile(ordered, 99):.1f} ms"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("video", nargs="?", type=Path, default=CLIP)
    parser.add_argument("--loops", type=int, default=5)
    parser.add_argument("--model-complexity", type=int, choices=(0, 1), default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        video = Path(folder) / "looped.avi"
        frames, fps = _looped(args.video, args.loops, video)
        detect, close = mediapipe_detector(False, model_complexity=args.model_complexity)
        try:
            result = record_live(str(video), Path(folder) / "live.mcap", detect, LiveOptions(realtime=True),
                                 report=lambda line: None)
        finally:
            close()
    beyond = [lat - d for lat, d in zip(result.latency_ms, result.detect_ms, strict=True)]
    print(f"{args.video.name} x {args.loops}: {frames} frames at {fps:g} fps, MediaPipe model complexity "
          f"{args.model_complexity}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"  written {result.frames}, dropped {result.dropped} of {result.captured} captured")
    print(f"  detection:                          {_spread(result.detect_ms)}")
    print(f"  capture to written:                 {_spread(result.latency_ms)}")
    print(f"  capture to written beyond detection: {_spread(beyond)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
