"""Log recordings to Rerun (.rrd) on the recording's own timeline.

Entity layout (shared with the tracker logs that later issues add under ``world/tracker``):

- ``world/camera``: the pinhole (OpenCV axes, RDF), static; ``world/camera/keypoints``: the observed 2D
  keypoints, drawn as a skeleton, coloured by confidence (missing keypoints are left out);
  ``world/camera/image``: the frame image where the recording has one.
- ``world/camera<c>`` (``replay.rerun_rig``): camera c >= 1 of a multi-camera recording, its pose in the rig
  frame (camera 0's) and its pinhole, with ``keypoints`` and ``image`` as camera 0's; one camera view each.
- ``world/ground_truth/joints``: ground-truth 3D joints as a skeleton, in the camera frame (the rig frame).
- ``status/phase``, ``status/mean_confidence``: scalar series; ``status/label``: a text entry whenever
  the frame label changes.

Timelines: ``frame`` (sequence index) and ``time`` (duration since the first frame). Frames are sent in
blocks with ``send_columns``, so memory stays bounded for long recordings.
"""

from __future__ import annotations

import errno
import math
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun.blueprint.archetypes as rrba
import rerun.blueprint.components as rrbc

from handreplay.common.atomic import atomic_path, disk_full
from handreplay.common.signals import exit_hard_after_main
from handreplay.formats.recording_reader import Frame
from handreplay.replay import colors
from handreplay.replay.rerun_rig import IMAGE_PLANE_M, camera_entity, camera_views, log_rig, spatial_3d_contents
from handreplay.schemas import KEYPOINT_NAMES, SKELETON_EDGES
from handreplay.tracking.camera import Camera
from handreplay.tracking.rig import Rig, RigCamera

APPLICATION_ID = "handreplay"
BLOCK_FRAMES = 256
"""Frames per ``send_columns`` batch: large enough to amortise the call, small enough to stream."""

# The knuckle line closes the palm in the drawing; the bones themselves are the contract's.
SKELETON = SKELETON_EDGES + ((5, 9), (9, 13), (13, 17))
CLASS_OBSERVED, CLASS_ESTIMATE, CLASS_TRUTH, CLASS_RUN_A, CLASS_RUN_B, CLASS_SMOOTHED = 0, 1, 2, 3, 4, 5
"""Annotation classes: the same skeleton, a bone colour each (observed green, estimate blue, ground truth
gold; ``replay diff``'s two runs blue and magenta; a run's smoothed estimate white, ``colors.SMOOTHED``)."""
_CLASS_STYLE = {CLASS_OBSERVED: ("observed", (60, 200, 90)), CLASS_ESTIMATE: ("estimate", colors.ESTIMATE),
                CLASS_TRUTH: ("ground truth", colors.TRUTH), CLASS_RUN_A: ("run A", colors.RUN_A),
                CLASS_RUN_B: ("run B", colors.RUN_B), CLASS_SMOOTHED: ("smoothed", colors.SMOOTHED)}


TEXT_LOG_COLUMNS = rrba.TextLogColumns(text_log_columns=[
    rrbc.TextLogColumn("entitypath", visible=False), rrbc.TextLogColumn("loglevel", visible=False),
    rrbc.TextLogColumn("body", visible=True)])
"""Text logs show the frame and the message: the entity and the level say nothing here."""
SPATIAL_3D_CONTENTS = spatial_3d_contents(1)
"""The 3D views' contents: the camera's 2D content would also be drawn on its image plane in 3D, a second
skeleton beside the real one; only the camera's frustum stays."""


