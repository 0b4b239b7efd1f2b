"""``replay live SOURCE``: ``recorder live``'s capture with the tracker on the stream and a live Rerun view.

Why here: the tracker's set-up (``replay.pipeline``), the run file's sinks and the Rerun loggers are in
the ``replay`` layer, which ``recorder`` may not import (CONTRIBUTING.md, "Layers"). So ``recorder
live`` stays the capture-only tool, and this module composes its ``LiveSession`` with them.

One thread does detection and tracking, frame after frame: each frame the session writes to the
recording goes to the tracker at once (``runner.replay_frames``, as ``replay run`` drives it), so the
tracker sees exactly the frames of the recording. The capture thread's bounded queue is where frames
drop when detection plus tracking fall behind the source; a dropped frame is in neither file. Hence the
property ``tests/test_replay_live.py`` checks: the live run's estimates are those of ``replay run`` of
the recording it wrote, frame for frame.

The run file's lineage names the recording's sha256, known only once the recording is written: the
frames' results are kept in memory (``_Collect``) and the run file is written at the end, beside the
recording (``OUT-TRACKER.run.mcap``), with the lineage ``pipeline.prepare`` gives that recording (the
same record and run id as ``replay run``), plus ``live: true`` outside the run id; the summary's
``live`` record holds the capture's counts and every tracked frame's latency (schemas/RUNS.md).

Latency: from the frame's capture (``time.monotonic_ns`` in the capture thread) to the moment its
estimate reaches the sinks (``_Collect.add``, right after the tracker's step): queue wait, detection,
image encoding, the recording's write and the tracker's step. ``beyond_detection_ms`` subtracts the
frame's detection time: what this pipeline adds to the detector. Both go to the run file and the view.
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.atomic import check_output
from handreplay.common.errors import InputError
from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording import SequenceInfo
from handreplay.formats.recording_io import Frame
from handreplay.formats.run_file import FrameResult, RunWriter, SmoothedFrame
from handreplay.recorder.importers.video import Detector, default_camera_for
from handreplay.recorder.live import LiveFrame, LiveOptions, LiveResult, LiveSession, stop_on_signals
from handreplay.replay.defaults import KEPT_PER_MODEL
from handreplay.replay.live_view import LiveViewer, ViewSpec
from handreplay.replay.pipeline import RunSpec, check_spec, prepare, priors_path_of, shape_of
from handreplay.replay.runner import Summary, replay_frames, rngs, warm_up
from handreplay.replay.sinks import BaseSink, RunFileSink, Sink, end_run
from handreplay.replay.smoothing_sink import SmoothingSink, parse_smooth
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape, default_shape
from handreplay.tracking.registry import describe, make_tracker
from handreplay.tracking.supervisor import Supervisor, supervise

UNBOUNDED = 1 << 40
"""The frame range of a live run: the recording's length is not known while it is recorded."""


def run_path_for(out: Path, tracker: str) -> Path:
    """Where a live run's file goes by default: beside the recording, ``OUT-TRACKER.run.mcap``."""
    return out.with_name(f"{out.stem}-{tracker}.run.mcap")


@dataclass
class LiveRunResult:
    """What ``track_live`` did: the recording's ``LiveResult``, the run (None without tracking) and notes."""

    recording: LiveResult
    run_file: Path | None = None
    summary: Summary | None = None
    latency_ms: list[float] = field(default_factory=list)
    """Per tracked frame: capture to estimate."""
    beyond_detection_ms: list[float] = field(default_factory=list)
    """Per tracked frame: the latency less the frame's detection time."""
    view_dropped: int = 0
    """Frames left out of the live view (its queue was full)."""
    viewed: bool = False
    """Whether a live view was shown (or written)."""
    url: str | None = None
    notes: list[str] = field(default_factory=list)
    reported: int = 0
    """The first ``reported`` notes were given to ``report`` as they came."""


