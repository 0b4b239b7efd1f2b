"""Log a tracker run to Rerun, on the recording's ``frame`` and ``time`` timelines, with a default
blueprint that a researcher reads without help (``run_blueprint``; the frame timeline selected).

Entities, added to the recording's own (``replay.rerun_recording``):

- The camera view draws one thing a way, so that nothing hides under another: ``world/camera/estimate``
  (the blue skeleton, thin bones, on top), ``world/camera/ground_truth`` (the true joints projected, a
  wide gold band under it: where the two agree, blue runs inside gold), ``world/camera/smoothed``
  (a white band between them, ``--smooth`` runs), the observed keypoints as dots without bones (red to
  green by confidence), and ``world/camera/occluded``: a magenta ring round each keypoint that the
  recording saw and the run's occlusion hid from the tracker.
- ``world/tracker/joints`` (skeleton) and ``world/tracker/hand`` (a see-through capsule per bone) in 3D
  beside ``world/ground_truth/joints``; particle filters: ``world/tracker/particles``, the
  ``TOP_PARTICLES`` heaviest particles as skeletons in their model's colour (thicker = heavier), and
  ``world/tracker/fingertips``, the fingertips of the ``TIP_PARTICLES`` heaviest.
- ``posterior_bands/*``: the model posterior of every frame so far as stacked areas (one pixel
  column a frame, the models' colours bottom-up in their order; dark where no frame was tracked) over
  a band of the ground-truth label and, for a run whose occlusion hid keypoints, a magenta strip of
  the frames it hid them in, with a cursor at the current frame and frame ticks; ``posterior/<model>``
  the same numbers as series.
- ``evidence/<model>``: each model's log-evidence minus the best model's, floored at the plot's
  bottom and averaged over the last ``EVIDENCE_WINDOW`` frames (a frame's own spikes say little; the
  switch too weighs several frames).
- ``active_latent/a{i}``: the latent coordinates of the action the tracker is in (none while free);
  ``latent/<action>/a{i}`` and ``phase/<action>``: each action's latent coordinates and phase (pf:
  weighted mean over its particles; lm: its fit), where the action has any.
- ``world/camera/smoothed`` and ``world/smoothed/joints`` (white): the smoothed estimate of a run
  with ``--smooth`` (``replay.smoothing_sink``), logged as the backward pass emits it, with its error
  (``error/smoothed_mm``, ``error/smoothed_wrist_aligned_mm``) beside the filtered one's.
- a rig's further cameras (``replay.rerun_rig``): ``world/camera<c>/estimate``, ``ground_truth`` and
  ``smoothed`` as camera 0's, the rig-frame estimate projected through camera ``c``; ``error/pixels_camera<c>``
  its 2D error in that view; a camera view each and a ``rig`` view of every camera's frustum in 3D.
  ``world/camera<c>/occluded``: the rings round what the occlusion hid in camera ``c``
  (``FrameResult.view_occluded``); ``replay view`` of a run file draws each camera's occlusion again from
  the lineage's spec and seed, as it draws a corruption, and checks it against camera 0's stored mask.
- ``tracker/ess`` (pf); ``error/*`` when ground truth exists; ``perf/step_ms`` when timings are
  recorded; ``decisions``: a line at every switch; ``legend``: what every colour means.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import rerun.blueprint.archetypes as rrba
import rerun.blueprint.components as rrbc

from handreplay.common.atomic import atomic_path
from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.formats.calibration_file import load_calibration
from handreplay.formats.recording import wrist_is_measured
from handreplay.formats.recording_io import RecordingReader
from handreplay.formats.recording_reader import Frame
from handreplay.formats.run_file import SmoothedFrame, iter_run_frames, read_run
from handreplay.replay import colors
from handreplay.replay.colors import model_colors
from handreplay.replay.evaluate import locate_recording
from handreplay.replay.rerun_recording import (
    BLOCK_FRAMES,
    CLASS_ESTIMATE,
    CLASS_RUN_A,
    CLASS_RUN_B,
    CLASS_SMOOTHED,
    CLASS_TRUTH,
    TEXT_LOG_COLUMNS,
    attach_file_sink,
    finish_file_stream,
    log_block,
    log_static_scene,
    open_stream,
    rrd_problem,
    skeleton_annotations,
    timeline_columns,
)
from handreplay.replay.rerun_rig import camera_entity, camera_views, log_rig, rig_view, spatial_3d_contents
from handreplay.replay.runner import (
    FrameResult,
    calibrated_frames,
    corrupted_frames,
    corrupted_keypoints,
    corrupted_views,
    frame_result,
    rngs,
    run_masks,
)
from handreplay.replay.sinks import BaseSink
from handreplay.schemas import SKELETON_EDGES
from handreplay.tracking.camera import Camera
from handreplay.tracking.confidence_calibration import ConfidenceCalibration
from handreplay.tracking.corruption import CorruptionSpec, parse_corruption
from handreplay.tracking.hand_model import HandShape, forward_kinematics
from handreplay.tracking.metrics import joint_errors, pixel_errors, root_aligned_errors, scored_joints
from handreplay.tracking.occlusion import parse_occlusion
from handreplay.tracking.registry import DESCRIPTIONS, describe
from handreplay.tracking.rig import Rig, RigCamera
from handreplay.tracking.rotations import quat_from_z

if TYPE_CHECKING:
    from handreplay.replay.diff import RunDiff

TOP_PARTICLES = 10
"""Particles drawn as skeletons (the heaviest)."""
TIP_PARTICLES = 64
"""Particles whose fingertips are drawn (the heaviest; a run keeps its 64 heaviest by default)."""
EVIDENCE_RANGE = (-30.0, 1.0)
"""y range of the relative log-evidence view: a model 30 nats behind the best is out of the race."""
STARTUP_FRAMES = 2
"""Frames whose step time the step view leaves out: the tracker's initialisation (frame 0), and on a fresh
install the compiled kernels' first calls (frames 0 and 1: 24 s and 4 s for pf, against ~20 ms a frame)."""
POSTERIOR_HEIGHT, LABEL_GAP, LABEL_HEIGHT = 100, 6, 14
"""Pixel rows of the stacked posterior and of the label band below it."""
HIDDEN_HEIGHT = 8
"""Pixel rows of the strip of frames whose keypoints the occlusion hid (below the label band, after a gap)."""
UNTRACKED = (40, 40, 40)
"""The posterior picture where no frame was tracked (before a run's first frame, a video's frames without a hand)."""
EVIDENCE_WINDOW = 15
"""Frames the log-evidence view averages over (half a second at 30 fps)."""
EVIDENCE_SPAN = 90
"""Frames each side of the current one that the log-evidence view shows (3 s at 30 fps: a few switches)."""
RING_RADIUS_PX, RING_WIDTH_PX = 9.0, 1.2
"""The rings round hidden keypoints in the camera view: wide enough to see without zooming."""
EYE_POSITION = (0.13, -0.10, 0.34)
"""The 3D views' eye, 23 cm from the hand it follows, above and to the side: the hand fills the view."""
DRAW_ORDER = {"ground_truth": 20.0, "smoothed": 25.0, "keypoints": 30.0, "estimate": 40.0, "occluded": 50.0}
"""Camera view, bottom to top: the ground truth's wide band, the smoothed one, the observed dots, the estimate's
thin bones, the rings."""
LIVE_BANDS_EVERY = 64
"""Streaming to a viewer, the posterior picture is redrawn every this many frames (a file gets it once)."""
_ESTIMATE_COLOR = np.array([*colors.ESTIMATE, 255], dtype=np.uint8)
_TRUTH_COLOR = np.array([*colors.TRUTH, 255], dtype=np.uint8)
_SMOOTHED_COLOR = np.array([*colors.SMOOTHED, 255], dtype=np.uint8)
_HIDDEN_COLOR = np.array([*colors.HIDDEN, 255], dtype=np.uint8)
_CAPSULE_COLOR = np.array([*colors.ESTIMATE, 70], dtype=np.uint8)
"""The estimate's capsules: see-through, so the ground truth and the smoothed estimate show inside them."""
_RING = np.stack([np.cos(np.linspace(0, 2 * np.pi, 17)), np.sin(np.linspace(0, 2 * np.pi, 17))], axis=1)
_BONES = np.array(SKELETON_EDGES)
_FINGER_STRIPS = np.array([[0, b, b + 1, b + 2, b + 3] for b in (1, 5, 9, 13, 17)])
"""The skeleton as 5 strips wrist -> fingertip (one line per finger: a fifth of the bones' segments)."""
_TIPS = np.array([4, 8, 12, 16, 20])
_KNUCKLES = np.array([1, 5, 9, 13, 17])
_SERIES_COLORS = {
    "error/mpjpe_mm": ([214, 39, 40], "3D error (mm)"), "error/wrist_aligned_mm": ([255, 127, 14], "wrist-aligned (mm)"),
    "error/pixels": ([31, 119, 180], "2D error (px)"), "tracker/ess": ([140, 86, 75], "effective sample size"),
    "perf/step_ms": ([90, 90, 90], "tracker step (ms)"),
    "error/smoothed_mm": ([255, 152, 150], "3D error, smoothed (mm)"),
    "error/smoothed_wrist_aligned_mm": ([255, 187, 120], "wrist-aligned, smoothed (mm)"),
}
_VIEW_ERROR_COLORS = [[174, 199, 232], [23, 190, 207], [57, 59, 121], [158, 218, 229]]
"""The 2D error of cameras 1, 2, ... (blues, as camera 0's ``error/pixels``), repeating beyond four."""
_LATENT_COLORS = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
                  [227, 119, 194], [188, 189, 34]]