def blueprint(n_cameras: int = 1) -> rrb.Blueprint:
    """Camera view (every camera's, for a rig) and 3D view side by side, the status series and the label log
    below."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                camera_views(n_cameras, rr.Points2D.from_fields(show_labels=False)),
                # No eye set: the viewer fits the scene, which for a rig is every camera's frustum and the hand.
                rrb.Spatial3DView(name="3D", origin="world", defaults=[rr.Points3D.from_fields(show_labels=False)],
                                  contents=spatial_3d_contents(n_cameras)),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="status", origin="status"),
                rrb.TextLogView(name="labels", origin="status/label", columns=TEXT_LOG_COLUMNS),
            ),
            row_shares=[3, 1],
        ),
        collapse_panels=True,
    )


def open_stream(recording_id: str) -> rr.RecordingStream:
    """A stream with no wall-clock or process properties, so content depends only on the input."""
    stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=False)
    stream.set_log_time_enabled(False)
    stream.set_log_tick_enabled(False)
    return stream


def skeleton_annotations(bones: bool = True) -> rr.AnnotationContext:
    """Every class's joint names and colour; with ``bones`` the skeleton's connections too."""
    return rr.AnnotationContext(
        [rr.ClassDescription(
            info=rr.AnnotationInfo(id=cid, label=label, color=color),
            keypoint_annotations=[rr.AnnotationInfo(id=i, label=n) for i, n in enumerate(KEYPOINT_NAMES)],
            keypoint_connections=list(SKELETON) if bones else [],
        ) for cid, (label, color) in _CLASS_STYLE.items()]
    )


def log_static_scene(stream: rr.RecordingStream, camera: Camera, views: Sequence[RigCamera] = ()) -> None:
    """The skeleton annotation, the world axes and the camera pinhole, logged once; ``views``: the rig's
    further cameras (1, 2, ...), each with its pose and pinhole (``rerun_rig.log_rig``)."""
    stream.log("world", skeleton_annotations(), static=True)
    stream.log("world", rr.ViewCoordinates.RDF, static=True)
    # The phase exists on action frames only: points, so the free frames between executions stay empty
    # instead of lines joining one execution's end to the next one's start.
    stream.log("status/phase", rr.SeriesPoints(colors=[[148, 103, 189]], names=["phase"], marker_sizes=[1.5]),
               static=True)
    stream.log(
        "world/camera",
        rr.Pinhole(image_from_camera=camera.K, resolution=[camera.width, camera.height],
                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=IMAGE_PLANE_M),
        static=True,
    )
    log_rig(stream, views)


def log_frames(stream: rr.RecordingStream, frames: Iterable[Frame], image_format: str = "jpeg") -> int:
    """Log every frame of a recording in blocks; returns the number of frames logged."""
    count = 0
    t0: int | None = None
    last_label: str | None = None
    for block in blocks(frames, BLOCK_FRAMES):
        if t0 is None:
            t0 = block[0].timestamp_ns
        last_label = log_block(stream, block, t0, last_label, f"image/{image_format}")
        count += len(block)
    return count


PROBE_TIMEOUT_S = 3.0
"""Seconds a viewer has to answer the probe before a run streams to it."""


def display_problem() -> str | None:
    """Why a spawned Rerun viewer cannot show a window here (None when it can, as far as we can tell)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                                                 or os.environ.get("WAYLAND_SOCKET")):
        return "no display for a Rerun viewer (DISPLAY and WAYLAND_DISPLAY are not set)"
    return None


def viewer_problem(url: str, timeout: float = PROBE_TIMEOUT_S) -> str | None:
    """Why no Rerun viewer (gRPC server) answers at ``url`` (None when one does).

    Opens a TCP connection and speaks the first words of HTTP/2 (the connection preface and an empty
    SETTINGS frame): a gRPC server answers with its own SETTINGS frame at once. Nothing listening,
    a listener that never answers, or one that answers something else are each a reason. ``https``
    URLs are not probed (TLS first).
    """
    match = re.match(r"^(?:rerun\+)?(https?)://([^/:]+|\[[^\]]+\])(?::(\d+))?", url)
    if match is None:
        return f"not a viewer URL ({url!r}; e.g. rerun+http://127.0.0.1:9876/proxy)"
    scheme, host, port = match.group(1), match.group(2).strip("[]"), int(match.group(3) or 9876)
    if scheme == "https":
        return None
    try:
        with socket.create_connection((host, port), timeout=timeout) as conn:
            conn.settimeout(timeout)
            conn.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00")
            reply = conn.recv(9)
    except TimeoutError:
        return f"nothing answered at {host}:{port} within {timeout:g} s"
    except OSError as error:
        return f"cannot connect to {host}:{port} ({error.strerror or error})"
    if len(reply) < 4 or reply[3] != 0x04:
        return f"{host}:{port} does not answer as a Rerun viewer (no HTTP/2 reply)"
    return None


FILE_FLUSH_TIMEOUT_S = 60.0
"""Most seconds to wait for a file sink to write what is pending: on a full disk its writer thread
can stop without telling anyone, and a flush without a limit then waits for ever."""


def abandon(stream: rr.RecordingStream) -> None:
    """Give up on a stream whose sink stopped taking data (a viewer that stopped answering, a file
    writer stopped by a full disk): it is never flushed or closed again (either would block for
    ever), and the console script ends without waiting for it."""
    _ABANDONED.append(stream)  # never dropped: its destructor would block
    rr.unregister_shutdown()
    exit_hard_after_main("a Rerun stream whose sink stopped")


SINK_FULL_GRACE_S = 2.0
"""Seconds ``attach_file_sink`` still waits once the disk is full, for a write that fails cleanly."""


