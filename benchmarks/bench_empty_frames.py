"""What a frame with nothing observed costs in ``replay run``, part by part (issue 23, class 7).

Run from the repository root: ``python benchmarks/bench_empty_frames.py [--frames 100000] [--tracker lm-free]``.

A recording of ``--frames`` frames where only 20 show keypoints (10 at the start, 10 halfway)
is written to a temporary folder, then run as ``replay run --no-rrd --no-timings`` does
(``replay.pipeline.run``), once with the Foxglove views and once without. Each part's CPU time
(``time.process_time``, which a busy shared machine disturbs far less than wall time) is summed
over the frames and printed per frame: reading the recording, the tracker's steps, every sink's
``add`` (the run file, the Foxglove views), and what is left (the runner's own work, the end of
the run). The run file's writer alone (``RunWriter.add`` on one empty-frame result repeated) is
timed last, without the pipeline around it.
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from handreplay.formats.recording import Recording, SequenceInfo
from handreplay.formats.recording_io import read_recording, write_recording
from handreplay.formats.recording_reader import Frame
from handreplay.formats.run_file import FrameResult, RunWriter
from handreplay.replay import pipeline, runner
from handreplay.tracking.lm_tracker import LMTracker
from handreplay.tracking.tracker import Observation

DEMO = ROOT / "recordings" / "demo.mcap"
SEEN = 10
"""Frames that show keypoints, at the start and again halfway."""


def empty_recording(path: Path, n_frames: int) -> None:
    """``n_frames`` frames at 30 fps, nothing observed but ``SEEN`` frames at the start and halfway."""
    demo = read_recording(DEMO)
    keypoints = np.zeros((n_frames, 21, 3), np.float32)
    keypoints[:SEEN] = demo.keypoints[:SEEN]
    keypoints[n_frames // 2:n_frames // 2 + SEEN] = demo.keypoints[SEEN:2 * SEEN]
    write_recording(path, Recording(keypoints=keypoints, timestamps_ns=np.arange(n_frames, dtype=np.int64) * 33_333_333,
                                    camera=demo.camera, shape=demo.shape,
                                    info=SequenceInfo(subject="bench", source="benchmark", fps=30.0)))


class _Clock:
    """CPU seconds per part, summed."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def timed(self, part: str, call: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.process_time()
            try:
                return call(*args, **kwargs)
            finally:
                self.seconds[part] += time.process_time() - t0
        return wrapper

    def frames(self, frames: Iterable[Frame]) -> Iterator[Frame]:
        it = iter(frames)
        while True:
            t0 = time.process_time()
            frame = next(it, None)
            self.seconds["read the recording"] += time.process_time() - t0
            if frame is None:
                return
            yield frame


def profile_run(recording: Path, out: Path, tracker: str, *, foxglove: bool) -> tuple[int, dict[str, float], float]:
    """(frames, CPU seconds per part, total CPU seconds) of one run."""
    clock = _Clock()
    real = runner.replay_frames

    def replay_frames(frames: Iterable[Frame], tracker_: Any, mask: np.ndarray, sinks: Any, **kwargs: Any) -> Any:
        tracker_.start = clock.timed("tracker", tracker_.start)
        tracker_.step = clock.timed("tracker", tracker_.step)
        for sink in sinks:
            sink.add = clock.timed(f"sink {type(sink).__name__}.add", sink.add)
        return real(clock.frames(frames), tracker_, mask, sinks, **kwargs)

    pipeline.replay_frames = replay_frames  # type: ignore[assignment]
    try:
        spec = pipeline.RunSpec(recording=recording, tracker=tracker, out=out, rerun="none", force=True,
                                timings=False, foxglove=foxglove)
        t0 = time.process_time()
        summary = pipeline.run(spec)
        total = time.process_time() - t0
    finally:
        pipeline.replay_frames = real  # type: ignore[assignment]
    return summary.frames, dict(clock.seconds), total


def writer_alone(n_frames: int) -> float:
    """CPU seconds a frame of ``RunWriter.add`` for an empty frame's result (lm-free's estimate), into memory."""
    demo = read_recording(DEMO)
    tracker = LMTracker(demo.camera, demo.shape)
    tracker.start(Observation.from_array(demo.keypoints[0]))
    estimate = tracker.step(Observation(np.zeros((21, 2)), np.zeros(21)))
    hidden, none = np.ones(21, bool), np.zeros(21, bool)
    results = [FrameResult(Frame(i, i * 33_333_333, np.zeros((21, 3), np.float32)), estimate, hidden, none, 0.0)
               for i in range(n_frames)]
    writer = RunWriter(io.BytesIO(), lineage={"input": {"path": "bench"}}, camera=demo.camera,
                       model_names=tracker.model_names, particles=False, fits=estimate.fits is not None, timings=False,
                       chunk_size=4 << 20, views=False)
    t0 = time.process_time()
    for result in results:
        writer.add(result)
    writer.finish({})
    return (time.process_time() - t0) / n_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--tracker", default="lm-free")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        recording = Path(tmp) / "empty.mcap"
        empty_recording(recording, args.frames)
        print(f"{args.frames} frames, {2 * SEEN} of them with keypoints; `replay run --tracker {args.tracker} "
              "--no-rrd --no-timings`, CPU microseconds a frame:")
        for foxglove in (True, False):
            n, parts, total = profile_run(recording, Path(tmp) / "run.mcap", args.tracker, foxglove=foxglove)
            print(f"  {'with' if foxglove else 'without'} the Foxglove views: {1e6 * total / n:7.1f} in all")
            for part, seconds in sorted(parts.items(), key=lambda kv: -kv[1]):
                print(f"    {part:<34} {1e6 * seconds / n:7.1f}")
            print(f"    {'the rest':<34} {1e6 * (total - sum(parts.values())) / n:7.1f}")
    print(f"RunWriter.add alone, an empty frame's result: {1e6 * writer_alone(min(args.frames, 20_000)):.1f}")


if __name__ == "__main__":
    main()