_COLOR_NAMES = ("grey", "orange", "green", "red", "purple", "cyan", "pink", "brown", "olive", "dark grey",
                "light orange", "light green", "light red", "lilac", "light cyan", "light pink", "tan", "khaki",
                "navy", "light blue", "blue")
_REASONS = {"evidence": "another model led long enough", "completed": "the action reached its end",
            "abort": "left an action before its end, through free", "pending": "a lead not yet held long enough",
            "hold": "no change"}


_DIFF_TEXT_COLUMNS = rrba.TextLogColumns(text_log_columns=[
    rrbc.TextLogColumn("entitypath", visible=False), rrbc.TextLogColumn("loglevel", visible=True),
    rrbc.TextLogColumn("body", visible=True)])


def packed_colors(rgba: np.ndarray, n: int | None = None) -> np.ndarray:
    """Colours (k, 3) or (k, 4) uint8 (or one colour, repeated ``n`` times) as Rerun's packed 0xRRGGBBAA uint32,
    alpha 255 where not given: what Rerun turns such an array into, one ``np.vstack`` of every row a call (most of
    a block's colour columns' time, issue 26); a uint32 array it takes as it is, so the .rrd holds the same values."""
    rgba = np.asarray(rgba, dtype=np.uint8)
    if rgba.ndim == 1:
        rgba = rgba[None]
    alpha = rgba[:, 3].astype(np.uint32) if rgba.shape[1] == 4 else np.uint32(0xFF)
    packed = (rgba[:, 0].astype(np.uint32) << 24) | (rgba[:, 1].astype(np.uint32) << 16) \
        | (rgba[:, 2].astype(np.uint32) << 8) | alpha
    return np.full(n, packed[0], dtype=np.uint32) if n is not None else packed.astype(np.uint32)


def legend_markdown(model_names: Sequence[str], has_truth: bool, particles: bool, n_cameras: int = 1) -> str:
    """The legend panel: what every colour and line of the views means (and, for a rig, its views)."""
    lines = ["**Skeletons** (camera and 3D)", "",
             "- **blue**: the tracker's estimate (thin bones on top; in 3D also as see-through capsules)"]
    if has_truth:
        lines.append("- **gold**: ground truth (in the camera a wide band under the estimate)")
    lines.append("- **white**: the smoothed estimate, where the run has one (`replay run --smooth`)")
    lines += ["- **dots, red to green**: observed keypoints, by confidence",
              "- **magenta rings**: keypoints the occlusion hid from the tracker"]
    if particles:
        lines.append(f"- **coloured skeletons** (3D): the {TOP_PARTICLES} heaviest particles in their model's colour "
                     f"(thicker = heavier); **points**: fingertips of the {TIP_PARTICLES} heaviest")
    if n_cameras > 1:
        lines += ["", f"**Cameras**: {n_cameras}; each view draws the estimate projected through its camera and "
                  "rings round what the occlusion hid in it; "
                  "**rig**: every camera's frustum round the hand, in the rig frame (camera 0's)."]
    names = [f"{_COLOR_NAMES[i] if i < len(_COLOR_NAMES) else 'palette ' + str(i)} `{name}`"
             for i, name in enumerate(model_names)]
    lines += ["", "**Models**: " + ", ".join(names) + ".",
              "", "**Posterior**: the models' shares stacked bottom-up in that order, a column per frame; white "
              "line: the current frame; dark: frames not tracked" +
              ("; the band under it: the ground-truth label" if has_truth else "") +
              "; a magenta strip at the bottom: frames where the occlusion hid keypoints.",
              "", f"**Log-evidence**: each model's minus the best model's, mean of the last {EVIDENCE_WINDOW} "
              "frames (0 = best all along).",
              "", "**Latent coordinates**: the first tab follows the action the tracker is in; one tab an action.",
              "", "**Decisions**: " + "; ".join(f"`{k}`: {v}" for k, v in _REASONS.items() if k != "hold") + "."]
    return "\n".join(lines)


def run_blueprint(model_names: Sequence[str], has_truth: bool, *, particles: bool = True,
                  timings: bool = True, rig: Rig | None = None) -> rrb.Blueprint:
    """Camera, 3D and legend on top; posterior, log-evidence and error; latents and phase per action,
    ess and step time; the decision and label logs. The frame timeline is selected.

    ``rig`` of more than one camera: a view per camera in the first column, and under the 3D view the whole rig."""
    n_cameras = 1 if rig is None else len(rig)
    actions = [m for m in model_names if m != "free"]
    # A whole run's evidence is a wall of crossings (a switch every few seconds): the view shows the frames round
    # the current one, where a reader sees which model leads and how the switch builds up.
    evidence = rrb.TimeSeriesView(name=f"log-evidence minus the best (mean of {EVIDENCE_WINDOW} frames; "
                                  f"±{EVIDENCE_SPAN} frames)",
                                  origin="evidence",
                                  axis_y=rrb.ScalarAxis(range=EVIDENCE_RANGE, zoom_lock=True),
                                  plot_legend=rrb.PlotLegend(corner="LeftBottom"),
                                  time_ranges=rrb.VisibleTimeRange(
                                      "frame", start=rrb.TimeRangeBoundary.cursor_relative(seq=-EVIDENCE_SPAN),
                                      end=rrb.TimeRangeBoundary.cursor_relative(seq=EVIDENCE_SPAN)))
    middle: list[rrb.View] = [
        rrb.Spatial2DView(name="model posterior (stacked) over the ground-truth label" if has_truth
                          else "model posterior (stacked)", origin="posterior_bands"),
        evidence,
    ]
    if has_truth:
        middle.append(rrb.TimeSeriesView(name="error against ground truth", origin="error",
                                         plot_legend=rrb.PlotLegend(corner="LeftTop")))
    # A blueprint cannot switch tabs as the run switches: the first tab shows whichever action is active.
    latents = [rrb.TimeSeriesView(name="active action", origin="active_latent",
                                  plot_legend=rrb.PlotLegend(corner="LeftTop"))]
    latents += [rrb.TimeSeriesView(name=a, origin=f"latent/{a}", plot_legend=rrb.PlotLegend(corner="LeftTop"))
                for a in actions]
    lower: list[rrb.Container | rrb.View] = []
    if actions:
        lower.append(rrb.Tabs(*latents, active_tab=0, name="latent coordinates"))
        lower.append(rrb.TimeSeriesView(name="phase of each action", origin="phase",
                                        axis_y=rrb.ScalarAxis(range=(0.0, 1.0), zoom_lock=True),
                                        plot_legend=rrb.PlotLegend(corner="LeftTop")))
    if particles:
        lower.append(rrb.TimeSeriesView(name="effective sample size", origin="tracker/ess",
                                        plot_legend=rrb.PlotLegend(visible=False)))
    if timings:
        lower.append(rrb.TimeSeriesView(name=f"tracker step (ms; the first {STARTUP_FRAMES} frames left out)",
                                        origin="perf", plot_legend=rrb.PlotLegend(visible=False)))
    hand: rrb.Spatial3DView | rrb.Container = rrb.Spatial3DView(
        name="3D", origin="world", defaults=[rr.Points3D.from_fields(show_labels=False)],
        contents=spatial_3d_contents(n_cameras),
        eye_controls=rrb.EyeControls3D(position=EYE_POSITION, look_target=(0.0, 0.0, 0.5), eye_up=(0.0, -1.0, 0.0),
                                       tracking_entity="world/tracker/joints"))
    if rig is not None and n_cameras > 1:
        # The eye follows the hand from 23 cm: the other cameras' frustums lie outside it, so the rig gets its
        # own view (without the particle clouds, which at a rig's scale are a blot on the hand).
        hand = rrb.Vertical(hand, rig_view(rig, ("world/tracker/particles", "world/tracker/fingertips")),
                            row_shares=[3, 2])
    rows: list[rrb.Container] = [
        rrb.Horizontal(
            camera_views(n_cameras, rr.Points2D.from_fields(show_labels=False)),
            hand,
            rrb.TextDocumentView(name="legend", origin="legend"),
            column_shares=[4, 4, 2],
        ),
        rrb.Horizontal(*middle, column_shares=[4, 3, 3][: len(middle)]),
    ]
    if lower:
        rows.append(rrb.Horizontal(*lower))
    rows.append(rrb.Horizontal(
        rrb.TextLogView(name="decisions (switches)", origin="decisions", columns=TEXT_LOG_COLUMNS),
        rrb.TextLogView(name="ground-truth labels", origin="status/label", columns=TEXT_LOG_COLUMNS),
        column_shares=[3, 2],
    ))
    return rrb.Blueprint(
        rrb.Vertical(*rows, row_shares=[5, 3, 3, 2][: len(rows)] if lower else [5, 3, 2]),
        rrb.TimePanel(timeline="frame", state="collapsed"),
        collapse_panels=True,
    )


