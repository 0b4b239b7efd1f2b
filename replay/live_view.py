"""The live Rerun view of ``replay live``: frames, keypoints, images and the estimate as they come, never
holding up the capture.

The live loop (capture, detection, the tracker) only ever calls ``LiveViewer.offer``, which puts the item
in a bounded queue (``VIEW_QUEUE`` items) and returns at once; when the queue is full the *oldest*
waiting item is dropped from the view (counted in ``dropped``; the recording and the run file keep
every frame). A thread of its own takes the items and logs them (``RerunRunLogger`` with a block of
one frame when tracking, ``log_block`` of the recording's frames when not). Past that thread the Rerun
SDK buffers and sends from its own threads: a viewer that is slow or gone costs the SDK memory, not
the capture time. At the end ``close`` waits at most ``VIEWER_TIMEOUT_S`` for the viewer to take the
last data, then gives up on it with a warning.

Where the view goes: ``spawn`` (a new viewer), ``connect`` (a running one, probed first: nothing
answering is a warning and no view), ``serve-web`` (a gRPC server in this process and the web viewer
on ``WEB_PORT``), or ``rrd`` (an .rrd file as the view was logged, renamed into place at the end).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.formats.recording_io import Frame
from handreplay.formats.run_file import FrameResult, SmoothedFrame
from handreplay.tracking.camera import Camera

VIEW_QUEUE = 4
"""Items waiting for the view's thread before the oldest is dropped from the view: a few frames absorb a
slow log call; more would only show the viewer later frames later."""
VIEWER_TIMEOUT_S = 10.0
"""Most seconds ``close`` waits for the viewer to take the last data."""
WEB_PORT = 9090
"""The web viewer's port for ``serve-web`` (its gRPC server takes Rerun's default, 9876)."""
VIEW_MODES = ("none", "spawn", "connect", "serve-web", "rrd")
LATENCY_ENTITY = "perf/capture_to_estimate_ms"
"""Where each frame's latency from capture to estimate is plotted (beside the tracker's step time)."""


@dataclass(frozen=True)
class ViewSpec:
    """Where the live view goes (``VIEW_MODES``), with the viewer's URL for ``connect`` and the file for ``rrd``."""

    mode: str = "none"
    connect: str | None = None
    rrd: Path | None = None
    web_port: int = WEB_PORT
    queue: int = VIEW_QUEUE

    def check(self) -> None:
        if self.mode not in VIEW_MODES:
            raise InputError(f"the live view must be one of {', '.join(VIEW_MODES)}, got {self.mode!r}")
        if self.mode == "connect" and not self.connect:
            raise InputError("--connect needs the viewer's URL (e.g. rerun+http://127.0.0.1:9876/proxy)")
        if self.mode == "rrd" and (self.rrd is None or self.rrd.suffix != ".rrd"):
            raise InputError("the live Rerun file must end in .rrd", self.rrd)
        if self.queue < 1:
            raise InputError(f"the view's queue must hold at least 1 item, got {self.queue}")


