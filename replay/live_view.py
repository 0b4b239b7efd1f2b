"""The live Rerun view of ``replay live``: frames, keypoints, images and the estimate as they come, never
holding up the capture.

The live loop (capture, detection, the tracker) only ever calls ``LiveViewer.offer``, which puts the item
in a bounded queue (``VIEW_QUEUE`` items) and returns at once; when the queue is full the *oldest*
waiting item is dropped from the view (counted in ``dropped``; the recording and the run file keep
every frame). A thread of its own takes whatever waits, at most every ``VIEW_INTERVAL_S``, and logs it
as one block (``RerunRunLogger``'s columns for tracked frames, ``log_block`` for the recording's frames
the tracker did not take or, without a tracker, all of them). Past that thread the Rerun
SDK buffers and sends from its own threads: a viewer that is slow or gone costs the SDK memory, not
the capture time. At the end ``close`` waits at most ``VIEWER_TIMEOUT_S`` for the viewer to take the
last data, then gives up on it with a warning.

Where the view goes: ``spawn`` (a new viewer), ``connect`` (a running one, probed first: nothing
answering is a warning and no view), ``serve-web`` (a gRPC server in this process and the web viewer
on ``WEB_PORT``), or ``rrd`` (an .rrd file as the view was logged, renamed into place at the end).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.formats.recording_io import Frame
from handreplay.formats.run_file import FrameResult, SmoothedFrame
from handreplay.replay.rerun_run import LIVE_BANDS_EVERY, RerunRunLogger
from handreplay.tracking.camera import Camera

VIEW_QUEUE = 8
"""Items waiting for the view's thread before the oldest is dropped from the view (a quarter of a second
at 30 fps): the thread logs whatever waits as one block, so a slow block makes the next one bigger and
cheaper per frame, and a frame is shown at most this many frames late."""
VIEW_INTERVAL_S = 0.1
"""Least time between two batches the view's thread logs: ten updates a second look live, and logging
three frames at once costs little more than one; every update taken from the tracker's thread (Python's
lock, two cores) is latency added to the capture."""
VIEWER_TIMEOUT_S = 10.0
"""Most seconds ``close`` waits for the viewer to take the last data."""
WEB_PORT = 9090
"""The web viewer's port for ``serve-web``."""
GRPC_PORT = 9876
"""The port of the gRPC server the web viewer reads from (``serve-web``; Rerun's default)."""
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
    grpc_port: int = GRPC_PORT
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
        if self.mode == "serve-web":
            for port, option in ((self.web_port, "--web-port"), (self.grpc_port, "--grpc-port")):
                problem = port_problem(port)
                if problem is not None:
                    raise InputError(f"--serve-web: {problem} (choose another with {option})")


def port_problem(port: int) -> str | None:
    """Why this process cannot serve on TCP ``port`` (None when it can): Rerun's gRPC server fails on a port in
    use with a log line only, after the recording has started, so it is asked before."""
    import socket

    if not 1 <= port <= 65535:
        return f"port {port} is not a TCP port (1 to 65535)"
    with socket.socket() as probe:
        try:
            probe.bind(("0.0.0.0", port))
        except OSError as error:
            return f"port {port} is in use ({error.strerror or error})"
    return None


