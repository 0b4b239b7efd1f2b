"""Foxglove's well-known messages of a run file, so that Foxglove draws what a tracker did.

``FoxgloveViews`` is a sink of a run (``replay.sinks``) that adds, through the run writer's
``add_view`` (``formats.run_file``), beside the ``handreplay.v1`` messages (schemas/RUNS.md):

- ``/tf`` (``foxglove.FrameTransform``, once): ``world`` -> ``camera``. ``world`` is Foxglove's
  x forward, y left, z up with the camera at its origin; the camera frame is OpenCV's (x right,
  y down, z forward), so the rotation maps camera z to world x, camera x to world -y and camera y
  to world -z.
- ``/run/scene`` (``foxglove.SceneUpdate``, per frame): entity ``estimate`` (blue skeleton),
  ``ground_truth`` (gold, when the recording has it) and, when asked for, ``particles``: the K
  heaviest particles' skeletons in their model's colour, more opaque the heavier.
- ``/run/keypoints/annotations`` (``foxglove.ImageAnnotations``, per frame): the estimate's
  projected skeleton (blue), the keypoints the tracker saw (green) and those the run's occlusion
  hid (grey), and one line of text: frame, decided model with its posterior, error.
- ``/run/scalars`` (``handreplay.v1.RunScalars``, per frame): the key figures as plain fields.

Every stamp is the frame's log time (``log_ns``), which is the recording's frame time (schemas/RUNS.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

import handreplay.schemas as S
from handreplay.formats.recording_writer import timestamp as stamp
from handreplay.formats.run_file import FrameResult, RunWriter
from handreplay.replay import colors
from handreplay.replay.sinks import BaseSink
from handreplay.schemas.v1 import handreplay_pb2 as pb
from handreplay.tracking.hand_model import HandShape, forward_kinematics
from handreplay.tracking.rotations import matrix_to_quat

CAMERA_IN_WORLD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Columns: the camera's x, y, z axes in the world frame (x forward, y left, z up)."""
_BONES = np.array(S.SKELETON_EDGES, dtype=np.uint32).reshape(-1)
_BONE_INDICES = _BONES.tolist()
_LINE_WIDTH_M = 0.003


_COLORS: dict[tuple[int, int, int, float], Color] = {}
"""``_color``'s messages by value: a run's views use a handful of colours, six a frame."""


def _color(rgb: Sequence[int] | np.ndarray, alpha: float = 1.0) -> Color:
    """The colour ``rgb`` (0-255) at opacity ``alpha``; one message a value, which the caller's field copies."""
    key = (int(rgb[0]), int(rgb[1]), int(rgb[2]), float(alpha))
    color = _COLORS.get(key)
    if color is None:
        if len(_COLORS) >= 4096:  # particles' opacities vary: keep the cache small
            _COLORS.clear()
        color = _COLORS[key] = Color(r=key[0] / 255.0, g=key[1] / 255.0, b=key[2] / 255.0, a=key[3])
    return color


def frame_transform(ns: int) -> FrameTransform:
    """``world`` -> ``camera`` (the camera at the world origin, looking along world x)."""
    w, x, y, z = matrix_to_quat(CAMERA_IN_WORLD)
    message = FrameTransform(timestamp=stamp(ns), parent_frame_id=S.WORLD_FRAME_ID, child_frame_id=S.CAMERA_FRAME_ID)
    message.rotation.x, message.rotation.y, message.rotation.z, message.rotation.w = float(x), float(y), float(z), float(w)
    return message