def posterior_picture(posterior: np.ndarray, labels: Sequence[str | None] | None,
                      model_names: Sequence[str], hidden: np.ndarray | None = None) -> np.ndarray:
    """(H, T, 3) uint8: per frame (a column) the posterior as stacked areas, models bottom-up in their
    order (``UNTRACKED`` where a column has no posterior: a frame the run did not track); when ``labels``
    are given, a band of the ground-truth label's colour below a gap; when ``hidden`` (T,) bool is given,
    a strip below that, ``colors.HIDDEN`` at the frames where the occlusion hid keypoints."""
    T = len(posterior)
    cum = np.cumsum(np.clip(np.nan_to_num(posterior), 0.0, None), axis=1)
    tracked = cum[:, -1] > 0
    cum /= np.where(tracked[:, None], cum[:, -1:], 1.0)
    # Row r (counted from the bottom) of column t shows the first model whose cumulative share passes it.
    level = (np.arange(POSTERIOR_HEIGHT) + 0.5) / POSTERIOR_HEIGHT
    ids = np.minimum((cum[:, None, :] < level[None, :, None]).sum(axis=2), len(model_names) - 1)  # (T, H)
    area = model_colors(ids[:, ::-1]).transpose(1, 0, 2)  # top row first
    # An all-zero column would otherwise show the last model's colour: a video's frames before the hand.
    area[:, ~tracked] = UNTRACKED
    parts = [area]
    if labels is not None:
        index = {m: i for i, m in enumerate(model_names)}
        band = np.full((LABEL_HEIGHT, T, 3), 40, dtype=np.uint8)
        for t, label in enumerate(labels):
            if label in index:
                band[:, t] = model_colors(index[label])
        parts += [np.full((LABEL_GAP, T, 3), 20, dtype=np.uint8), band]
    if hidden is not None:
        strip = np.full((HIDDEN_HEIGHT, T, 3), 40, dtype=np.uint8)
        strip[:, np.asarray(hidden, dtype=bool)] = colors.HIDDEN
        parts += [np.full((LABEL_GAP, T, 3), 20, dtype=np.uint8), strip]
    return np.ascontiguousarray(np.concatenate(parts, axis=0))


class _Windowed:
    """``windowed_mean``'s result: the means, and the rows they were taken of (to carry into the next block)."""

    def __init__(self, mean: np.ndarray, raw: np.ndarray) -> None:
        self.mean, self.raw = mean, raw


def windowed_mean(values: np.ndarray, tail: np.ndarray, window: int = EVIDENCE_WINDOW) -> _Windowed:
    """Per row of ``values`` (T, K), the mean of it and the rows before it, at most ``window`` rows in all;
    ``tail``: the rows before the first (the previous block's last, at most ``window - 1``)."""
    rows = np.concatenate([tail, values])
    csum = np.concatenate([np.zeros((1, rows.shape[1])), np.cumsum(rows, axis=0)])
    end = np.arange(len(tail), len(rows)) + 1
    start = np.maximum(end - window, 0)
    return _Windowed((csum[end] - csum[start]) / (end - start)[:, None], values)


def finger_bands(points: np.ndarray, color: np.ndarray, radius: float) -> Any:
    """LineStrips2D columns of (n, 21, 2) keypoints: per frame the 5 finger strips wrist -> tip and the knuckle
    line, ``radius`` pixels wide (a band that a thinner skeleton on top runs inside)."""
    n = len(points)
    strips = np.concatenate([points[:, _FINGER_STRIPS], points[:, None, _KNUCKLES]], axis=1)  # (n, 6, 5, 2)
    return rr.LineStrips2D.columns(
        strips=strips.reshape(-1, 5, 2), colors=packed_colors(color, 6 * n),
        radii=np.full(6 * n, radius, dtype=np.float32)).partition(np.full(n, 6))


def _tick_step(span: int) -> int:
    """A round step that puts 4 to 10 frame ticks under ``span`` frames."""
    for step in (10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000):
        if span / step <= 10:
            return step
    return 10 ** int(np.ceil(np.log10(span / 10)))


