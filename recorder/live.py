"""``recorder live SOURCE``: log a camera, a stream or a video file as its frames come, through a 2D detector.

Two threads. The capture thread reads the source (anything OpenCV's ``VideoCapture`` opens: a
camera index, a video file, an RTSP or HTTP URL) and puts each frame, stamped with its capture
time, in a bounded queue (``FrameQueue``, ``queue`` frames). The main thread takes frames from it,
runs the detector and appends the frame to the recording's stream (``formats.recording_stream``:
crash-safe chunk by chunk, ``OUT.partial.mcap``). When detection falls behind and the queue is
full, the capture thread drops the *oldest* frame waiting (the newest ones are what a live view
wants): each drop is counted, reported on stderr at most once a second, and the total is stored
in the recording's ``handreplay.extra`` record (``dropped_frames``).

A video file is read as fast as detection goes (the capture waits for room: nothing is dropped), or
with ``realtime`` at its own frame rate, as a camera would deliver it (so the live path, drops
included, runs without a camera). Timestamps: a file's frame i at
i / fps (its position in the file, whatever was dropped); a camera's or stream's frames at their
capture time since the first. The recording ends at the source's end, after ``duration`` seconds,
or on Ctrl-C / SIGTERM; then the finished recording is written to OUT.mcap (``write_recording``)
and the stream removed. A recorder that is killed leaves the stream, which ``replay recover
OUT.partial.mcap OUT.mcap`` restores to its last complete chunk.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.common.signals import SIGNALS, Interrupted
from handreplay.formats.recording import HAND_SHAPE_DEFAULT, Recording, SequenceInfo
from handreplay.formats.recording_stream import RecordingStream
from handreplay.formats.recording_writer import write_recording
from handreplay.recorder.importers import shared
from handreplay.recorder.importers.video import Detector, choose, default_camera_for, keypoints_of
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import default_shape

DEFAULT_QUEUE = 2
"""Frames the capture thread may hold for the detector. A frame waits behind at most this many, so the
latency from capture to the written frame is at most about (queue + 1) detections: a longer queue
absorbs longer stalls without drops but makes every frame later (benchmarks/bench_live.py)."""


def partial_path(out: Path) -> Path:
    """Where the stream of a live recording into ``out`` is written until it ends."""
    return out.with_name(out.stem + ".partial" + out.suffix)


@dataclass(frozen=True)
class Captured:
    """One frame from the source: its number in the source, its time (ns), the BGR image, and when it was
    read (``time.monotonic_ns``, for the latency from capture to the written frame)."""

    number: int
    timestamp_ns: int
    image: np.ndarray
    captured_ns: int = 0


class FrameQueue:
    """A bounded queue that, when full, drops its oldest frame for the new one (``dropped`` counts them)."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise InputError(f"--queue must be at least 1 frame, got {size}")
        self._items: deque[Captured] = deque()
        self._size = size
        self._ready = threading.Condition()
        self._closed = False
        self.dropped = 0

    def put(self, item: Captured, *, wait: bool = False) -> None:
        """Queue ``item``; when full, drop the oldest, or with ``wait`` (a file read as fast as detection
        goes, which can wait) block until there is room."""
        with self._ready:
            while wait and len(self._items) >= self._size and not self._closed:
                self._ready.wait(0.1)
            if len(self._items) >= self._size:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._ready.notify_all()

    def close(self) -> None:
        """No frame comes after those queued."""
        with self._ready:
            self._closed = True
            self._ready.notify_all()

    def get(self, timeout: float = 0.1) -> Captured | None:
        """The oldest queued frame; None when none came within ``timeout`` (check ``finished`` then)."""
        with self._ready:
            if not self._items and not self._closed:
                self._ready.wait(timeout)
            item = self._items.popleft() if self._items else None
            self._ready.notify_all()  # room for a waiting put
            return item

    @property
    def finished(self) -> bool:
        with self._ready:
            return self._closed and not self._items