def _wire_points(values: np.ndarray, field: int) -> bytes:
    """The points ``values`` (n, 2) or (n, 3) as protobuf wire bytes of the repeated ``Point2``/``Point3`` field
    number ``field``: what ``message.MergeFromString`` appends to that field.

    Building one ``Point3`` object a joint was most of what a frame's views cost (issue 26: ~0.3 ms of
    ``replay run``'s per-frame work beside the tracker); the C parser takes the bytes at once. A parsed
    point holds exactly the doubles a constructed one does (zeros included: proto3 then leaves them out
    of the serialisation either way), so the messages, and the run file's bytes, are the same."""
    values = np.ascontiguousarray(values, dtype="<f8")
    n, d = values.shape
    out = np.empty((n, 2 + 9 * d), dtype=np.uint8)
    out[:] = _wire_head(field, d)  # the tags and the submessage's size: the same bytes for every point
    out[:, 2:].reshape(n, d, 9)[:, :, 1:] = values.view(np.uint8).reshape(n, d, 8)  # each tag's 8 bytes
    return out.tobytes()


_WIRE_HEADS: dict[tuple[int, int], np.ndarray] = {}


def _wire_head(field: int, d: int) -> np.ndarray:
    """The fixed bytes of one point of ``_wire_points`` (its coordinates' bytes zero): the field's tag and the
    submessage's size, then per coordinate its tag and 8 bytes."""
    head = _WIRE_HEADS.get((field, d))
    if head is None:
        head = np.zeros(2 + 9 * d, dtype=np.uint8)
        head[0], head[1] = (field << 3) | 2, 9 * d  # a length-delimited submessage of 9 bytes a coordinate
        for k in range(d):
            head[2 + 9 * k] = ((k + 1) << 3) | 1  # field k + 1 (x, y, z), a 64-bit double
        _WIRE_HEADS[(field, d)] = head
    return head


_LINE_POINTS = LinePrimitive.DESCRIPTOR.fields_by_name["points"].number
_ANNOTATION_POINTS = PointsAnnotation.DESCRIPTOR.fields_by_name["points"].number


def _skeleton(joints: np.ndarray, rgb: Sequence[int] | np.ndarray, alpha: float = 1.0) -> LinePrimitive:
    """A LINE_LIST of the 20 bones over the 21 joints (indices, so each joint is stored once)."""
    line = LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=_LINE_WIDTH_M, color=_color(rgb, alpha),
                         indices=_BONE_INDICES)
    line.MergeFromString(_wire_points(np.asarray(joints, dtype=float), _LINE_POINTS))
    line.pose.orientation.w = 1.0
    return line


Memo = dict[str, tuple[bytes, Any]]
"""Per role (the estimate's skeleton, the observed keypoints, ...), the last message built and the bytes it was
built from (``_memoised``)."""


def _memoised(memo: Memo | None, role: str, values: np.ndarray, build: Callable[..., Any], *args: Any) -> Any:
    """``build(*args)``, or the message it gave for the last frame whose ``values`` had the same bytes (``memo``).

    A frame with nothing observed repeats the last estimate (lm-free), and turning a skeleton into
    protobuf points was most of what its views cost (issue 23, class 7). The messages are copied
    into the frame's and their stamps set there, so the bytes are those of messages built afresh."""
    key = np.ascontiguousarray(values).tobytes()
    last = memo.get(role) if memo is not None else None
    if last is not None and last[0] == key:
        return last[1]
    message = build(*args)
    if memo is not None:
        memo[role] = (key, message)
    return message


