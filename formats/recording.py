"""The in-memory form of one recorded hand sequence, as numpy arrays.

This is what writers take and readers give back; ``formats.recording_io`` maps it onto the
MCAP topics documented in ``schemas/TOPICS.md``. Conventions (docs/DESIGN.md): 27 pose
parameters ``[tx, ty, tz, qw, qx, qy, qz, 20 finger angles]`` in metres and radians,
21 keypoints in OpenPose/MediaPipe order, OpenCV camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape, default_shape
from handreplay.tracking.rig import Rig, RigCamera

FREE_LABEL = "free"
"""Per-frame label of frames that belong to no action."""

KEYPOINTS_DTYPE = np.dtype("<f4")
POSES_DTYPE = np.dtype("<f8")
JOINTS_DTYPE = np.dtype("<f8")
PHASE_DTYPE = np.dtype("<f8")
TIMESTAMPS_DTYPE = np.dtype("<i8")


@dataclass(frozen=True)
class Execution:
    """One execution of an action inside a sequence: frame indices into the sequence.

    ``start <= middle <= end`` are the key-posture frames (thesis 4.1.3), inclusive;
    the execution spans frames ``start .. end``.
    """

    action: str
    start: int
    middle: int
    end: int


@dataclass
class SequenceInfo:
    """Sequence-level metadata, stored as MCAP metadata records."""

    subject: str = "unknown"
    source: str = "unknown"
    fps: float = 30.0
    actions: list[str] = field(default_factory=list)
    executions: list[Execution] = field(default_factory=list)
    generator: dict[str, Any] = field(default_factory=dict)
    """Settings of whatever produced the sequence (generator, importer), JSON-serialisable."""
    extra: dict[str, str] = field(default_factory=dict)
    """Free-form string metadata a producer wants to keep."""
    hand_shape: str | None = None
    """What the recording's hand shape is: ``HAND_SHAPE_TRUTH`` (measured: calibrated from the ground-truth
    joints, or a synthetic subject's own), ``HAND_SHAPE_DEFAULT`` (a placeholder: nothing was known), or
    None (not said: recordings written before the key; see ``shape_is_ground_truth``)."""
    wrist: str | None = None
    """What the ground truth's joint 0 is: ``WRIST_MEASURED`` (the wrist, measured like the other joints),
    ``WRIST_ESTIMATED`` (not measured: an estimate made from other points, e.g. STB's, whose joint 0 is a palm
    centre; such a joint is neither scored nor observed, see ``wrist_is_measured``), or None (not said: measured,
    except in recordings written before the key by ``recorder import stb``)."""


HAND_SHAPE_TRUTH = "ground-truth"
HAND_SHAPE_DEFAULT = "default"
HAND_SHAPES = (HAND_SHAPE_TRUTH, HAND_SHAPE_DEFAULT)


def shape_is_ground_truth(info: SequenceInfo, shape: HandShape) -> bool:
    """Whether a recording's ``/hand/shape`` is the subject's true shape (schemas/TOPICS.md).

    ``info.hand_shape`` says so where the producer wrote it; a recording without the key counts as
    ground truth unless its shape is exactly the default hand, which is what every importer wrote
    before the key existed when it knew no shape (OpenPose, video).
    """
    if info.hand_shape is not None:
        return info.hand_shape == HAND_SHAPE_TRUTH
    return shape != default_shape()


WRIST_MEASURED = "measured"
WRIST_ESTIMATED = "estimated"
WRISTS = (WRIST_MEASURED, WRIST_ESTIMATED)
LEGACY_WRIST_NOTE = "joint0"
"""The ``extra`` key by which ``recorder import stb`` said, before ``SequenceInfo.wrist`` existed, that its joint 0
is an estimate."""


def wrist_is_measured(info: SequenceInfo) -> bool:
    """Whether a recording's ground-truth joint 0 is a measured wrist (schemas/TOPICS.md).

    ``info.wrist`` says so where the producer wrote it. A recording without the key has a measured wrist unless
    its ``extra`` carries the ``joint0`` note, which only ``recorder import stb`` wrote, for its estimated wrist.
    Where the wrist is not measured, evaluation scores joints 1-20 only and aligns the hands at their MCPs
    (``tracking.metrics.root_aligned_errors``).
    """
    if info.wrist is not None:
        return info.wrist == WRIST_MEASURED
    return LEGACY_WRIST_NOTE not in info.extra


MAX_CAMERAS = 64
"""Most cameras a recording may hold (the rigs of the field have up to 9)."""


@dataclass
class View:
    """What one more camera of the rig (camera 1, 2, ...) saw: its own calibration, pose and frames.

    Frame ``i`` of a view is the same instant as the recording's frame ``i`` (one trigger), stamped
    by the view's own clock: ``timestamps_ns[i]`` may differ from the recording's by the camera's
    trigger offset.

    Attributes:
        camera: intrinsics and the pose in the rig frame (camera 0's frame).
        keypoints: (T, 21, 3) float32 in this camera's pixels: u, v, confidence (0 = missing).
        timestamps_ns: (T,) int64, strictly increasing.
        images: T encoded images (the recording's ``image_format``) or None.
    """

    camera: RigCamera
    keypoints: np.ndarray
    timestamps_ns: np.ndarray
    images: list[bytes] | None = None


@dataclass(frozen=True)
class Observation:
    """One camera's observation of one frame: what a tracker fuses over views.

    ``camera`` holds the intrinsics and the pose in the rig frame (``camera.project`` maps rig-frame
    points to this view's pixels); ``keypoints`` (21, 3) are u, v and confidence in those pixels.
    """

    camera: RigCamera
    keypoints: np.ndarray
    timestamp_ns: int

    @property
    def confidences(self) -> np.ndarray:
        return self.keypoints[:, 2]


@dataclass
class Recording:
    """One hand sequence of T frames.

    Attributes:
        keypoints: (T, 21, 3) float32: pixel x, y and confidence in [0, 1]; confidence 0
            marks a missing keypoint whose x, y are ignored.
        timestamps_ns: (T,) int64, strictly increasing, nanoseconds since the sequence start
            (or since the epoch for live captures).
        camera: pinhole intrinsics the keypoints are in.
        shape: the subject's hand shape (bone lengths, palm geometry).
        poses: (T, 27) float64 ground-truth pose parameters, or None when unknown.
        joints: (T, 21, 3) float64 ground-truth 3D joints in metres, camera frame, or None.
        labels: T per-frame labels (``"free"`` or an action name), or None when unknown.
        phase: (T,) float64 action phase in [0, 1], NaN on free frames, or None.
        fit_residual: (T,) float64 mean joint distance in metres between ``joints`` and the
            model at ``poses`` (importers that fit the model), or None.
        images: T encoded images (JPEG/PNG bytes) or None; ``image_format`` names the encoding.
        info: sequence-level metadata.
        views: the rig's other cameras (camera 1, 2, ...); empty for a one-camera recording.
            ``camera``, ``keypoints``, ``timestamps_ns`` and ``images`` above are camera 0's, whose
            frame is the rig frame: code that knows one camera reads camera 0 as before.
    """

    keypoints: np.ndarray
    timestamps_ns: np.ndarray
    camera: Camera
    shape: HandShape
    poses: np.ndarray | None = None
    joints: np.ndarray | None = None
    labels: list[str] | None = None
    phase: np.ndarray | None = None
    fit_residual: np.ndarray | None = None
    images: list[bytes] | None = None
    image_format: str = "jpeg"
    info: SequenceInfo = field(default_factory=SequenceInfo)
    views: list[View] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def n_cameras(self) -> int:
        return 1 + len(self.views)

    @property
    def rig(self) -> Rig:
        """Every camera with its pose, camera 0 (``camera``) at the rig frame's origin."""
        return Rig((RigCamera(self.camera), *(view.camera for view in self.views)))

    def observations(self, frame: int) -> tuple[Observation, ...]:
        """Frame ``frame`` as every camera saw it, camera 0 first."""
        cameras = self.rig.cameras
        first = Observation(cameras[0], self.keypoints[frame], int(self.timestamps_ns[frame]))
        return (first, *(Observation(c, v.keypoints[frame], int(v.timestamps_ns[frame]))
                         for c, v in zip(cameras[1:], self.views)))

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field whose shape, dtype or values are wrong."""
        T = self.n_frames
        _check(self.keypoints, "keypoints", (T, 21, 3))
        _check(self.timestamps_ns, "timestamps_ns", (T,))
        if T > 1 and np.any(np.diff(self.timestamps_ns) <= 0):
            raise ValueError("timestamps_ns must be strictly increasing")
        conf = self.keypoints[..., 2]
        if not np.all(np.isfinite(conf)) or np.any((conf < 0) | (conf > 1)):
            raise ValueError("keypoint confidences must be finite and in [0, 1]")
        visible = conf > 0
        if not np.all(np.isfinite(self.keypoints[..., :2][visible])):
            raise ValueError("keypoints with confidence > 0 must have finite x, y")
        if self.poses is not None:
            _check(self.poses, "poses", (T, 27), finite=True)
        if self.joints is not None:
            _check(self.joints, "joints", (T, 21, 3), finite=True)
        if self.phase is not None:
            _check(self.phase, "phase", (T,))
        if self.fit_residual is not None:
            _check(self.fit_residual, "fit_residual", (T,))
        if self.labels is not None and len(self.labels) != T:
            raise ValueError(f"labels has {len(self.labels)} entries, expected {T}")
        if self.images is not None and len(self.images) != T:
            raise ValueError(f"images has {len(self.images)} entries, expected {T}")
        for ex in self.info.executions:
            if not 0 <= ex.start <= ex.middle <= ex.end < T:
                raise ValueError(f"execution {ex} is not ordered inside 0..{T - 1}")
        if self.n_cameras > MAX_CAMERAS:
            raise ValueError(f"{self.n_cameras} cameras, at most {MAX_CAMERAS}")
        for c, view in enumerate(self.views, start=1):
            _check_view(view, c, T)


def _check_view(view: View, c: int, T: int) -> None:
    if not isinstance(view.camera, RigCamera):
        raise ValueError(f"view {c}: camera must be a RigCamera, got {type(view.camera).__name__}")
    _check(view.keypoints, f"view {c} keypoints", (T, 21, 3))
    _check(view.timestamps_ns, f"view {c} timestamps_ns", (T,))
    if T > 1 and np.any(np.diff(view.timestamps_ns) <= 0):
        raise ValueError(f"view {c} timestamps_ns must be strictly increasing")
    conf = view.keypoints[..., 2]
    if not np.all(np.isfinite(conf)) or np.any((conf < 0) | (conf > 1)):
        raise ValueError(f"view {c} keypoint confidences must be finite and in [0, 1]")
    if not np.all(np.isfinite(view.keypoints[..., :2][conf > 0])):
        raise ValueError(f"view {c} keypoints with confidence > 0 must have finite x, y")
    if view.images is not None and len(view.images) != T:
        raise ValueError(f"view {c} images has {len(view.images)} entries, expected {T}")


def _check(array: np.ndarray, name: str, shape: tuple[int, ...], finite: bool = False) -> None:
    if not isinstance(array, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(array).__name__}")
    if array.shape != shape:
        raise ValueError(f"{name} has shape {array.shape}, expected {shape}")
    if finite and not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or infinite values")