class RerunRunLogger(BaseSink):
    """Buffers run frames and logs them in blocks with ``send_columns``; call ``close`` at the end (a run's sink,
    ``replay.sinks``)."""

    def __init__(self, stream: rr.RecordingStream, camera: Camera, model_names: Sequence[str], *,
                 image_format: str = "jpeg", timings: bool = True, block_frames: int = BLOCK_FRAMES,
                 t0_ns: int | None = None, shape: HandShape | None = None, has_truth: bool = True,
                 particles: bool = True, frame_range: tuple[int, int] | None = None,
                 blueprint_cameras: int = 1) -> None:
        """``t0_ns``: the timestamp of time 0, the recording's first frame (so runs of a frame range line up
        with ``replay view`` of the whole recording); default: the first frame logged. ``shape``: the
        subject's hand shape, for the particles' skeletons. ``frame_range``: the run's [start, stop), which
        fixes the posterior picture's scale (default: frames as they come, a pixel column each).

        The rig comes with the frames (``Frame.views``): at the first frame of a multi-camera recording the
        further cameras are logged, and where the stream's blueprint was made for ``blueprint_cameras``
        cameras and the rig has more, the run's blueprint for every camera is sent (the default blueprint)."""
        self.stream = stream
        self.camera = camera
        self.shape = shape
        self.model_names = tuple(model_names)
        self._media_type = f"image/{image_format}"
        self._timings = timings
        self._block_frames = block_frames
        self._block: list[FrameResult] = []
        self._t0: int | None = t0_ns
        self._last_label: str | None = None
        self._frames: list[int] = []
        self._posteriors: list[np.ndarray] = []
        self._labels: list[str | None] = []
        self._drawn = 0
        self._styled: set[str] = set()
        self._start_frame: int | None = None
        self._range = frame_range
        self._smoothed: list[SmoothedFrame] = []
        self._hidden: list[bool] = []
        self._truth_joints: dict[int, np.ndarray] = {}  # for the smoothed estimate's error, which comes later
        self._wrist_measured = True  # scored as the frames' results were (``FrameResult.wrist_measured``)
        self._evidence_tail = np.zeros((0, len(self.model_names)))  # the last frames' relative evidence
        self.views: tuple[RigCamera, ...] | None = None
        """The rig's cameras after camera 0 (known at the first frame)."""
        self._blueprint_cameras = blueprint_cameras
        self._has_truth, self._particles = has_truth, particles
        # Columns a frame in the posterior picture: wide enough that it reads as a strip chart.
        self.column = max(1, int(np.ceil(5 * POSTERIOR_HEIGHT / (frame_range[1] - frame_range[0])))) if frame_range else 1
        log_static_scene(stream, camera)
        # The observed keypoints as dots: the estimate's bones (and the ground truth's band) draw the hand.
        stream.log("world/camera/keypoints", skeleton_annotations(bones=False), static=True)
        for name, order in DRAW_ORDER.items():
            archetype = rr.Points2D if name in ("keypoints", "estimate") else rr.LineStrips2D
            stream.log(f"world/camera/{name}", archetype.from_fields(draw_order=order), static=True)
        stream.log("legend", rr.TextDocument(legend_markdown(self.model_names, has_truth, particles),
                                             media_type=rr.MediaType.MARKDOWN), static=True)
        for i, name in enumerate(self.model_names):
            color = model_colors(np.array(i)).tolist()
            for prefix in ("posterior", "evidence", "phase"):
                if prefix != "phase" or name != "free":
                    stream.log(f"{prefix}/{name}", rr.SeriesLines(colors=[color], names=[name]), static=True)
        for entity, (color, name) in _SERIES_COLORS.items():
            stream.log(entity, rr.SeriesLines(colors=[color], names=[name]), static=True)

    def _log_views(self, frame: Frame) -> None:
        """The rig's further cameras, once: their pose and pinhole, and their 2D entities styled as camera 0's."""
        self.views = tuple(o.camera for o in frame.views)
        log_rig(self.stream, self.views)
        if self.views:
            self.stream.log("legend", rr.TextDocument(legend_markdown(
                self.model_names, self._has_truth, self._particles, 1 + len(self.views)),
                media_type=rr.MediaType.MARKDOWN), static=True)
        for c in range(1, 1 + len(self.views)):
            entity = camera_entity(c)
            self.stream.log(f"{entity}/keypoints", skeleton_annotations(bones=False), static=True)
            for name, order in DRAW_ORDER.items():
                archetype = rr.Points2D if name in ("keypoints", "estimate") else rr.LineStrips2D
                self.stream.log(f"{entity}/{name}", archetype.from_fields(draw_order=order), static=True)
            self.stream.log(f"error/pixels_camera{c}", rr.SeriesLines(
                colors=[_VIEW_ERROR_COLORS[(c - 1) % len(_VIEW_ERROR_COLORS)]], names=[f"2D error, camera {c} (px)"]),
                static=True)
        if 1 + len(self.views) > self._blueprint_cameras:
            self.stream.send_blueprint(run_blueprint(self.model_names, self._has_truth, particles=self._particles,
                                                     timings=self._timings,
                                                     rig=Rig((RigCamera(self.camera), *self.views))))

    def add(self, result: FrameResult) -> None:
        if self.views is None:
            self._log_views(result.frame)
        self._block.append(result)
        d = result.estimate.decision
        self._frames.append(result.frame.index)
        self._posteriors.append(np.array([d.posterior[m] for m in self.model_names]))
        self._labels.append(result.frame.label)
        self._hidden.append(bool(np.any(result.occluded & (result.frame.keypoints[:, 2] > 0))))
        if result.frame.joints is not None:
            self._truth_joints[result.frame.index] = np.asarray(result.frame.joints, dtype=np.float32)
            self._wrist_measured = result.wrist_measured
        if self._start_frame is None:
            self._start_frame = result.frame.index
        if len(self._block) >= self._block_frames:
            self._flush()
            if len(self._frames) - self._drawn >= LIVE_BANDS_EVERY and self._block_frames < BLOCK_FRAMES:
                self._bands()

    def close(self) -> None:
        self._flush()
        self._bands()
        self._flush_smoothed()

    def add_smoothed(self, smoothed: SmoothedFrame) -> None:
        """One smoothed frame (``replay run --smooth``), logged in blocks as they come."""
        self._smoothed.append(smoothed)
        if len(self._smoothed) >= self._block_frames:
            self._flush_smoothed()

    def _flush_smoothed(self) -> None:
        if not self._smoothed:
            return
        block, self._smoothed = self._smoothed, []
        t0 = self._t0 if self._t0 is not None else block[0].timestamp_ns
        n = len(block)
        times = timeline_columns(np.array([b.frame for b in block], dtype=np.int64),
                                 np.array([(b.timestamp_ns - t0) * 1e-9 for b in block]))
        ids, classes = np.tile(np.arange(21), n), np.full(21 * n, CLASS_SMOOTHED, dtype=np.uint16)  # white bones
        self.stream.send_columns("world/camera/smoothed", indexes=times, columns=finger_bands(
            np.stack([b.keypoints for b in block]), _SMOOTHED_COLOR, 1.6))
        joints = np.stack([b.joints for b in block])
        for c, camera in enumerate(self.views or (), start=1):
            self.stream.send_columns(f"{camera_entity(c)}/smoothed", indexes=times, columns=finger_bands(
                camera.project(joints), _SMOOTHED_COLOR, 1.6))
        self.stream.send_columns("world/smoothed/joints", indexes=times, columns=rr.Points3D.columns(
            positions=joints.reshape(-1, 3), keypoint_ids=ids, class_ids=classes,
            colors=packed_colors(_SMOOTHED_COLOR, 21 * n), radii=np.full(21 * n, 0.003, dtype=np.float32)
        ).partition(np.full(n, 21)))
        # Its errors as the filtered estimate's (``runner.frame_result``), against the truth kept from its frame.
        rows = [i for i, b in enumerate(block) if b.frame in self._truth_joints]
        if rows:
            truth = np.stack([self._truth_joints.pop(block[i].frame) for i in rows]).astype(float)
            est = joints[rows].astype(float)
            at = timeline_columns(np.array([b.frame for b in block], dtype=np.int64),
                                  np.array([(b.timestamp_ns - t0) * 1e-9 for b in block]), rows)
            scored = slice(None) if self._wrist_measured else scored_joints(False)  # measured: as ever, to the bit
            aligned = root_aligned_errors(est, truth, self._wrist_measured)
            for entity, values in (
                    ("error/smoothed_mm", 1000.0 * joint_errors(est, truth)[..., scored].mean(axis=-1)),
                    ("error/smoothed_wrist_aligned_mm", 1000.0 * aligned[..., 1:].mean(axis=-1))):
                self.stream.send_columns(entity, indexes=at, columns=rr.Scalars.columns(scalars=values))

    def _flush(self) -> None:
        if not self._block:
            return
        block, self._block = self._block, []
        if self._t0 is None:
            self._t0 = block[0].frame.timestamp_ns
        self._last_label = log_block(self.stream, [r.frame for r in block], self._t0, self._last_label,
                                     self._media_type)
        _BlockLogger(self, block).log()

    @property
    def picture_origin(self) -> int:
        """The frame of the posterior picture's first column."""
        if self._range is not None:
            return self._range[0]
        return self._start_frame if self._start_frame is not None else 0

    def _bands(self) -> None:
        """The stacked posterior of every frame so far, static, with ticks and a legend beside it."""
        if not self._frames or len(self._frames) == self._drawn:
            return
        self._drawn = len(self._frames)
        first = self.picture_origin
        span = self._frames[-1] - first + 1
        posterior = np.zeros((span, len(self.model_names)))
        labels: list[str | None] = [None] * span
        hidden = np.zeros(span, dtype=bool)
        for f, p, lab, hid in zip(self._frames, self._posteriors, self._labels, self._hidden, strict=True):
            posterior[f - first] = p
            labels[f - first] = lab
            hidden[f - first] = hid
        has_labels = any(lab is not None for lab in labels)
        picture = np.repeat(posterior_picture(posterior, labels if has_labels else None, self.model_names,
                                              hidden if hidden.any() else None), self.column, axis=1)
        s = self.stream
        s.log("posterior_bands/image", rr.Image(picture), static=True)
        height = picture.shape[0]
        step = _tick_step(span)
        ticks = np.arange(int(np.ceil(first / step)) * step, first + span, step)
        s.log("posterior_bands/ticks", rr.Points2D(
            positions=[[(t - first + 0.5) * self.column, height + 4] for t in ticks], radii=1.5,
            colors=[[200, 200, 200]], labels=[str(t) for t in ticks], show_labels=True), static=True)