class LiveViewer:
    """A live view (module docstring): ``offer`` items from the live loop, ``close`` at the end.

    ``model_names``: the tracker's models when tracking (the run's blueprint and logger), None to show the
    recording's frames only. ``notes`` gets the warnings (no display, no viewer answering, a viewer gone)."""

    def __init__(self, spec: ViewSpec, recording_id: str, *, model_names: tuple[str, ...] | None,
                 particles: bool, notes: list[str], image_format: str = "jpeg", force: bool = False) -> None:
        import rerun as rr

        from handreplay.replay.rerun_recording import (
            attach_file_sink,
            blueprint,
            display_problem,
            open_stream,
            viewer_problem,
        )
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
        self._t0: int | None = None
        self._last_label: str | None = None
        self._logger: _BatchLogger | None = None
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
            grpc = stream.serve_grpc(grpc_port=spec.grpc_port, default_blueprint=bp)
            rr.serve_web_viewer(web_port=spec.web_port, open_browser=False, connect_to=grpc)
            self.url = f"http://localhost:{spec.web_port}/?url={grpc}"
        else:
            from handreplay.common.atomic import check_output

            assert spec.rrd is not None
            check_output(spec.rrd, overwrite=force, what=".rrd file")
            self._tmp = spec.rrd.with_name(f".{spec.rrd.name}.live.tmp")
            attach_file_sink(stream, self._tmp, bp)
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
        """The view's thread: take every waiting item at once and log them as one block (a block's cost is
        mostly per call: lm's frame costs 36 ms logged alone, 10 ms in blocks of 4, on 2 loaded cores)."""
        next_batch = 0.0
        while True:
            with self._ready:
                while not self._closed and (not self._items or time.monotonic() < next_batch):
                    self._ready.wait(max(next_batch - time.monotonic(), 0.0) if self._items else None)
                if not self._items:
                    break
                batch = list(self._items)
                self._items.clear()
            next_batch = time.monotonic() + VIEW_INTERVAL_S
            try:
                self._log(batch)
            except Exception as error:  # noqa: BLE001 (a view that fails must not stop the recording)
                self.notes.append(f"warning: the live view stopped ({type(error).__name__}: {error})")
                with self._ready:
                    self._items.clear()
                    self._closed = True
                self.stream = None
                return
        if self._logger is not None:
            self._logger.close()

    def _log(self, batch: list[tuple[str, Any]]) -> None:
        import rerun as rr

        from handreplay.replay.rerun_recording import log_block, log_static_scene, timeline_columns

        frames: list[Frame] = [item for kind, item in batch if kind == "frame"]
        results: list[tuple[FrameResult, float]] = [item for kind, item in batch if kind == "result"]
        smoothed: list[SmoothedFrame] = [item for kind, item in batch if kind == "smoothed"]
        if self._t0 is None:
            first = frames[0] if frames else results[0][0].frame if results else None
            if first is None:
                return
            assert self._camera is not None
            self._t0 = first.timestamp_ns
            if self.model_names is None:
                log_static_scene(self.stream, self._camera)
            else:
                self._logger = _BatchLogger(self.stream, self._camera, self.model_names, block_frames=1 << 30,
                                            image_format=self.image_format, has_truth=False, particles=self.particles,
                                            t0_ns=self._t0)
        if frames:
            self._last_label = log_block(self.stream, frames, self._t0, self._last_label, f"image/{self.image_format}")
        if self._logger is not None:
            for result, _ in results:
                self._logger.add(result)
            for frame in smoothed:
                self._logger.add_smoothed(frame)
            self._logger.flush_batch()
        if results:
            index = np.array([r.frame.index for r, _ in results], dtype=np.int64)
            seconds = np.array([(r.frame.timestamp_ns - self._t0) * 1e-9 for r, _ in results])
            self.stream.send_columns(LATENCY_ENTITY, indexes=timeline_columns(index, seconds),
                                     columns=rr.Scalars.columns(scalars=np.array([lat for _, lat in results])))
        self.logged += len(batch)

    def close(self) -> None:
        """Log what is queued, then wait at most ``VIEWER_TIMEOUT_S`` for the viewer (or the file) to take it."""
        if self.stream is None and self._tmp is None:
            return
        with self._ready:
            self._closed = True
            self._ready.notify()
        self._thread.join(timeout=VIEWER_TIMEOUT_S)
        stream = self.stream
        if stream is None:  # the view failed: no half-written .rrd is left
            if self._tmp is not None:
                self._tmp.unlink(missing_ok=True)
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


class _BatchLogger(RerunRunLogger):
    """The run's Rerun logger, flushed by the view's thread once per batch instead of every N frames."""

    def flush_batch(self) -> None:
        self._flush()
        self._flush_smoothed()
        if len(self._frames) - self._drawn >= LIVE_BANDS_EVERY:
            self._bands()