class LiveViewer:
    """A live view (module docstring): ``offer`` items from the live loop, ``close`` at the end.

    ``model_names``: the tracker's models when tracking (the run's blueprint and logger), None to show the
    recording's frames only. ``notes`` gets the warnings (no display, no viewer answering, a viewer gone)."""

    def __init__(self, spec: ViewSpec, recording_id: str, *, model_names: tuple[str, ...] | None,
                 particles: bool, notes: list[str], image_format: str = "jpeg", force: bool = False) -> None:
        import rerun as rr

        from handreplay.replay.rerun_recording import blueprint, display_problem, open_stream, viewer_problem
        from handreplay.replay.rerun_run import run_blueprint

        spec.check()
        self.spec, self.notes, self.model_names, self.particles = spec, notes, model_names, particles
        self.image_format = image_format
        self.dropped = 0
        self.logged = 0
        self.url: str | None = None
        """The web viewer's address (``serve-web``)."""
        self._items: deque[tuple[str, Any]] = deque()
        self._ready = threading.Condition()
        self._closed = False
        self._camera: Camera | None = None
        self._tmp: Path | None = None
        self.stream: Any = None
        bp = run_blueprint(model_names, False, particles=particles) if model_names is not None else blueprint()
        where = {"spawn": "--spawn", "connect": f"--connect {spec.connect}"}.get(spec.mode, "")
        problem = display_problem() if spec.mode == "spawn" else (
            viewer_problem(str(spec.connect)) if spec.mode == "connect" else None)
        if problem is not None:
            notes.append(f"warning: {where}: {problem}; going on without a live view (the recording and the run "
                         "file are written)")
            return
        stream = open_stream(recording_id)
        if spec.mode == "spawn":
            stream.spawn(default_blueprint=bp)
        elif spec.mode == "connect":
            try:
                stream.connect_grpc(spec.connect, default_blueprint=bp)
            except RuntimeError as error:
                raise InputError(f"--connect {spec.connect}: {str(error).splitlines()[0]}") from None
        elif spec.mode == "serve-web":
            grpc = stream.serve_grpc(default_blueprint=bp)
            rr.serve_web_viewer(web_port=spec.web_port, open_browser=False, connect_to=grpc)
            self.url = f"http://localhost:{spec.web_port}/?url={grpc}"
        else:
            from handreplay.common.atomic import check_output

            assert spec.rrd is not None
            check_output(spec.rrd, overwrite=force, what=".rrd file")
            self._tmp = spec.rrd.with_name(f".{spec.rrd.name}.live.tmp")
            stream.set_sinks(rr.FileSink(str(self._tmp)), default_blueprint=bp)
        self.stream = stream
        self._thread = threading.Thread(target=self._run, name="live view", daemon=True)
        self._thread.start()

    @property
    def active(self) -> bool:
        return self.stream is not None

    def set_camera(self, camera: Camera) -> None:
        """The camera of the frames to come (known at the first frame); before the first ``offer``."""
        self._camera = camera

    def offer(self, kind: str, item: Any) -> None:
        """Queue ``item`` for the view without waiting: ``("frame", Frame)`` (a recording's frame, not tracked),
        ``("result", (FrameResult, latency ms))`` or ``("smoothed", SmoothedFrame)``; the oldest waiting item is
        dropped when the queue is full."""
        if self.stream is None:
            return
        with self._ready:
            if len(self._items) >= self.spec.queue:
                self._items.popleft()
                self.dropped += 1
            self._items.append((kind, item))
            self._ready.notify()

    def _run(self) -> None:
        from handreplay.replay.rerun_recording import log_block
        from handreplay.replay.rerun_run import RerunRunLogger

        logger: RerunRunLogger | None = None
        t0: int | None = None
        last_label: str | None = None
        while True:
            with self._ready:
                while not self._items and not self._closed:
                    self._ready.wait()
                if not self._items:
                    break
                kind, item = self._items.popleft()
            try:
                if self._camera is not None and logger is None and self.model_names is not None:
                    logger = RerunRunLogger(self.stream, self._camera, self.model_names, block_frames=1,
                                            image_format=self.image_format, has_truth=False,
                                            particles=self.particles)
                if kind == "frame":
                    frame: Frame = item
                    if t0 is None:
                        assert self._camera is not None
                        from handreplay.replay.rerun_recording import log_static_scene

                        log_static_scene(self.stream, self._camera)
                        t0 = frame.timestamp_ns
                    last_label = log_block(self.stream, [frame], t0, last_label, f"image/{self.image_format}")
                elif kind == "result" and logger is not None:
                    result, latency_ms = item
                    assert isinstance(result, FrameResult)
                    t0 = result.frame.timestamp_ns if t0 is None else t0
                    logger.add(result)
                    self.stream.set_time("frame", sequence=int(result.frame.index))
                    self.stream.set_time("time", duration=(result.frame.timestamp_ns - t0) * 1e-9)
                    import rerun as rr

                    self.stream.log(LATENCY_ENTITY, rr.Scalars(np.array([latency_ms])))
                elif kind == "smoothed" and logger is not None:
                    assert isinstance(item, SmoothedFrame)
                    logger.add_smoothed(item)
                self.logged += 1
            except Exception as error:  # noqa: BLE001 (a view that fails must not stop the recording)
                self.notes.append(f"warning: the live view stopped ({type(error).__name__}: {error})")
                with self._ready:
                    self._items.clear()
                    self._closed = True
                self.stream = None
                return
        if logger is not None:
            logger.close()

    def close(self) -> None:
        """Log what is queued, then wait at most ``VIEWER_TIMEOUT_S`` for the viewer (or the file) to take it."""
        if self.stream is None and self._tmp is None:
            return
        with self._ready:
            self._closed = True
            self._ready.notify()
        self._thread.join(timeout=VIEWER_TIMEOUT_S)
        stream = self.stream
        if stream is None:
            return
        if self.spec.mode == "rrd":
            from handreplay.replay.rerun_recording import finish_file_stream

            assert self._tmp is not None and self.spec.rrd is not None
            finish_file_stream(stream, self._tmp)
            self._tmp.replace(self.spec.rrd)
            return
        try:
            stream.flush(timeout_sec=VIEWER_TIMEOUT_S)
        except RuntimeError as error:
            from handreplay.replay.rerun_recording import abandon

            self.notes.append(f"warning: the Rerun viewer did not take the last data ({str(error).splitlines()[0][:200]})")
            abandon(stream)