def _fill_modes(n: int) -> pa.Array:
    """``n`` capsules' fill mode (transparent, major wireframe) as the Arrow array Rerun would build: Rerun's
    converter turns a list of ``FillMode`` values into it one value at a time, ~10 ms a block of 256 frames."""
    return pa.array(np.full(n, rr.components.FillMode.TransparentFillMajorWireframe.value, dtype=np.uint8),
                    type=pa.uint8())


class _BlockLogger:
    """Logs one block of run frames (the columns of ``RerunRunLogger``)."""

    def __init__(self, owner: RerunRunLogger, block: list[FrameResult]) -> None:
        self.o = owner
        self.block = block
        self.index = np.array([r.frame.index for r in block], dtype=np.int64)
        assert owner._t0 is not None
        self.seconds = np.array([(r.frame.timestamp_ns - owner._t0) * 1e-9 for r in block])
        self._all_times: list[rr.TimeColumn] | None = None

    def times(self, rows: Sequence[int] | slice = slice(None)) -> list[rr.TimeColumn]:
        if rows == slice(None) if isinstance(rows, slice) else len(rows) == len(self.index):
            # every row (rows are increasing, so all of them in order): one pair of columns for the whole block,
            # not one an entity (a block sends some fifty)
            if self._all_times is None:
                self._all_times = timeline_columns(self.index, self.seconds)
            return self._all_times
        return timeline_columns(self.index, self.seconds, rows)

    def send(self, entity: str, columns: Any, rows: Sequence[int] | slice = slice(None)) -> None:
        self.o.stream.send_columns(entity, indexes=self.times(rows), columns=columns)

    def scalars(self, entity: str, values: Sequence[float | None]) -> None:
        rows = [i for i, v in enumerate(values) if v is not None and math.isfinite(v)]  # np.isfinite: 1 us a call
        if rows:
            self.send(entity, rr.Scalars.columns(scalars=np.array([values[i] for i in rows], dtype=float)), rows)

    def skeleton2d(self, entity: str, points: np.ndarray, color: np.ndarray, class_id: int,
                   rows: Sequence[int] | slice = slice(None)) -> None:
        n = len(points)
        self.send(entity, rr.Points2D.columns(
            positions=points.reshape(-1, 2), keypoint_ids=np.tile(np.arange(21), n),
            class_ids=np.full(21 * n, class_id, dtype=np.uint16), colors=packed_colors(color, 21 * n),
            radii=np.full(21 * n, 1.5, dtype=np.float32)).partition(np.full(n, 21)), rows)

    def log(self) -> None:
        b = self.block
        est = [r.estimate for r in b]
        self.skeleton2d("world/camera/estimate", np.stack([e.keypoints for e in est]), _ESTIMATE_COLOR, CLASS_ESTIMATE)
        self._truth()
        self._occluded()
        joints = np.stack([e.joints for e in est])
        self._views(joints)
        self.send("world/tracker/joints", rr.Points3D.columns(
            positions=joints.reshape(-1, 3), keypoint_ids=np.tile(np.arange(21), len(b)),
            class_ids=np.full(21 * len(b), CLASS_ESTIMATE, dtype=np.uint16),
            colors=packed_colors(_ESTIMATE_COLOR, 21 * len(b)),
            radii=np.full(21 * len(b), 0.004, dtype=np.float32)).partition(np.full(len(b), 21)))
        self._capsules(joints)
        self._cursor()
        self._particles()
        self._latent()
        self._decisions()
        self._events()

    def _cursor(self) -> None:
        """The current frame in the posterior picture: a vertical line through its column."""
        x = (self.index - self.o.picture_origin + 0.5) * self.o.column
        # A file gets the picture at the end, after every cursor: they span the tallest it can be.
        height = POSTERIOR_HEIGHT + 2 * LABEL_GAP + LABEL_HEIGHT + HIDDEN_HEIGHT
        strips = np.stack([np.stack([x, np.full(len(x), -3.0)], axis=1),
                           np.stack([x, np.full(len(x), height + 3.0)], axis=1)], axis=1)  # (n, 2, 2)
        self.send("posterior_bands/cursor", rr.LineStrips2D.columns(
            strips=strips, colors=packed_colors(np.array([255, 255, 255]), len(x)),
            radii=np.full(len(x), 0.6 * max(self.o.column, 1) + 0.4, dtype=np.float32)))

    def _truth(self) -> None:
        rows = [i for i, r in enumerate(self.block) if r.frame.joints is not None]
        if rows:
            uv = np.stack([self.o.camera.project(np.asarray(self.block[i].frame.joints)) for i in rows])
            self.send("world/camera/ground_truth", finger_bands(uv, _TRUTH_COLOR, 3.5), rows)
            self.scalars("error/mpjpe_mm", [r.error_mm for r in self.block])
            self.scalars("error/wrist_aligned_mm", [r.aligned_error_mm for r in self.block])
        self.scalars("error/pixels", [r.pixel_error for r in self.block])

    def _views(self, joints: np.ndarray) -> None:
        """Cameras 1, 2, ...: the estimate projected into each (thin blue bones), the ground truth's band and
        the 2D error in that view (against the true projection, else the view's visible keypoints)."""
        with_truth = np.array([r.frame.joints is not None for r in self.block])
        rows = np.flatnonzero(with_truth).tolist()
        truth = np.stack([np.asarray(self.block[i].frame.joints, dtype=float) for i in rows]) if rows else None
        for c, camera in enumerate(self.o.views or (), start=1):
            entity = camera_entity(c)
            uv = camera.project(joints)
            self.skeleton2d(f"{entity}/estimate", uv, _ESTIMATE_COLOR, CLASS_ESTIMATE)
            # As camera 0's error (runner.frame_result): against the truth's projection, else the view's visible
            # keypoints; NaN (left out) where a frame has neither.
            seen = np.stack([r.frame.views[c - 1].keypoints for r in self.block])
            visible = seen[..., 2] > 0  # a missing keypoint's x, y may be NaN
            with np.errstate(invalid="ignore"):
                errors = (np.where(visible, pixel_errors(uv, seen[..., :2]), 0.0).sum(axis=1)
                          / visible.sum(axis=1))
            if truth is not None:
                truth_uv = camera.project(truth)
                self.send(f"{entity}/ground_truth", finger_bands(truth_uv, _TRUTH_COLOR, 3.5), rows)
                errors[with_truth] = pixel_errors(uv[with_truth], truth_uv).mean(axis=1)
            self.scalars(f"error/pixels_camera{c}", errors.tolist())

    def _occluded(self) -> None:
        """The rings round the keypoints the occlusion hid: camera 0's, and each fused camera's where the block's
        results say what it hid there (a run's own log, and a run file viewed again: ``view_run`` draws it again)."""
        self._rings("world/camera/occluded", [(r.frame.keypoints, r.occluded) for r in self.block])
        masks = [r.view_occluded for r in self.block]
        fused = min((0 if m is None else len(m)) for m in masks) if masks else 0
        for c in range(1, fused + 1):
            self._rings(f"{camera_entity(c)}/occluded",
                        [(r.frame.views[c - 1].keypoints, m[c - 1]) for r, m in zip(self.block, masks) if m is not None])

    def _rings(self, entity: str, frames: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        points, lengths = [], []
        for keypoints, occluded in frames:
            seen = occluded & (keypoints[:, 2] > 0)
            points.append(keypoints[seen, :2])
            lengths.append(int(seen.sum()))
        if sum(lengths):
            pts = np.concatenate(points).astype(float)
            self.send(entity, rr.LineStrips2D.columns(
                strips=pts[:, None, :] + RING_RADIUS_PX * _RING[None], colors=packed_colors(_HIDDEN_COLOR, len(pts)),
                radii=np.full(len(pts), RING_WIDTH_PX, dtype=np.float32)).partition(lengths))

    def _capsules(self, joints: np.ndarray) -> None:
        start = joints[:, _BONES[:, 0]].reshape(-1, 3)
        vec = (joints[:, _BONES[:, 1]] - joints[:, _BONES[:, 0]]).reshape(-1, 3)
        q = quat_from_z(vec)  # [w, x, y, z]; Rerun wants [x, y, z, w]
        self.send("world/tracker/hand", rr.Capsules3D.columns(
            lengths=np.linalg.norm(vec, axis=1), radii=np.full(len(vec), 0.006, dtype=np.float32),
            translations=start, quaternions=np.concatenate([q[:, 1:], q[:, :1]], axis=1),
            colors=packed_colors(_CAPSULE_COLOR, len(vec)),
            fill_mode=_fill_modes(len(vec)),
            line_radii=np.full(len(vec), 0.0002, dtype=np.float32)).partition(np.full(len(joints), len(_BONES))))

    def _particles(self) -> None:
        rows = [i for i, r in enumerate(self.block) if r.estimate.particles is not None]
        if not rows:
            return
        strips, strip_colors, strip_radii, strip_counts = [], [], [], []
        tips, tip_colors, tip_counts = [], [], []
        for i in rows:
            c = self.block[i].estimate.particles
            assert c is not None  # rows: the frames that have a cloud
            # At the precision the run file stores (float32), so `replay view RUN.mcap` logs the same values.
            w = c.weights.astype(np.float32).astype(float)
            order = np.argsort(-w, kind="stable")[:TIP_PARTICLES]
            joints = forward_kinematics(c.poses[order].astype(np.float32).astype(float), self.o.shape)
            ids = np.asarray(c.model_ids)[order]
            top = min(TOP_PARTICLES, len(order))
            strips.append(joints[:top][:, _FINGER_STRIPS].reshape(-1, 5, 3))
            strip_colors.append(np.repeat(model_colors(ids[:top]), 5, axis=0))
            heaviest = w[order[0]] if w[order[0]] > 0 else 1.0
            strip_radii.append(np.repeat(0.0003 + 0.0009 * w[order[:top]] / heaviest, 5))
            strip_counts.append(5 * top)
            tips.append(joints[:, _TIPS].reshape(-1, 3))
            tip_colors.append(np.repeat(model_colors(ids), 5, axis=0))
            tip_counts.append(5 * len(order))
        self.send("world/tracker/particles", rr.LineStrips3D.columns(
            # one array each: rerun's numpy fast path
            strips=np.concatenate(strips), colors=packed_colors(np.concatenate(strip_colors)),
            radii=np.concatenate(strip_radii).astype(np.float32)).partition(strip_counts), rows)
        self.send("world/tracker/fingertips", rr.Points3D.columns(
            positions=np.concatenate(tips), colors=packed_colors(np.concatenate(tip_colors)),
            radii=np.full(sum(tip_counts), 0.001, dtype=np.float32)).partition(tip_counts), rows)
        ess = {i: c.ess for i in rows if (c := self.block[i].estimate.particles) is not None}
        self.scalars("tracker/ess", [ess.get(i) for i in range(len(self.block))])

    def _per_action(self, r: FrameResult) -> dict[str, tuple[float, np.ndarray]]:
        """Each action's (phase, latent) this frame: pf the weighted mean over its particles, lm its fit."""
        e, out = r.estimate, {}
        if e.particles is not None:  # the cloud at the run file's precision, converted once for every action
            c = e.particles
            ids = np.asarray(c.model_ids)
            weights = c.weights.astype(np.float32).astype(float)
            all_latents = c.latents.astype(np.float32).astype(float)
            phases = c.phases.astype(np.float32).astype(float)
        for k, name in enumerate(self.o.model_names[1:], start=1):
            if e.particles is not None:
                mine = ids == k
                w = weights[mine]
                if not mine.any() or w.sum() <= 0:
                    continue
                w = w / w.sum()
                latents = all_latents[mine]
                q = int(np.isfinite(latents).all(axis=0).sum())
                out[name] = (float(w @ phases[mine]), w @ latents[:, :q])
            elif e.fits is not None and name in e.fits and np.isfinite(e.fits[name].phase):
                out[name] = (float(e.fits[name].phase), np.asarray(e.fits[name].latent, dtype=float))
        return out

    def _latent(self) -> None:
        per_frame = [self._per_action(r) for r in self.block]
        for name in self.o.model_names[1:]:
            self.scalars(f"phase/{name}", [f[name][0] if name in f else None for f in per_frame])
            q = max((len(f[name][1]) for f in per_frame if name in f), default=0)
            for i in range(q):
                entity = f"latent/{name}/a{i + 1}"
                if entity not in self.o._styled:
                    self.o.stream.log(entity, rr.SeriesLines(colors=[_LATENT_COLORS[i % len(_LATENT_COLORS)]],
                                                             names=[f"a{i + 1}"]), static=True)
                    self.o._styled.add(entity)
                self.scalars(entity, [f[name][1][i] if name in f and len(f[name][1]) > i else None for f in per_frame])
        # The action the tracker is in, whichever it is: the view that follows the switches.
        active = [f.get(r.estimate.decision.model) for r, f in zip(self.block, per_frame, strict=True)]
        q = max((len(a[1]) for a in active if a is not None), default=0)
        for i in range(q):
            entity = f"active_latent/a{i + 1}"
            if entity not in self.o._styled:
                # Points: a line would join one execution's last frame to the next one's first, across free.
                self.o.stream.log(entity, rr.SeriesPoints(colors=[_LATENT_COLORS[i % len(_LATENT_COLORS)]],
                                                          names=[f"a{i + 1}"], marker_sizes=[1.5]), static=True)
                self.o._styled.add(entity)
            self.scalars(entity, [a[1][i] if a is not None and len(a[1]) > i else None for a in active])
        if self.o._timings:
            # The first frames' times hold the tracker's initialisation and, on a fresh install, the compiled
            # kernels' compilation (24 s and 4 s for pf): left out, so the steps stay readable.
            start = self.o._start_frame or 0
            self.scalars("perf/step_ms", [1000.0 * r.compute_seconds if r.frame.index - start >= STARTUP_FRAMES
                                          else None for r in self.block])

    def _decisions(self) -> None:
        names = self.o.model_names
        evidence = np.array([[r.estimate.decision.log_evidence[m] for m in names] for r in self.block], dtype=float)
        finite = np.isfinite(evidence)
        best = np.where(finite.any(axis=1), np.max(np.where(finite, evidence, -np.inf), axis=1), 0.0)
        relative = windowed_mean(np.maximum(np.where(finite, evidence - best[:, None], EVIDENCE_RANGE[0]),
                                            EVIDENCE_RANGE[0]), self.o._evidence_tail)
        self.o._evidence_tail = np.concatenate([self.o._evidence_tail, relative.raw])[-(EVIDENCE_WINDOW - 1):]
        for k, name in enumerate(names):
            self.scalars(f"posterior/{name}", [r.estimate.decision.posterior[name] for r in self.block])
            self.scalars(f"evidence/{name}", list(relative.mean[:, k]))
        for i, r in enumerate(self.block):
            d = r.estimate.decision
            if not d.switched:
                continue
            self.o.stream.set_time("frame", sequence=int(self.index[i]))
            self.o.stream.set_time("time", duration=float(self.seconds[i]))
            why = _REASONS.get(d.reason, d.reason)
            self.o.stream.log("decisions", rr.TextLog(
                f"frame {self.index[i]}: {d.previous} → {d.model}, posterior {d.posterior[d.model]:.2f} ({why})",
                level="INFO"))


    def _events(self) -> None:
        """Shape changes and lost-track recoveries: entries of the ``decisions`` log, and the hand length."""
        self.scalars("tracker/hand_length_mm", [1000.0 * r.estimate.shape_change.shape.hand_length()
                                                if r.estimate.shape_change is not None else None for r in self.block])
        for i, r in enumerate(self.block):
            change, recovery = r.estimate.shape_change, r.estimate.recovery
            if change is None and recovery is None:
                continue
            self.o.stream.set_time("frame", sequence=int(self.index[i]))
            self.o.stream.set_time("time", duration=float(self.seconds[i]))
            if change is not None:
                detail = (f", {change.frames} frames, {change.start_pixel_error:.2f} -> {change.pixel_error:.2f} px"
                          if change.frames else "")
                self.o.stream.log("decisions", rr.TextLog(
                    f"frame {self.index[i]}: hand shape {change.source} (hand length "
                    f"{1000.0 * change.shape.hand_length():.1f} mm{detail})", level="INFO"))
            if recovery is not None:
                self.o.stream.log("decisions", rr.TextLog(
                    f"frame {self.index[i]}: lost track recovered ({recovery.reason}: {recovery.pixel_error_before:.1f} "
                    f"-> {recovery.pixel_error_after:.1f} px, cost {recovery.cost_before:.1f} -> "
                    f"{recovery.cost_after:.1f})", level="WARN"))


def write_run_rrd(run_path: str | os.PathLike[str], out: str | os.PathLike[str], *, recordings_dir: Path | None = None,
                  overwrite: bool = False, progress: Callable[[int], None] | None = None) -> int:
    """Render a finished run file to an .rrd, without rerunning the tracker; returns the frames logged.

    The recording comes from the run's lineage (its sha256 checked; ``recordings_dir`` is searched first
    by file name). The log is what ``replay run`` wrote beside the run file: the same entities, values,
    recording id and blueprint (with the particle clouds only where the run file kept them), and for a run
    on corrupted keypoints (its lineage's ``corruption``) the keypoints the tracker saw, drawn again (and with
    the run's confidence calibration, ``confidence_calibration``, mapped again).
    ``progress`` is called with 1 after each frame (e.g. a progress bar's ``update``)."""
    run_path = Path(run_path)
    run = read_run(run_path)
    recording_path = locate_recording(run, recordings_dir)
    count = 0
    with RecordingReader(recording_path) as reader:
        stream = open_stream(str(run.lineage["run_id"]))
        with atomic_path(out, overwrite=overwrite, what=".rrd file", inputs=[run_path, recording_path],
                         check=rrd_problem) as tmp:
            timings = bool(run.lineage.get("timings", True))
            tracker = str(run.lineage.get("tracker", ""))
            # A run of a tracker this version does not know (renamed, or newer) gets no particle views.
            particles = tracker in DESCRIPTIONS and describe(tracker).has_particles
            attach_file_sink(stream, tmp, run_blueprint(
                run.model_names, reader.has_joints, particles=particles, timings=timings, rig=reader.rig))
            logger = RerunRunLogger(stream, reader.camera, run.model_names, image_format=reader.image_format,
                                    timings=timings, t0_ns=reader.start_ns, shape=reader.shape,
                                    has_truth=reader.has_joints, particles=particles,
                                    frame_range=tuple(run.lineage["frames"]), blueprint_cameras=reader.n_cameras)
            corruption, seed = _lineage_corruption(run.lineage, run_path), int(run.lineage.get("seed") or 0)
            clean, corrupted = corrupted_keypoints(reader, corruption, seed)
            frames = reader.frames()
            stamps: dict[int, int] = {}
            if corrupted is not None:  # and the further cameras the run fused, each as the run drew it
                fused = int((run.lineage.get("settings") or {}).get("views", 1)) - 1
                views = corrupted_views(reader, corruption, seed, fused) if fused > 0 else []
                frames = corrupted_frames(frames, corrupted, views)
            calibration = _lineage_calibration(run.lineage, run_path)
            if calibration is not None:  # the confidences the tracker saw, mapped as the run mapped them
                frames = calibrated_frames(frames, calibration)
            wrist_measured = wrist_is_measured(reader.info)
            view_masks = _lineage_view_masks(run.lineage, run_path, reader.n_frames, seed)
            first = True
            for step in iter_run_frames(run_path):
                frame = next(f for f in frames if f.index >= step.frame)
                if frame.index != step.frame:
                    raise InputError(f"run frame {step.frame} is not in recording {recording_path}", run_path)
                # What the occlusion hid is what the tracker missed although the recording saw it.
                occluded = step.hidden & (frame.keypoints[:, 2] > 0)
                view_occluded = None
                if view_masks is not None:
                    if not np.array_equal(view_masks[0, frame.index] & (frame.keypoints[:, 2] > 0) & (not first),
                                          occluded & (not first)):
                        view_masks = None  # not the occlusion this run drew (another version's): no rings but camera 0's
                    else:  # the first frame is seen whole in every view, as the run saw it (runner._replay)
                        view_occluded = view_masks[1:, frame.index] & (not first)
                first = False
                logger.add(frame_result(frame, step.estimate, step.hidden, occluded, step.compute_seconds,
                                        reader.camera.project, None if clean is None else clean[frame.index],
                                        wrist_measured=wrist_measured, view_occluded=view_occluded))
                stamps[frame.index] = frame.timestamp_ns
                count += 1
                if progress is not None:
                    progress(1)
            if run.smoothed is not None:  # a --smooth run: its smoothed estimate, as the run logged it
                sm = run.smoothed
                for i, f in enumerate(run.frames.tolist()):
                    if f in stamps:
                        logger.add_smoothed(SmoothedFrame(f, stamps[f], sm.poses[i], sm.joints[i], sm.keypoints[i],
                                                          "", float("nan")))
            logger.close()
            finish_file_stream(stream, tmp)  # as write_rrd: a sink stopped by a full disk is one line (rrd_problem)
    return count


def _lineage_view_masks(lineage: dict[str, Any], run_path: Path, n_frames: int, seed: int) -> np.ndarray | None:
    """(n_cameras, n_frames, 21) the occlusion of every camera a run fused, drawn again as ``prepare`` drew it
    (``runner.run_masks`` from the seed's occlusion generator); None for a run of one camera."""
    fused = int((lineage.get("settings") or {}).get("views", 1))
    if fused < 2:
        return None
    try:
        spec = parse_occlusion(str((lineage.get("occlusion") or {}).get("spec", "none")))
        first = int(lineage["frames"][0])
        return run_masks(spec, n_frames, fused, first, rngs(seed)[1])
    except (ValueError, KeyError, TypeError, IndexError) as error:
        raise InputError(f"the lineage's occlusion: {error}", run_path) from None


def _lineage_calibration(lineage: dict[str, Any], run_path: Path) -> ConfidenceCalibration | None:
    """The confidence calibration a run's lineage records (None where it has none): the file at its recorded path,
    which must still hold the bytes the run used."""
    record = lineage.get("confidence_calibration")
    if not record:
        return None
    path = Path(str(record.get("path")))
    if not path.is_file():
        raise InputError(f"the run's confidence-calibration file {path} is gone: the view needs the confidences "
                         "the tracker saw", run_path)
    if sha256_file(path) != record.get("sha256"):
        raise InputError(f"the run's confidence-calibration file {path} has changed since the run "
                         f"(sha256 {str(record.get('sha256'))[:12]} recorded)", run_path)
    return load_calibration(path).calibration


def _lineage_corruption(lineage: dict[str, Any], run_path: Path) -> CorruptionSpec:
    """The detector error model a run's lineage records (the empty spec where it has none)."""
    try:
        return parse_corruption(str((lineage.get("corruption") or {}).get("spec", "none")))
    except ValueError as error:
        raise InputError(f"the lineage's corruption: {error}", run_path) from None


def diff_blueprint(has_truth: bool, rig: Rig | None = None) -> rrb.Blueprint:
    """Both runs in the camera (every camera of a ``rig``) and in 3D on top (and the rig in 3D); their errors
    and the distance between them; the decisions."""
    n_cameras = 1 if rig is None else len(rig)
    # Without the cameras' 2D skeletons (drawn on their image planes they doubled each hand), the eye on run A's
    # hand as in the run view.
    hand = rrb.Spatial3DView(name="3D: A blue, B magenta, ground truth gold", origin="world",
                             defaults=[rr.Points3D.from_fields(show_labels=False)],
                             contents=["+ /world/**", *(f"- /{camera_entity(c)}/{e}" for c in range(n_cameras)
                                                        for e in _DIFF_2D)],
                             eye_controls=rrb.EyeControls3D(position=EYE_POSITION, look_target=(0.0, 0.0, 0.5),
                                                            eye_up=(0.0, -1.0, 0.0), tracking_entity="world/diff/a"))
    series = [rrb.TimeSeriesView(name="distance between the estimates (mm)", origin="diff/distance",
                                 plot_legend=rrb.PlotLegend(corner="LeftTop"))]
    if has_truth:
        series.insert(0, rrb.TimeSeriesView(name="wrist-aligned 3D error (mm)", origin="diff/error",
                                            plot_legend=rrb.PlotLegend(corner="LeftTop")))
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                camera_views(n_cameras, rr.Points2D.from_fields(show_labels=False),
                             first="camera: A blue, B magenta, ground truth gold"),
                hand if rig is None or n_cameras == 1 else rrb.Vertical(hand, rig_view(rig, _DIFF_2D), row_shares=[3, 2]),
            ),
            rrb.Horizontal(*series, rrb.TextLogView(name="decisions of A and B", origin="diff/decisions",
                                                    columns=TEXT_LOG_COLUMNS)),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="frame", state="collapsed"),
        collapse_panels=True,
    )