def attach_file_sink(stream: rr.RecordingStream, path: Path, blueprint: rrb.Blueprint | None) -> None:
    """``stream.set_sinks(rr.FileSink(path), default_blueprint=blueprint)``, without a hang on a full disk.

    Rerun (0.41) writes the blueprint and what the stream holds while it attaches the sink (about 94 kB
    for a run's blueprint). When the disk fills meanwhile, its writer thread stops and ``set_sinks`` waits
    for ever: ``replay run`` onto a 42 KiB tmpfs hung in one try of two, past SIGTERM (the main thread
    waits in native code, so Python's handlers never run). So the call runs in a thread watched from
    here: once the disk is full and the call has not returned ``SINK_FULL_GRACE_S`` later, the stream is
    abandoned (``abandon``: the console script then exits without waiting for it) and ``OSError``
    ENOSPC names ``path``, the error every writer gives for a full disk. A slow machine alone never
    trips it: the wait is unbounded while the disk has room."""
    done = threading.Event()
    failure: list[BaseException] = []

    def attach() -> None:
        try:
            stream.set_sinks(rr.FileSink(str(path)), default_blueprint=blueprint)
        except BaseException as error:  # noqa: BLE001 - handed to the caller's thread as it is
            failure.append(error)
        finally:
            done.set()

    threading.Thread(target=attach, name="rerun-file-sink", daemon=True).start()
    while not done.wait(0.25):
        if disk_full(path.parent) and not done.wait(SINK_FULL_GRACE_S):
            abandon(stream)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    if failure:
        raise failure[0]


def finish_file_stream(stream: rr.RecordingStream, path: Path | None = None) -> None:
    """Flush a stream to its file sink (``path``) and close it, so the .rrd gets its footer.

    A sink that fails (its writer thread stopped: a full disk) or stalls (``FILE_FLUSH_TIMEOUT_S``,
    2 s once its disk is full) is abandoned: closing it can wait for ever (measured on full tmpfs
    mounts). The file it leaves fails ``rrd_problem``. After an abandoned stream this process's
    Rerun runtime may not serve another one (a later ``set_sinks`` blocks): the CLIs exit after the
    error; a library caller should go on in a new process.
    """
    if any(s is stream for s in _ABANDONED):
        return
    start = time.monotonic()
    while True:
        try:
            stream.flush(timeout_sec=2.0)
            break
        except RuntimeError:
            waited = time.monotonic() - start
            if waited < 1.5 or waited >= FILE_FLUSH_TIMEOUT_S or (path is not None and disk_full(path.parent)):
                abandon(stream)  # failed, or stalled for good
                return
    stream.disconnect()


_ABANDONED: list[rr.RecordingStream] = []


RRD_FOOTER = b"RRF2FOOT"
"""How a finished .rrd ends (rerun 0.41: the footer, then its version as 4 bytes), written when the
file sink is disconnected."""