@dataclass(frozen=True)
class _Header:
    """What ``pipeline.shape_of`` reads of a recording (its info and shape), for a recording not yet written."""

    info: SequenceInfo
    shape: HandShape


def check_live_run(run: RunSpec) -> None:
    """``InputError`` for what a live run cannot do: hide or corrupt keypoints, a frame range, pacing."""
    if run.occlusion != "none" or run.corruption != "none" or run.frames is not None or run.realtime:
        raise InputError("a live run tracks the frames as they come: no --occlude, --corrupt, --frames or --realtime "
                         "(replay run the recording afterwards for those)")
    if run.smooth is not None and not run.smooth.startswith("lag"):
        raise InputError(f"a live run smooths with a fixed lag (--smooth lag=N), not {run.smooth!r}: the "
                         "fixed-interval smoother needs the whole run (replay run the recording with --smooth)")


def live_tracker(run: RunSpec, camera: Camera, info: SequenceInfo, shape_model: Any = None) -> Supervisor:
    """The tracker ``pipeline.prepare`` builds for a recording with ``camera`` and ``info`` (and the default
    shape, as live recordings store): the same call, so the run's settings and draws are ``replay run``'s."""
    priors_path = priors_path_of(run)
    priors = load_priors(priors_path) if priors_path is not None else None
    tracker_rng, _ = rngs(run.seed)
    choice = shape_of(run, _Header(info, default_shape()), shape_model)  # type: ignore[arg-type]
    try:
        inner = make_tracker(run.tracker, camera, choice.initial, priors.models() if priors else None, tracker_rng,
                             n_particles=run.particles, pose_prior=priors.pose_prior() if priors else None)
        return supervise(inner, source=choice.source, model=choice.model, hand_length=run.hand_length,
                         recovery=run.recovery, finger_prior=choice.finger_prior, outliers=run.outliers)
    except ValueError as error:
        raise InputError(str(error)) from None


class _Collect(BaseSink):
    """The live run's sink: measures each frame's latency as its estimate arrives, keeps every frame's result
    and smoothed frame for the run file (written once the recording is), and offers them to the view."""

    def __init__(self, captured: dict[int, tuple[int, float]], viewer: LiveViewer | None) -> None:
        self.captured = captured
        self.viewer = viewer
        self.events: list[tuple[str, Any]] = []
        self.last_index = -1
        self.latency_ms: list[float] = []
        self.beyond_detection_ms: list[float] = []

    def untracked(self, frame: Frame) -> None:
        """After each frame (``replay_frames``' progress): one the tracker did not take (before its start, no
        hand in view) is still shown, as a recording's frame."""
        if frame.index != self.last_index:
            self.captured.pop(frame.index, None)
            if self.viewer is not None:
                self.viewer.offer("frame", frame)

    def add(self, result: FrameResult) -> None:
        self.last_index = result.frame.index
        captured_ns, detect_ms = self.captured.pop(result.frame.index)
        latency = (time.monotonic_ns() - captured_ns) / 1e6
        self.latency_ms.append(latency)
        self.beyond_detection_ms.append(latency - detect_ms)
        self.events.append(("result", result))
        if self.viewer is not None:
            self.viewer.offer("result", (result, latency))

    def add_smoothed(self, frame: SmoothedFrame) -> None:
        self.events.append(("smoothed", frame))
        if self.viewer is not None:
            self.viewer.offer("smoothed", frame)


class _LiveRunFileSink(RunFileSink):
    """The run writer's sink that also stores the summary's ``live`` record."""

    def __init__(self, writer: RunWriter, *, timings: bool, record: dict[str, Any]) -> None:
        super().__init__(writer, timings=timings)
        self.record = record

    def finish(self, summary: Summary) -> None:
        record = summary.to_dict(timings=self.timings)
        record["live"] = self.record
        self.writer.finish(record)


