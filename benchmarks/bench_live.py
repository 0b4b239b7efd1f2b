"""``recorder live --realtime`` / ``replay live --realtime --track lm`` on a video file: frames dropped,
detection time, and the latency from capture to the written frame (or, tracking, to the estimate)
beyond detection (issue 25's targets: no drop while detection keeps up; median <= 30 ms, p99 <= 100 ms
beyond detection).

Run from the repository root::

    python benchmarks/bench_live.py [VIDEO] [--loops 5] [--model-complexity 0]     # MediaPipe, no tracker
    python benchmarks/bench_live.py --detector recorded --track lm [--frames 300] [--rrd]   # a detector that keeps up

MediaPipe (the detect extra) plays VIDEO (default recordings/samples/clip.mp4, a hand at 30 fps)
``--loops`` times in a row. ``--detector recorded`` plays a 640 x 480 video at 30 fps whose frames carry
their index and answers each with the demo recording's keypoints (``replay/live_source.py``): detection
in well under a millisecond, so what is measured is the live path itself (capture, queue, recording,
tracker). ``--track NAME`` runs the tracker on the stream as ``replay live --track`` does
(``replay/live.py``); ``--rrd`` adds the live view (into an .rrd file, as ``replay live --rrd``).
Prints the machine's load: on a loaded machine detection falls behind and frames drop, which is the
policy working, not a fault.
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

from handreplay.formats.recording_io import read_recording  # noqa: E402
from handreplay.recorder.importers.video import mediapipe_detector  # noqa: E402
from handreplay.recorder.live import LiveOptions  # noqa: E402
from handreplay.replay.live import track_live  # noqa: E402
from handreplay.replay.live_source import RecordedDetector, coded_video  # noqa: E402
from handreplay.replay.live_view import ViewSpec  # noqa: E402
from handreplay.replay.pipeline import BUNDLED_DEMO, RunSpec  # noqa: E402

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
    parser.add_argument("--detector", choices=("mediapipe", "recorded"), default="mediapipe")
    parser.add_argument("--frames", type=int, default=300, help="frames of the recorded detector's video")
    parser.add_argument("--track", metavar="TRACKER", help="run this tracker on the stream (replay live --track)")
    parser.add_argument("--rrd", action="store_true", help="also the live view, into an .rrd file (replay live --rrd)")
    parser.add_argument("--no-images", action="store_true", help="store no images (default: JPEG, as recorder live)")
    args = parser.parse_args()
    options = LiveOptions(realtime=True, images=not args.no_images)
    with tempfile.TemporaryDirectory() as folder:
        if args.detector == "recorded":
            keypoints = read_recording(BUNDLED_DEMO).keypoints
            n = min(args.frames, len(keypoints))
            video, fps, frames = coded_video(Path(folder) / "coded.avi", n, 640, 480, 30.0), 30.0, n
            detect, close = RecordedDetector(keypoints, 640, 480), (lambda: None)
            what = f"coded video of the demo's keypoints: {frames} frames at {fps:g} fps, recorded-keypoints detector"
        else:
            video = Path(folder) / "looped.avi"
            frames, fps = _looped(args.video, args.loops, video)
            detect, close = mediapipe_detector(False, model_complexity=args.model_complexity)
            what = (f"{args.video.name} x {args.loops}: {frames} frames at {fps:g} fps, MediaPipe model complexity "
                    f"{args.model_complexity}")
        try:
            spec = RunSpec(tracker=args.track) if args.track else None
            view = ViewSpec("rrd", rrd=Path(folder) / "live.rrd") if args.rrd else ViewSpec()
            result = track_live(str(video), Path(folder) / "live.mcap", detect, options, spec, view,
                                report=lambda line: None)
        finally:
            close()
    rec = result.recording
    print(f"{what}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"  written {rec.frames}, dropped {rec.dropped} of {rec.captured} captured")
    print(f"  detection:                           {_spread(rec.detect_ms)}")
    beyond = [lat - d for lat, d in zip(rec.latency_ms, rec.detect_ms, strict=True)]
    print(f"  capture to written:                  {_spread(rec.latency_ms)}")
    print(f"  capture to written beyond detection: {_spread(beyond)}")
    if args.rrd:
        print(f"  live view (.rrd): {result.view_dropped} frames left out of the view")
    if result.summary is not None:
        print(f"  {args.track}: {len(result.latency_ms)} frames tracked")
        print(f"  capture to estimate:                  {_spread(result.latency_ms)}")
        print(f"  capture to estimate beyond detection: {_spread(result.beyond_detection_ms)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