@dataclass
class LiveOptions:
    """What ``record_live`` is asked for (``recorder live``'s options)."""

    hand: str = "any"
    selfie: bool = False
    fps: float | None = None
    camera: Camera | None = None
    images: bool = True
    image_format: str = "jpeg"
    jpeg_quality: int = 90
    png_compression: int = 3
    duration: float | None = None
    realtime: bool = False
    queue: int = DEFAULT_QUEUE
    subject: str = "unknown"
    detector_settings: dict[str, object] = field(default_factory=dict)
    force: bool = False


@dataclass
class LiveResult:
    """What a live recording did."""

    out: Path
    frames: int
    captured: int
    dropped: int
    frames_with_hand: int
    detect_ms: list[float]
    latency_ms: list[float]
    """Per written frame: from its capture to its write (queue wait, detection, encoding, writing)."""
    stopped: str
    """Why it ended: ``end of source``, ``duration``, or the signal's name."""


def parse_source(source: str) -> int | str:
    """A camera index (digits) or what OpenCV opens by name: a file path or a URL."""
    return int(source) if source.isdigit() else source


def _open(source: str) -> tuple[Any, bool, float | None]:
    """(capture, is a file, the source's fps or None)."""
    import cv2

    target = parse_source(source)
    is_file = isinstance(target, str) and "://" not in target
    if is_file:
        path = Path(source)
        if not path.is_file():
            raise InputError("no such video file (a camera is a number, a stream a URL)", path)
    capture = cv2.VideoCapture(target)
    if not capture.isOpened():
        raise InputError(f"OpenCV cannot open {'camera ' if isinstance(target, int) else ''}{source}")
    fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
    return capture, is_file, fps if math.isfinite(fps) and fps > 0 else None


def _capture(capture: Any, queue: FrameQueue, stop: threading.Event, *, is_file: bool, fps: float,
             realtime: bool, counts: list[int], errors: list[BaseException]) -> None:
    """The capture thread: read, stamp and queue frames until the source ends or ``stop`` is set."""
    try:
        start = time.monotonic_ns()
        number = 0
        while not stop.is_set():
            if is_file and realtime:  # deliver frame `number` at its time in the file, as a camera would
                wait = start + round(number * 1e9 / fps) - time.monotonic_ns()
                if wait > 0:
                    time.sleep(wait / 1e9)
            ok, image = capture.read()
            if not ok:
                break
            now = time.monotonic_ns()
            stamp = round(number * 1e9 / fps) if is_file else now - start
            queue.put(Captured(number, stamp, image, now), wait=is_file and not realtime)
            number += 1
            counts[0] = number
    except BaseException as error:  # noqa: BLE001 (handed to the main thread, which raises it)
        errors.append(error)
    finally:
        capture.release()
        queue.close()


@dataclass(frozen=True)
class LiveFrame:
    """A frame as written to the live recording: its index in it, its timestamp (ns), the keypoints as stored
    (float32 (21, 3)), its encoded image (None without images), when it was captured (``time.monotonic_ns``)
    and how long detection took (ms)."""

    index: int
    timestamp_ns: int
    keypoints: np.ndarray
    image: bytes | None
    captured_ns: int
    detect_ms: float