def _frames(live: Iterator[LiveFrame], captured: dict[int, tuple[int, float]],
            last: list[Frame] | None = None) -> Iterator[Frame]:
    """The session's frames as a recording reader gives them, with their capture times kept for ``_Collect``
    (and the frame last handed over in ``last[0]``)."""
    for f in live:
        captured[f.index] = (f.captured_ns, f.detect_ms)
        frame = Frame(f.index, f.timestamp_ns, f.keypoints, image=f.image)
        if last is not None:
            last[:] = [frame]
        yield frame


def track_live(source: str, out: Path, detector: Detector, options: LiveOptions, run: RunSpec | None,
               view: ViewSpec | None = None, *, report: Callable[[str], None] = lambda line: print(line, file=sys.stderr),
               announce: Callable[[str], None] | None = None) -> LiveRunResult:
    """Record ``source`` into ``out`` as ``recorder live`` does; with ``run`` (a ``RunSpec`` whose tracker,
    priors, seed, shape and smoothing are used; its ``out`` the run file, default ``run_path_for``) track it as
    it comes; show it in ``view`` (module docstring). ``announce`` gets the kernel compile's line."""
    view = view or ViewSpec()
    view.check()
    notes: list[str] = []
    if run is not None:
        run = replace(run, recording=out, out=run.out or run_path_for(out, run.tracker), rerun="none",
                      runs_dir=None)
        check_spec(run)
        check_live_run(run)
        assert run.out is not None
        if run.out.suffix != ".mcap":
            raise InputError("the run file must end in .mcap", run.out)
        check_output(run.out, overwrite=run.force, what="run file", inputs=[out])
        smooth = parse_smooth(run.smooth)
        if smooth is not None and not describe(run.tracker).can_smooth:
            raise InputError(f"--smooth needs a tracker that filters under the learnt prior (pf, lm and their "
                             f"variants but the -thesis ones), not {run.tracker}")
    session = LiveSession(source, out, detector, options, report=report, command="replay live")
    compiled, shape_model, model_names = 0.0, None, None
    viewer = None
    try:
        if run is not None:  # compile before the first frame comes: no frame's latency may include it
            shape_model = _shape_model(run, session.info)
            probe = live_tracker(run, options.camera or default_camera_for(640, 480), session.info, shape_model)
            compiled = warm_up(probe, options.camera or default_camera_for(640, 480), announce=announce)
            model_names = tuple(probe.model_names)
        if view.mode != "none":  # opened before the capture starts: spawning a viewer takes seconds
            viewer = LiveViewer(view, out.stem, model_names=model_names,
                                particles=run is not None and describe(run.tracker).has_particles, notes=notes,
                                image_format=options.image_format, force=options.force)
    except BaseException:
        session.release()
        raise
    if viewer is not None:
        if viewer.url is not None:
            report(f"replay live: the live view is at {viewer.url} (for as long as this command runs)")
        for note in notes:  # no viewer: said now, not after the recording
            report(f"replay live: {note}")
    reported = len(notes)
    summary: Summary | None = None
    collect: _Collect | None = None
    tracker: Supervisor | None = None
    error: InputError | None = None
    captured: dict[int, tuple[int, float]] = {}
    last: list[Frame] = []
    with stop_on_signals(session.stop, session.signals):
        frames = _frames(session.frames(), captured, last)
        first = next(frames, None)
        camera = session.camera or default_camera_for(640, 480)
        if viewer is not None:
            viewer.set_camera(camera)
        if first is not None and run is not None:
            tracker = live_tracker(run, camera, session.info, shape_model)
            collect = _Collect(captured, viewer)
            sinks: list[Sink] = [collect]
            smooth = parse_smooth(run.smooth)
            if smooth is not None:
                shape_of_run = tracker
                sinks.append(SmoothingSink(smooth, camera, lambda: shape_of_run.shape, (collect,)))
            try:
                summary = replay_frames(_chain(first, frames), tracker, np.broadcast_to(np.False_, (UNBOUNDED, 21)),
                                        sinks, frame_range=(0, UNBOUNDED), camera_project=camera.project,
                                        kept_particles=(run.kept_particles, KEPT_PER_MODEL),
                                        progress=lambda _: collect.untracked(last[0]) if collect else None)
                summary.compile_seconds += compiled
                end_run(sinks, summary)
            except InputError as problem:
                error = problem
        elif first is not None:
            for frame in _chain(first, frames):
                if viewer is not None:
                    viewer.offer("frame", frame)
    if viewer is not None:
        viewer.close()
    result = LiveRunResult(session.finish(), notes=notes, reported=reported)
    if viewer is not None:
        result.view_dropped, result.url, result.viewed = viewer.dropped, viewer.url, viewer.active
    if error is not None:
        raise InputError(f"{error.message}; the recording {out} is written, no run file") from None
    if run is None or summary is None or collect is None or tracker is None:
        return result
    result.summary, result.latency_ms = summary, collect.latency_ms
    result.beyond_detection_ms = collect.beyond_detection_ms
    result.run_file = _write_run(run, tracker, summary, collect, result, notes)
    return result