def rrd_problem(path: Path) -> str | None:
    """None when ``path`` is a finished .rrd file, else what is wrong with it. Rerun's file sink reports a
    failed write (a full disk) to nobody: the file just ends short, without the footer."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, 2)
            f.seek(max(0, size - len(RRD_FOOTER) - 4))
            tail = f.read()
    except OSError as error:
        return f"cannot read it back ({error.strerror})"
    if size < 16 or not tail.startswith(RRD_FOOTER):
        return f"the Rerun file sink did not finish the .rrd file ({size} bytes, no footer)"
    return None


def write_rrd(path: str | Path, recording_id: str, camera: Camera, frames: Iterable[Frame],
              *, image_format: str = "jpeg", overwrite: bool = False, inputs: Iterable[str | Path] = (),
              rig: Rig | None = None) -> int:
    """Write an .rrd file atomically (temporary file, then rename); returns the frames logged.

    ``image_format`` is the recording's image encoding ("jpeg" or "png"), which Rerun needs to decode them.
    ``rig``: the recording's cameras (the reader's ``rig``), where it has more than one: a view each.

    ``InputError`` (before anything is logged) if ``path`` is one of ``inputs``."""
    stream = open_stream(recording_id)
    with atomic_path(path, overwrite=overwrite, what=".rrd file", inputs=inputs, check=rrd_problem) as tmp:
        views = rig.cameras[1:] if rig is not None else ()
        attach_file_sink(stream, tmp, blueprint(1 + len(views)))
        log_static_scene(stream, camera, views)
        count = log_frames(stream, frames, image_format)
        finish_file_stream(stream, tmp)  # a failed sink (a full disk) shows in the file: rrd_problem reports it
    return count


def timeline_columns(index: np.ndarray, seconds: np.ndarray,
                     rows: slice | Sequence[int] = slice(None)) -> list[rr.TimeColumn]:
    """Both timelines (``frame``, ``time``) for the chosen rows of a block, in block order."""
    return [rr.TimeColumn("frame", sequence=index[rows]), rr.TimeColumn("time", duration=seconds[rows])]


def blocks(frames: Iterable[Frame], size: int) -> Iterator[list[Frame]]:
    """Consecutive lists of ``size`` frames (the last one shorter)."""
    block: list[Frame] = []
    for frame in frames:
        block.append(frame)
        if len(block) == size:
            yield block
            block = []
    if block:
        yield block


def _confidence_colors(conf: np.ndarray) -> np.ndarray:
    # Red (unsure) to green (sure): the reviewer sees at a glance which detections to distrust.
    c = np.clip(conf, 0.0, 1.0)
    return np.stack([255 * (1 - c), 255 * c, np.full_like(c, 60), np.full_like(c, 255)], axis=-1).astype(np.uint8)


def log_block(stream: rr.RecordingStream, block: list[Frame], t0: int, last_label: str | None,
              media_type: str) -> str | None:
    """Log a block of recording frames (``t0``: the timestamp of time 0); returns the last label logged."""
    index = np.array([f.index for f in block], dtype=np.int64)
    seconds = np.array([(f.timestamp_ns - t0) * 1e-9 for f in block])

    def timeline(rows: slice | list[int] = slice(None)) -> list[rr.TimeColumn]:
        return timeline_columns(index, seconds, rows)

    times = timeline()

    kp = np.stack([f.keypoints for f in block]).astype(np.float64)
    lengths = _send_keypoints(stream, "world/camera/keypoints", kp, times)
    for c in range(1, 1 + len(block[0].views)):  # a rig's further cameras: each frame holds every view
        _send_keypoints(stream, f"{camera_entity(c)}/keypoints",
                        np.stack([f.views[c - 1].keypoints for f in block]).astype(np.float64), times)
    mean_conf = np.where(lengths > 0, kp[..., 2].sum(axis=1) / 21.0, 0.0)
    stream.send_columns("status/mean_confidence", indexes=times, columns=rr.Scalars.columns(scalars=mean_conf))

    with_joints = [i for i, f in enumerate(block) if f.joints is not None]
    if with_joints:
        joints = np.stack([np.asarray(block[i].joints) for i in with_joints]).reshape(-1, 3)
        stream.send_columns(
            "world/ground_truth/joints",
            indexes=timeline(with_joints),
            columns=rr.Points3D.columns(
                positions=joints,
                keypoint_ids=np.tile(np.arange(21), len(with_joints)),
                class_ids=np.full(len(joints), CLASS_TRUTH, dtype=np.uint16),
                radii=np.full(len(joints), 0.004, dtype=np.float32),
            ).partition(np.full(len(with_joints), 21)),
        )

    phases = [(i, f.phase) for i, f in enumerate(block) if f.phase is not None and not math.isnan(f.phase)]
    if phases:
        rows = [i for i, _ in phases]
        stream.send_columns(
            "status/phase",
            indexes=timeline(rows),
            columns=rr.Scalars.columns(scalars=np.array([p for _, p in phases])),
        )

    for i, frame in enumerate(block):
        new_label = frame.label is not None and frame.label != last_label
        if not new_label and frame.image is None:
            continue
        stream.set_time("frame", sequence=int(index[i]))
        stream.set_time("time", duration=float(seconds[i]))
        if new_label:
            stream.log("status/label", rr.TextLog(f"frame {index[i]}: {frame.label}"))
            last_label = frame.label
        if frame.image is not None:
            stream.log("world/camera/image", rr.EncodedImage(contents=frame.image, media_type=media_type))
    for i, frame in enumerate(block):  # the further cameras' images (none in a file without them)
        for c, image in enumerate(frame.view_images or (), start=1):
            if image is not None:
                stream.set_time("frame", sequence=int(index[i]))
                stream.set_time("time", duration=float(seconds[i]))
                stream.log(f"{camera_entity(c)}/image", rr.EncodedImage(contents=image, media_type=media_type))
    return last_label


def _send_keypoints(stream: rr.RecordingStream, entity: str, kp: np.ndarray, times: list[rr.TimeColumn]) -> np.ndarray:
    """One camera's observed keypoints (n, 21, 3) of a block, coloured by confidence, missing ones left out;
    returns the visible keypoints per frame."""
    visible = kp[..., 2] > 0
    lengths = visible.sum(axis=1)
    ids = np.broadcast_to(np.arange(21), visible.shape)[visible]
    stream.send_columns(
        entity,
        indexes=times,
        columns=rr.Points2D.columns(
            positions=kp[..., :2][visible],
            colors=_confidence_colors(kp[..., 2][visible]),
            keypoint_ids=ids,
            class_ids=np.zeros(len(ids), dtype=np.uint16),
            radii=np.full(len(ids), 3.0, dtype=np.float32),
        ).partition(lengths),
    )
    return lengths