def scene_update(result: FrameResult, ns: int, shape: HandShape | None, particles: int,
                 memo: Memo | None = None) -> SceneUpdate:
    """The frame's skeletons: estimate, ground truth where known, the ``particles`` heaviest particles
    (``memo``: reuse the skeletons of the last frame whose joints were the same)."""
    update = SceneUpdate()
    frame = result.frame

    def entity(name: str) -> Any:  # a SceneEntity (protobuf's generated classes carry no type information)
        # Replaced every frame; a lifetime would make Foxglove drop it between frames when paused.
        return update.entities.add(timestamp=stamp(ns), frame_id=S.CAMERA_FRAME_ID, id=name)

    joints = np.asarray(result.estimate.joints, dtype=float)
    entity("estimate").lines.append(_memoised(memo, "estimate", joints, _skeleton, joints, colors.ESTIMATE))
    if frame.joints is not None:
        truth = np.asarray(frame.joints, dtype=float)
        entity("ground_truth").lines.append(_memoised(memo, "truth", truth, _skeleton, truth, colors.TRUTH))
    cloud = result.estimate.particles
    if particles > 0 and cloud is not None and len(cloud.weights):
        order = np.argsort(-np.asarray(cloud.weights), kind="stable")[:particles]
        joints = forward_kinematics(np.asarray(cloud.poses[order], dtype=float), shape)
        top = float(cloud.weights[order[0]]) or 1.0
        e = entity("particles")
        for k, i in enumerate(order):
            e.lines.append(_skeleton(joints[k], colors.model_colors(int(cloud.model_ids[i])),
                                     alpha=0.2 + 0.8 * float(cloud.weights[i]) / top))
    return update


def _points(uv: np.ndarray, kind: Any, rgb: Sequence[int], thickness: float) -> PointsAnnotation:
    # Foxglove puts the origin at the top-left corner of the top-left pixel, OpenCV at its centre.
    annotation = PointsAnnotation(type=kind, outline_color=_color(rgb), thickness=thickness)
    annotation.MergeFromString(_wire_points(np.asarray(uv, dtype=float).reshape(-1, 2) + 0.5, _ANNOTATION_POINTS))
    return annotation


def image_annotations(result: FrameResult, ns: int, model_names: Sequence[str],
                      memo: Memo | None = None) -> ImageAnnotations:
    """The estimate's projected skeleton, the keypoints the tracker saw and those it was denied, a caption
    (``memo``: reuse the points of the last frame whose pixels were the same)."""
    observed = result.frame.keypoints
    present = observed[:, 2] > 0
    return _annotations(np.asarray(result.estimate.keypoints, dtype=float), observed, present & ~result.hidden,
                        present & result.occluded, _caption(result), ns, memo, "")


def view_annotations(result: FrameResult, c: int, ns: int, memo: Memo | None = None) -> ImageAnnotations:
    """``image_annotations`` in further camera ``c`` >= 1 of the rig the tracker fused: the estimate projected
    through that camera, its keypoints as the tracker saw them (those its occlusion hid, ``view_occluded``,
    apart); the caption names the camera."""
    view = result.frame.views[c - 1]
    assert view.camera is not None and result.view_occluded is not None
    observed = view.keypoints
    present = observed[:, 2] > 0
    hidden = result.view_occluded[c - 1]
    return _annotations(view.camera.project(np.asarray(result.estimate.joints, dtype=float)), observed,
                        present & ~hidden, present & hidden, f"camera {c}, {_caption(result)}", ns, memo, str(c))


def _caption(result: FrameResult) -> str:
    d = result.estimate.decision
    text = f"frame {result.frame.index}: {d.model} (posterior {d.posterior.get(d.model, float('nan')):.2f})"
    if result.aligned_error_mm is not None:
        text += f", error {result.aligned_error_mm:.1f} mm wrist-aligned"
    return text


def _annotations(kp: np.ndarray, observed: np.ndarray, seen: np.ndarray, denied: np.ndarray, text: str, ns: int,
                 memo: Memo | None, camera: str) -> ImageAnnotations:
    """The skeleton of ``kp`` (21, 2), the ``seen`` and ``denied`` keypoints of ``observed`` (21, 3) and the caption
    ``text``; ``camera`` keeps each camera's points apart in ``memo``."""
    out = ImageAnnotations()
    for role, uv, kind, rgb, thickness in (("bones", kp[_BONES], PointsAnnotation.LINE_LIST, colors.ESTIMATE, 2.0),
                                           ("seen", observed[seen, :2], PointsAnnotation.POINTS, colors.OBSERVED, 6.0),
                                           ("denied", observed[denied, :2], PointsAnnotation.POINTS, colors.OCCLUDED,
                                            8.0)):
        if len(uv):
            values = np.asarray(uv, dtype=float)
            out.points.append(_memoised(memo, role + camera, values, _points, values, kind, rgb, thickness))
            out.points[-1].timestamp.CopyFrom(stamp(ns))
    caption = out.texts.add(timestamp=stamp(ns), text=text, font_size=14.0, text_color=_color((255, 255, 255)),
                            background_color=_color((0, 0, 0), 0.6))
    caption.position.x, caption.position.y = 8.0, 20.0
    return out