def _chain(first: Frame, rest: Iterator[Frame]) -> Iterator[Frame]:
    yield first
    yield from rest


def _shape_model(run: RunSpec, info: SequenceInfo) -> Any:
    """The shape-model file the run uses (loaded once: the probe and the tracker share it), or None."""
    choice = shape_of(run, _Header(info, default_shape()))  # type: ignore[arg-type]
    return choice.file


def _write_run(run: RunSpec, tracker: Supervisor, summary: Summary, collect: _Collect, result: LiveRunResult,
               notes: list[str]) -> Path:
    """The run file, beside the finished recording, with the lineage ``replay run`` gives that recording."""
    from handreplay.formats.run_file import open_run

    prepared = prepare(run)
    notes += prepared.notes
    if prepared.tracker.settings() != tracker.settings():  # the lineage must describe the tracker that ran
        raise RuntimeError("the live tracker's settings differ from those replay run would use: "
                           f"{tracker.settings()} against {prepared.tracker.settings()}")
    lineage = {**prepared.lineage, "live": True}
    rec = result.recording
    record = {"captured_frames": rec.captured, "dropped_frames": rec.dropped, "frames_tracked": len(collect.latency_ms),
              "latency_ms": [round(v, 3) for v in collect.latency_ms],
              "beyond_detection_ms": [round(v, 3) for v in collect.beyond_detection_ms],
              "view_dropped_frames": result.view_dropped}
    if not run.timings:
        record = {k: v for k, v in record.items() if k not in ("latency_ms", "beyond_detection_ms")}
    info = describe(run.tracker)
    with prepared, ExitStack() as stack:
        writer = stack.enter_context(open_run(
            prepared.out, lineage=lineage, camera=prepared.reader.camera, model_names=tracker.model_names,
            particles=info.has_particles and run.save_particles, fits=info.has_fits, timings=run.timings,
            overwrite=run.force, inputs=prepared.inputs, views=run.foxglove, smoothed=run.smooth is not None))
        sinks: list[Sink] = [_LiveRunFileSink(writer, timings=run.timings, record=record)]
        if run.foxglove:
            from handreplay.replay.run_foxglove import FoxgloveViews

            sinks.append(FoxgloveViews(writer, timings=run.timings, shape=prepared.reader.shape,
                                       scene_particles=run.scene_particles))
        for kind, item in collect.events:
            for sink in sinks:
                sink.add(item) if kind == "result" else sink.add_smoothed(item)
        end_run(sinks, summary)
    return prepared.out


def spread(ms: list[float]) -> str:
    """Median and 99th percentile of per-frame times, for the user."""
    if not ms:
        return "-"
    return f"{statistics.median(ms):.1f} ms median, {float(np.percentile(ms, 99)):.1f} ms p99"