_DIFF_2D = ("a", "b", "ground_truth")
"""What the diff draws in each camera (``world/camera/a``, ...): left out of the 3D views."""
_DIFF_DRAW_ORDER = {"ground_truth": DRAW_ORDER["ground_truth"], "b": DRAW_ORDER["smoothed"], "a": DRAW_ORDER["estimate"]}
"""The diff's camera views, bottom to top: the ground truth's wide band, B's narrower one, A's thin bones."""
_DIFF_BANDS = {"ground_truth": 3.5, "b": 2.0}
"""Half-widths (px) of the diff's bands in the camera views."""
_RUN_B_COLOR = np.array([*colors.RUN_B, 255], dtype=np.uint8)


def write_diff_rrd(diff: RunDiff, out: str | os.PathLike[str], *, overwrite: bool = False,
                   inputs: Sequence[Path] = ()) -> None:
    """Both runs of ``diff`` on one Rerun timeline: skeletons of A, B and the ground truth (every camera of the
    recording and 3D), the errors and the distance between the estimates, and a log line wherever the decisions
    part or meet."""
    rec = diff.recording
    stream = open_stream(f"diff-{diff.a.lineage.get('run_id')}-{diff.b.lineage.get('run_id')}")
    ia = np.searchsorted(diff.a.frames, diff.frames)
    ib = np.searchsorted(diff.b.frames, diff.frames)
    t0 = int(rec.timestamps_ns[0]) if rec is not None else int(diff.a.timestamps_ns[0])
    seconds = (diff.a.timestamps_ns[ia] - t0) * 1e-9
    times = timeline_columns(diff.frames, seconds)
    n = len(diff.frames)
    with atomic_path(out, overwrite=overwrite, what=".rrd file", inputs=inputs) as tmp:
        attach_file_sink(stream, tmp, diff_blueprint(diff.has_truth, rec.rig if rec is not None else None))
        cameras = rec.rig.cameras if rec is not None else ()
        if rec is not None:
            log_static_scene(stream, rec.camera, rec.rig.cameras[1:])
            for c in range(len(cameras)):
                for name, order in _DIFF_DRAW_ORDER.items():
                    archetype = rr.Points2D if name == "a" else rr.LineStrips2D
                    stream.log(f"{camera_entity(c)}/{name}", archetype.from_fields(draw_order=order), static=True)

        def skeleton(entity: str, joints: np.ndarray, class_id: int) -> None:
            stream.send_columns(entity, indexes=times, columns=rr.Points3D.columns(
                positions=joints.reshape(-1, 3), keypoint_ids=np.tile(np.arange(21), n),
                class_ids=np.full(21 * n, class_id, dtype=np.uint16),
                radii=np.full(21 * n, 0.003, dtype=np.float32)).partition(np.full(n, 21)))
            name = entity.rsplit("/", 1)[1]
            for c, camera in enumerate(cameras):
                uv = camera.project(joints)
                # As the run view: A's thin bones on top, B a narrower band and the ground truth a wide one under
                # them, so that where all three agree blue runs inside magenta inside gold and where they part
                # each shows.
                columns = (rr.Points2D.columns(
                    positions=uv.reshape(-1, 2), keypoint_ids=np.tile(np.arange(21), n),
                    class_ids=np.full(21 * n, class_id, dtype=np.uint16),
                    radii=np.full(21 * n, 1.5, dtype=np.float32)).partition(np.full(n, 21)) if name == "a" else
                    finger_bands(uv, _RUN_B_COLOR if name == "b" else _TRUTH_COLOR, _DIFF_BANDS[name]))
                stream.send_columns(f"{camera_entity(c)}/{name}", indexes=times, columns=columns)

        skeleton("world/diff/a", diff.a.joints[ia], CLASS_RUN_A)
        skeleton("world/diff/b", diff.b.joints[ib], CLASS_RUN_B)
        if rec is not None and rec.joints is not None:
            skeleton("world/diff/ground_truth", rec.joints[diff.frames], CLASS_TRUTH)
        series = [("diff/distance/estimates", diff.difference_mm, (220, 220, 220), "A-B distance")]
        if diff.has_truth:
            series += [("diff/error/a", diff.error_a_mm, colors.RUN_A, f"A: {diff.a.path.name}"),
                       ("diff/error/b", diff.error_b_mm, colors.RUN_B, f"B: {diff.b.path.name}")]
        for entity, values, color, name in series:
            stream.log(entity, rr.SeriesLines(colors=[color], names=[name]), static=True)
            keep = np.isfinite(values)
            stream.send_columns(entity, indexes=timeline_columns(diff.frames, seconds, np.flatnonzero(keep).tolist()),
                                columns=rr.Scalars.columns(scalars=values[keep]))
        stream.log("diff/distance/tolerance", rr.SeriesLines(colors=[(214, 39, 40)], names=[
            f"tolerance {diff.tolerance_mm:g} mm"]), static=True)
        stream.send_columns("diff/distance/tolerance", indexes=times,
                            columns=rr.Scalars.columns(scalars=np.full(n, diff.tolerance_mm)))
        differ = diff.decisions_differ
        for i in range(n):
            changed = i == 0 or differ[i] != differ[i - 1] or diff.decisions_a[i] != diff.decisions_a[i - 1] \
                or diff.decisions_b[i] != diff.decisions_b[i - 1]
            if not changed:
                continue
            stream.set_time("frame", sequence=int(diff.frames[i]))
            stream.set_time("time", duration=float(seconds[i]))
            verdict = "differ" if differ[i] else "agree"
            stream.log("diff/decisions", rr.TextLog(f"frame {diff.frames[i]}: A {diff.decisions_a[i]}, "
                                                    f"B {diff.decisions_b[i]} ({verdict})",
                                                    level="WARN" if differ[i] else "INFO"))
        stream.flush()
        stream.disconnect()