@contextmanager
def stop_on_signals(stop: threading.Event, names: list[str] | None = None) -> Iterator[None]:
    """While inside: SIGINT and SIGTERM set ``stop`` (and append their name to ``names``) instead of raising, so
    that whatever consumes the live frames (a tracker, a viewer) ends at a frame's boundary with complete
    outputs; a second signal takes the default action at once (the user insists). A no-op outside the main
    thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in SIGNALS}

    def _stop(signum: int, frame: object) -> None:
        if names is not None:
            names.append(signal.Signals(signum).name)
        for sig in SIGNALS:
            signal.signal(sig, signal.SIG_DFL)
        stop.set()

    for sig in SIGNALS:
        signal.signal(sig, _stop)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class LiveSession:
    """A live recording in three steps: open it (checks, the source opened), iterate ``frames()`` (each frame
    detected and appended to the stream as it comes), then ``finish()`` (the recording written). ``record_live``
    does all three; ``replay live`` tracks each frame between the second and the third.

    ``stop`` (a ``threading.Event``) ends ``frames()`` at the next frame: ``stop_on_signals`` sets it on Ctrl-C."""

    def __init__(self, source: str, out: Path, detector: Detector, options: LiveOptions, *,
                 report: Callable[[str], None] = lambda line: print(line, file=sys.stderr),
                 command: str = "recorder live") -> None:
        from handreplay.common.atomic import check_output

        if options.hand not in ("any", "right", "left"):
            raise InputError(f"--hand must be any, right or left, got {options.hand!r}")
        if options.duration is not None and not (math.isfinite(options.duration) and options.duration > 0):
            raise InputError(f"--duration must be a positive number of seconds, got {options.duration:g}")
        if options.fps is not None:
            shared.check_fps(options.fps)
        if not 0 <= options.jpeg_quality <= 100:  # as recorder video: OpenCV would clamp it without a word
            raise InputError(f"--jpeg-quality must be in 0..100, got {options.jpeg_quality}")
        self.source, self.out, self.detector, self.options, self.report = source, out, detector, options, report
        self.command = command
        """The name the lines for the user start with."""
        self.partial = partial_path(out)
        check_output(out, overwrite=options.force, what=".mcap file")
        check_output(self.partial, overwrite=False, what="live stream (.partial.mcap)")
        self.queue = FrameQueue(options.queue)
        self._capture, self.is_file, source_fps = _open(source)
        self.fps = options.fps or source_fps or 30.0
        shared.check_fps(self.fps, "--fps" if options.fps else f"the frame rate of {source} (give --fps)")
        self.stop = threading.Event()
        self.camera = options.camera
        self.stopped = "end of source"
        self.signals: list[str] = []
        """The signals that set ``stop`` (``stop_on_signals``)."""
        self._counts = [0]
        self._errors: list[BaseException] = []
        self._thread = threading.Thread(target=_capture, args=(self._capture, self.queue, self.stop), daemon=True,
                                        name="capture", kwargs={"is_file": self.is_file, "fps": self.fps,
                                                                "realtime": options.realtime, "counts": self._counts,
                                                                "errors": self._errors})
        self._stream: RecordingStream | None = None
        self._keypoints: list[np.ndarray] = []
        self._stamps: list[int] = []
        self._images: list[bytes] = []
        self.detect_ms: list[float] = []
        self.latency_ms: list[float] = []
        """Per written frame: from its capture to its write (queue wait, detection, encoding, writing)."""
        self._found = 0
        self.info = SequenceInfo(
            subject=options.subject, source="live", fps=float(self.fps), hand_shape=HAND_SHAPE_DEFAULT,
            generator={"importer": "recorder live", "input": Path(source).name if self.is_file else source,
                       "detector": "mediapipe hands", "detector_settings": dict(options.detector_settings),
                       "hand": options.hand, "selfie": options.selfie, "realtime": options.realtime,
                       "queue": options.queue})

    def frames(self) -> Iterator[LiveFrame]:
        """Each frame as it is written to the stream, until the source ends, ``duration`` passes or ``stop``."""
        import cv2

        options, queue = self.options, self.queue
        size: tuple[int, int] | None = None
        reported, last_report = 0, 0.0
        encode = [cv2.IMWRITE_JPEG_QUALITY, int(options.jpeg_quality)] if options.image_format == "jpeg" else [
            cv2.IMWRITE_PNG_COMPRESSION, int(options.png_compression)]
        started = time.monotonic()
        self._thread.start()
        try:
            while True:
                if self.stop.is_set():
                    self.stopped = self.signals[0] if self.signals else "stopped"
                    break
                if options.duration is not None and time.monotonic() - started >= options.duration:
                    self.stopped = "duration"
                    break
                item = queue.get()
                if item is None:
                    if queue.finished:
                        break
                    continue
                h, w = item.image.shape[:2]
                if size is None:
                    size = (w, h)
                    self.camera = self.camera or default_camera_for(w, h)
                    if (self.camera.width, self.camera.height) != size:
                        raise InputError(f"the camera is {self.camera.width} x {self.camera.height} but the frames "
                                         f"are {w} x {h}")
                    self._stream = RecordingStream(self.partial, camera=self.camera, shape=default_shape(),
                                                   info=self.info, images=options.images,
                                                   image_format=options.image_format)
                elif size != (w, h):
                    raise InputError(f"frame {item.number} is {w} x {h}, the first was {size[0]} x {size[1]}")
                t0 = time.perf_counter()
                rgb = cv2.cvtColor(item.image, cv2.COLOR_BGR2RGB)
                detection = choose(self.detector(rgb), options.hand, options.selfie)
                detect_ms = 1000.0 * (time.perf_counter() - t0)
                self.detect_ms.append(detect_ms)
                self._found += detection is not None
                kp = keypoints_of(detection, w, h)
                image = None
                if options.images:
                    ok, encoded = cv2.imencode("." + options.image_format.replace("jpeg", "jpg"), item.image, encode)
                    if not ok:
                        raise InputError(f"cannot encode frame {item.number} as {options.image_format}")
                    image = encoded.tobytes()
                    self._images.append(image)
                assert self._stream is not None
                self._stream.add(item.timestamp_ns, kp, image)
                self._keypoints.append(kp)
                self._stamps.append(item.timestamp_ns)
                self.latency_ms.append((time.monotonic_ns() - item.captured_ns) / 1e6)
                if queue.dropped > reported and time.monotonic() - last_report >= 1.0:
                    self.report(f"{self.command}: {queue.dropped} frames dropped so far (detection is behind the "
                                f"source; queue of {options.queue})")
                    reported, last_report = queue.dropped, time.monotonic()
                yield LiveFrame(len(self._keypoints) - 1, item.timestamp_ns, kp, image, item.captured_ns, detect_ms)
        except Interrupted as interrupt:
            self.stopped = interrupt.name
        finally:
            self._halt()

    def release(self) -> None:
        """Close the source without recording (a set-up after opening it failed)."""
        if not self._thread.is_alive():
            self._capture.release()

    def _halt(self) -> None:
        self.stop.set()
        self.queue.close()  # a capture waiting for room in the queue (a file read as fast as detection) stops waiting
        if self._thread.is_alive():
            self._thread.join(timeout=10)

    def finish(self) -> LiveResult:
        """Write the recording (its true frame count) to ``out`` and remove the stream."""
        self._halt()
        if self._errors:
            raise self._errors[0]
        if self._stream is None or not self._keypoints:
            raise InputError(f"no frame came from {self.source}")
        self._stream.close()
        if self._stamps != sorted(set(self._stamps)):
            raise InputError(f"the timestamps of {self.source} do not increase (give --fps)")
        options, dropped = self.options, self.queue.dropped
        recording = Recording(
            keypoints=np.stack(self._keypoints), timestamps_ns=np.asarray(self._stamps, dtype=np.int64),
            camera=self.camera or Camera(), shape=default_shape(), images=self._images if options.images else None,
            image_format=options.image_format,
            info=SequenceInfo(**{**self.info.__dict__, "extra": {
                "frames_with_hand": str(self._found), "hand": options.hand, "captured_frames": str(self._counts[0]),
                "dropped_frames": str(dropped)}}))
        write_recording(self.out, recording, overwrite=options.force)
        self.partial.unlink()
        return LiveResult(self.out, len(self._keypoints), self._counts[0], dropped, self._found, self.detect_ms,
                          self.latency_ms, self.stopped)


def record_live(source: str, out: Path, detector: Detector, options: LiveOptions, *,
                report: Callable[[str], None] = lambda line: print(line, file=sys.stderr)) -> LiveResult:
    """Record ``source`` through ``detector`` into ``out`` (module docstring); returns what happened.

    ``report`` gets the lines for the user (drops, at most once a second)."""
    session = LiveSession(source, out, detector, options, report=report)
    with stop_on_signals(session.stop, session.signals):
        for _ in session.frames():
            pass
    return session.finish()
