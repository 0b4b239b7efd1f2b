"""What ``replay run`` spends on a frame beside the tracker, part by part, and on a frame with nothing observed.

Run from the repository root: ``python benchmarks/bench_empty_frames.py [--frames 100000] [--tracker lm-free]
[--rrd] [--demo-frames N] [--against CHECKOUT [--rounds R]]`` (issue 23 class 7, issue 26 item 2).

A recording of ``--frames`` frames where only 20 show keypoints (10 at the start, 10 halfway)
is written to a temporary folder, then run as ``replay run --no-timings`` does
(``replay.pipeline.run``; ``--no-rrd`` unless ``--rrd``), once with the Foxglove views and once
without; ``--demo-frames N`` also runs the demo's first N frames (with the views). Each part's CPU
time is summed over the frames and printed per frame: reading the recording, the tracker's own
step, the supervisor's work around it (gate, recovery check, shape), every sink's ``add`` and
``close`` (the run file, the Foxglove views, the Rerun log, which logs its blocks there), and what
is left (the runner's own work, the end of the run). Parts are the main thread's CPU time
(``time.thread_time``), the total the process's (``time.process_time``, Rerun's and the
compressor's threads included): on a busy shared machine both vary far less than wall time.

``--against CHECKOUT`` measures another checkout's code (a worktree of main, say) the same way, in
child processes alternating with this one's (each first in turn, so that a drifting load cancels),
``--rounds`` times, and prints each part's median for both and the ratio this / other (below 1: this
code is cheaper); the parts neither changed are the control of the noise. The run file's writer
alone (``RunWriter.add`` on one empty-frame result repeated) is timed last, without the pipeline
around it (not with ``--against``).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CODE_ENV = "HANDREPLAY_BENCH_CODE"
"""The checkout whose code a child process of ``--against`` imports (its ``handreplay`` package)."""
sys.path.insert(0, os.environ.get(CODE_ENV) or str(ROOT))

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
    """The main thread's CPU seconds per part, summed."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.process = 0.0
        """The process's CPU seconds over the frames and the sinks' ends (the set-up and compile left out)."""

    def process_timed(self, call: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.process_time()
            try:
                return call(*args, **kwargs)
            finally:
                self.process += time.process_time() - t0
        return wrapper

    def timed(self, part: str, call: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.thread_time()
            try:
                return call(*args, **kwargs)
            finally:
                self.seconds[part] += time.thread_time() - t0
        return wrapper

    def frames(self, frames: Iterable[Frame]) -> Iterator[Frame]:
        it = iter(frames)
        while True:
            t0 = time.thread_time()
            frame = next(it, None)
            self.seconds["read the recording"] += time.thread_time() - t0
            if frame is None:
                return
            yield frame


def profile_run(recording: Path, out: Path, tracker: str, *, foxglove: bool, rrd: bool = False,
                frames: str | None = None) -> tuple[int, dict[str, float], float]:
    """(frames, main-thread CPU seconds per part, process CPU seconds in all) of one run's frames and end (its
    set-up, the recording's first read and the kernels' warm-up left out)."""
    clock = _Clock()
    real = runner.replay_frames

    def replay_frames(frames: Iterable[Frame], tracker_: Any, mask: np.ndarray, sinks: Any, **kwargs: Any) -> Any:
        inner = getattr(tracker_, "tracker", None)  # the supervisor's tracker: its own step, timed apart
        if inner is not None:
            inner.start = clock.timed("tracker step", inner.start)
            inner.step = clock.timed("tracker step", inner.step)
        tracker_.start = clock.timed("supervised step", tracker_.start)
        tracker_.step = clock.timed("supervised step", tracker_.step)
        for sink in sinks:
            sink.add = clock.timed(f"sink {type(sink).__name__}.add", sink.add)
            sink.close = clock.process_timed(clock.timed(f"sink {type(sink).__name__}.close", sink.close))
        return clock.process_timed(real)(clock.frames(frames), tracker_, mask, sinks, **kwargs)

    pipeline.replay_frames = replay_frames  # type: ignore[assignment]
    try:
        spec = pipeline.RunSpec(recording=recording, tracker=tracker, out=out, rerun="file" if rrd else "none",
                                rrd=out.with_suffix(".rrd") if rrd else None, force=True, timings=False,
                                foxglove=foxglove, frames=frames)
        summary = pipeline.run(spec)
    finally:
        pipeline.replay_frames = real  # type: ignore[assignment]
    parts = dict(clock.seconds)
    if "tracker step" in parts:  # the supervisor's work beside its tracker's step
        parts["supervisor"] = parts.pop("supervised step") - parts["tracker step"]
    return summary.frames, parts, clock.process


def measure(frames: int, tracker: str, *, rrd: bool, demo_frames: int, tmp: Path) -> dict[str, dict[str, Any]]:
    """Per case (the empty recording with and without the views, the demo): frames, CPU us a frame per part
    and in all."""
    recording = tmp / "empty.mcap"
    empty_recording(recording, frames)
    cases = [("empty frames, with the Foxglove views", recording, True, None),
             ("empty frames, without the Foxglove views", recording, False, None)]
    if demo_frames:
        cases.append((f"the demo's first {demo_frames} frames, with the views", DEMO, True, f"0:{demo_frames}"))
    out = {}
    for name, path, foxglove, frame_range in cases:
        n, parts, total = profile_run(path, tmp / "run.mcap", tracker, foxglove=foxglove, rrd=rrd, frames=frame_range)
        per = {part: 1e6 * seconds / n for part, seconds in parts.items()}
        per["the rest"] = 1e6 * total / n - sum(per.values())
        out[name] = {"frames": n, "parts": per, "total": 1e6 * total / n}
    return out


def print_case(name: str, case: dict[str, Any]) -> None:
    print(f"  {name} ({case['frames']} frames): {case['total']:7.1f} in all")
    for part, us in sorted(case["parts"].items(), key=lambda kv: -kv[1]):
        print(f"    {part:<40} {us:7.1f}")


def against(other: Path, argv: list[str], rounds: int) -> None:
    """This checkout's code against ``other``'s: ``rounds`` pairs of child processes, alternating, medians."""
    results: dict[str, list[dict[str, Any]]] = {"other": [], "this": []}
    for r in range(rounds):
        pair = (("other", other), ("this", ROOT))
        for label, code in pair if r % 2 == 0 else pair[::-1]:  # either first in turn: a load that drifts cancels
            env = {**os.environ, CODE_ENV: str(code)}
            done = subprocess.run([sys.executable, __file__, *argv, "--json"], env=env, capture_output=True,
                                  text=True, check=True)
            results[label].append(json.loads(done.stdout.strip().splitlines()[-1]))
    print(f"CPU microseconds a frame, median of {rounds} alternating runs each; this = {ROOT}, other = {other}; "
          f"load average {os.getloadavg()[0]:.2f}:")

    def median(name: str, label: str, part: str | None) -> float:
        return statistics.median(r[name]["total"] if part is None else r[name]["parts"].get(part, 0.0)
                                 for r in results[label])

    for name in results["this"][0]:
        parts = sorted({p for label in results for r in results[label] for p in r[name]["parts"]},
                       key=lambda p: -median(name, "other", p))
        print(f"  {name}:")
        print(f"    {'part':<40} {'other':>8} {'this':>8} {'this/other':>10}")
        for part in [None, *parts]:
            a, b = median(name, "other", part), median(name, "this", part)
            ratio = f"{b / a:10.2f}" if a > 1.0 else f"{'-':>10}"
            print(f"    {part or 'in all':<40} {a:8.1f} {b:8.1f} {ratio}")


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
    parser.add_argument("--rrd", action="store_true", help="also write the .rrd (the Rerun log's sink)")
    parser.add_argument("--demo-frames", type=int, default=0, help="also run the demo's first N frames (0: not)")
    parser.add_argument("--against", type=Path, help="another checkout to compare with, in child processes")
    parser.add_argument("--rounds", type=int, default=3, help="alternating runs of each code with --against")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # a child of --against
    args = parser.parse_args()
    if args.against is not None:
        argv = [f"--frames={args.frames}", f"--tracker={args.tracker}", f"--demo-frames={args.demo_frames}"]
        against(args.against.resolve(), argv + (["--rrd"] if args.rrd else []), args.rounds)
        return
    with tempfile.TemporaryDirectory() as tmp:
        results = measure(args.frames, args.tracker, rrd=args.rrd, demo_frames=args.demo_frames, tmp=Path(tmp))
    if args.json:
        print(json.dumps(results))
        return
    print(f"`replay run --tracker {args.tracker} --no-timings{'' if args.rrd else ' --no-rrd'}`, CPU microseconds "
          f"a frame; {2 * SEEN} of the {args.frames} empty recording's frames have keypoints:")
    for name, case in results.items():
        print_case(name, case)
    print(f"RunWriter.add alone, an empty frame's result: {1e6 * writer_alone(min(args.frames, 20_000)):.1f}")


if __name__ == "__main__":
    main()