def run_scalars(result: FrameResult, model_names: Sequence[str], timings: bool) -> pb.RunScalars:
    """The key per-frame figures as plain fields."""
    e, d = result.estimate, result.estimate.decision
    # Python floats, not numpy arrays, for a handful of numbers: the same doubles, a tenth of the time.
    evidence = [float(d.log_evidence[m]) for m in model_names]
    finite = [v for v in evidence if math.isfinite(v)]
    best = max(finite) if finite else 0.0
    message = pb.RunScalars(frame=result.frame.index, timestamp_ns=int(result.frame.timestamp_ns), model=d.model,
                            model_index=list(model_names).index(d.model), phase=float(e.phase),
                            hidden_keypoints=int(np.count_nonzero(result.hidden)),
                            posterior=[float(d.posterior[m]) for m in model_names],
                            relative_log_evidence=[r if math.isfinite(r) else math.nan for r in (v - best for v in evidence)],
                            compute_ms=1000.0 * float(result.compute_seconds) if timings else 0.0)
    for field, value in (("error_mm", result.error_mm), ("wrist_aligned_error_mm", result.aligned_error_mm),
                         ("pixel_error", result.pixel_error)):
        if value is not None and math.isfinite(value):
            setattr(message, field, float(value))
    if e.particles is not None:
        message.ess = float(e.particles.ess)
    return message


class FoxgloveViews(BaseSink):
    """The Foxglove views of a run, frame by frame, into its run file (``RunWriter.add_view``); a run's sink
    (``replay.sinks``) that cares about frames only.

    ``scene_particles``: draw the K heaviest particles as skeletons in ``/run/scene`` (needs the
    subject's ``shape``; a shape change on a frame takes effect from that frame)."""

    def __init__(self, writer: RunWriter, *, timings: bool, shape: HandShape | None = None,
                 scene_particles: int = 0) -> None:
        self._writer = writer
        self._timings = timings
        self._shape = shape
        self._scene_particles = scene_particles
        self._started = False
        self._memo: Memo = {}

    def add(self, result: FrameResult) -> None:
        frame, ts = result.frame.index, int(result.frame.timestamp_ns)
        ns = self._writer.log_time(ts)
        if not self._started:
            self._writer.add_view(S.TOPIC_TF, frame_transform(ns), ts, 0)
            self._started = True
        if result.estimate.shape_change is not None:
            self._shape = result.estimate.shape_change.shape  # the hand the particles' skeletons have
        names = self._writer.model_names
        self._writer.add_view(S.TOPIC_RUN_SCALARS, run_scalars(result, names, self._timings), ts, frame)
        self._writer.add_view(S.TOPIC_RUN_SCENE, scene_update(result, ns, self._shape, self._scene_particles,
                                                              self._memo), ts, frame)
        self._writer.add_view(S.TOPIC_RUN_ANNOTATIONS, image_annotations(result, ns, names, self._memo), ts, frame)
        for c in range(1, 1 + (0 if result.view_occluded is None else len(result.view_occluded))):
            # each fused camera's own clock stamps its annotations, as its keypoints in the recording
            view_ns = int(result.frame.views[c - 1].timestamp_ns)
            self._writer.add_view(S.run_view_annotations_topic(c), view_annotations(result, c, view_ns, self._memo),
                                  ts, frame)
