"""Message schemas and the topic contract of handreplay recordings (see ``schemas/TOPICS.md``).

``schemas.v1.handreplay_pb2`` holds the generated ``handreplay.v1`` messages; Foxglove's
well-known messages come from ``foxglove_schemas_protobuf``. This package imports nothing
else of ours, so every other package may use it.
"""

from __future__ import annotations

from dataclasses import dataclass

SCHEMA_VERSION = 1
"""Version of the recording layout; stored in the ``handreplay.recording`` metadata record."""

PROFILE = ""
"""MCAP header profile (none of the registered ones applies)."""

CAMERA_FRAME_ID = "camera"
"""``frame_id`` of every Foxglove message: the OpenCV camera frame (x right, y down, z forward)."""

# Topics of a recording.
TOPIC_CALIBRATION = "/camera/calibration"
TOPIC_IMAGE = "/camera/image"
TOPIC_KEYPOINTS = "/hand/keypoints"
TOPIC_ANNOTATIONS = "/hand/keypoints/annotations"
TOPIC_SHAPE = "/hand/shape"
TOPIC_POSE = "/gt/pose"
TOPIC_JOINTS = "/gt/joints"
TOPIC_LABEL = "/gt/label"
TOPIC_TF = "/tf"

# Schema names (protobuf full names) as registered in MCAP Schema records.
SCHEMA_CAMERA_CALIBRATION = "foxglove.CameraCalibration"
SCHEMA_COMPRESSED_IMAGE = "foxglove.CompressedImage"
SCHEMA_IMAGE_ANNOTATIONS = "foxglove.ImageAnnotations"
SCHEMA_POINT_CLOUD = "foxglove.PointCloud"
SCHEMA_KEYPOINTS = "handreplay.v1.Keypoints2D"
SCHEMA_HAND_POSE = "handreplay.v1.HandPose"
SCHEMA_FRAME_LABEL = "handreplay.v1.FrameLabel"
SCHEMA_HAND_SHAPE = "handreplay.v1.HandShape"
SCHEMA_FRAME_TRANSFORM = "foxglove.FrameTransform"
SCHEMA_ARRAY = "handreplay.v1.Array"

MESSAGE_ENCODING = "protobuf"
SCHEMA_ENCODING = "protobuf"

# Metadata records (name -> string keys), written in this order.
METADATA_RECORDING = "handreplay.recording"
"""Keys: ``schema_version``, ``n_frames``, ``image_format``."""
METADATA_SEQUENCE = "handreplay.sequence"
"""Keys: ``subject``, ``source``, ``fps``, ``actions`` (JSON list), ``executions`` (JSON list)."""
METADATA_GENERATOR = "handreplay.generator"
"""Key ``json``: the producer's settings as canonical JSON (sorted keys)."""
METADATA_EXTRA = "handreplay.extra"
"""Free-form string keys and values of the producer."""


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the contract: its schema, whether it repeats per frame, whether it must exist."""

    topic: str
    schema: str
    per_frame: bool
    required: bool


RECORDING_TOPICS: dict[str, TopicSpec] = {
    spec.topic: spec
    for spec in (
        TopicSpec(TOPIC_CALIBRATION, SCHEMA_CAMERA_CALIBRATION, per_frame=False, required=True),
        TopicSpec(TOPIC_SHAPE, SCHEMA_HAND_SHAPE, per_frame=False, required=True),
        TopicSpec(TOPIC_KEYPOINTS, SCHEMA_KEYPOINTS, per_frame=True, required=True),
        TopicSpec(TOPIC_ANNOTATIONS, SCHEMA_IMAGE_ANNOTATIONS, per_frame=True, required=False),
        TopicSpec(TOPIC_IMAGE, SCHEMA_COMPRESSED_IMAGE, per_frame=True, required=False),
        TopicSpec(TOPIC_POSE, SCHEMA_HAND_POSE, per_frame=True, required=False),
        TopicSpec(TOPIC_JOINTS, SCHEMA_POINT_CLOUD, per_frame=True, required=False),
        TopicSpec(TOPIC_LABEL, SCHEMA_FRAME_LABEL, per_frame=True, required=False),
        TopicSpec(TOPIC_TF, SCHEMA_FRAME_TRANSFORM, per_frame=False, required=False),
    )
}
"""The topics of a recording, in the order the writer registers them: camera 0's and the ground truth,
then the rig (``/tf``: one ``FrameTransform`` per camera beyond camera 0). Each further camera ``c``
has the topics of ``view_topics(c)``, registered after these."""

METADATA_CAMERAS_KEY = "cameras"
"""Key of ``handreplay.recording``: the number of cameras (absent: 1, as in every file written before)."""


def camera_frame_id(c: int) -> str:
    """``frame_id`` of camera ``c``'s messages: ``camera`` for camera 0 (the rig frame), else ``camera<c>``."""
    return CAMERA_FRAME_ID if c == 0 else f"{CAMERA_FRAME_ID}{c}"


VIEW_TOPIC_TEMPLATES: dict[str, TopicSpec] = {
    role: TopicSpec(f"/camera{{c}}/{suffix}", schema, per_frame=per_frame, required=required)
    for role, suffix, schema, per_frame, required in (
        ("calibration", "calibration", SCHEMA_CAMERA_CALIBRATION, False, True),
        ("keypoints", "keypoints", SCHEMA_KEYPOINTS, True, True),
        ("annotations", "keypoints/annotations", SCHEMA_IMAGE_ANNOTATIONS, True, False),
        ("image", "image", SCHEMA_COMPRESSED_IMAGE, True, False),
    )
}
"""Camera ``c``'s topics (c >= 1) by role, ``{c}`` standing for the camera's number; camera 0 keeps the
topics of ``RECORDING_TOPICS`` (``/camera/calibration``, ``/hand/keypoints``, ...), so a reader that
knows one camera reads camera 0 of any recording."""


def view_topics(c: int) -> dict[str, TopicSpec]:
    """Camera ``c``'s topics (c >= 1) by role: ``calibration``, ``keypoints``, ``annotations``, ``image``."""
    if c < 1:
        raise ValueError(f"camera {c} has the recording's own topics; view topics start at camera 1")
    return {role: TopicSpec(spec.topic.format(c=c), spec.schema, spec.per_frame, spec.required)
            for role, spec in VIEW_TOPIC_TEMPLATES.items()}

# Topics of a tracker run (contract: schemas/RUNS.md).
TOPIC_RUN_ESTIMATE = "/run/estimate"
TOPIC_RUN_PARTICLES = "/run/particles"
TOPIC_RUN_FITS = "/run/fits"
TOPIC_RUN_DECISION = "/run/decision"
TOPIC_RUN_SCALARS = "/run/scalars"
TOPIC_RUN_SCENE = "/run/scene"
TOPIC_RUN_ANNOTATIONS = "/run/keypoints/annotations"


def run_view_annotations_topic(c: int) -> str:
    """A run's image annotations for camera ``c`` >= 1 of the rig it fused (camera 0's: ``TOPIC_RUN_ANNOTATIONS``)."""
    if c < 1:
        raise ValueError(f"camera {c}'s run annotations are {TOPIC_RUN_ANNOTATIONS}; view topics start at camera 1")
    return f"/run/camera{c}/keypoints/annotations"


TOPIC_RUN_SHAPE = "/run/shape"
TOPIC_RUN_RECOVERY = "/run/recovery"
TOPIC_RUN_SMOOTHED = "/run/smoothed"
SCHEMA_TRACKER_ESTIMATE = "handreplay.v1.TrackerEstimate"
SCHEMA_PARTICLE_CLOUD = "handreplay.v1.ParticleCloud"
SCHEMA_MODEL_FITS = "handreplay.v1.ModelFits"
SCHEMA_SWITCH_DECISION = "handreplay.v1.SwitchDecision"
SCHEMA_RUN_SCALARS = "handreplay.v1.RunScalars"
SCHEMA_SCENE_UPDATE = "foxglove.SceneUpdate"
WORLD_FRAME_ID = "world"
"""Parent frame of the run files' ``/tf``: x forward, y left, z up (Foxglove's 3D panel), camera at the origin."""
SCHEMA_RUN_SHAPE = "handreplay.v1.RunShape"
SCHEMA_TRACK_RECOVERY = "handreplay.v1.TrackRecovery"
RUN_FORMAT = "handreplay.run"
RUN_FORMAT_VERSION = 1
METADATA_RUN = "handreplay.run"
"""Key ``lineage``: canonical JSON of what produced the run (schemas/RUNS.md)."""
METADATA_RUN_SUMMARY = "handreplay.run.summary"
"""Key ``json``: the run's summary (frames, speed, time in each model, errors), written last."""

RUN_TOPICS: dict[str, TopicSpec] = {
    spec.topic: spec
    for spec in (
        TopicSpec(TOPIC_CALIBRATION, SCHEMA_CAMERA_CALIBRATION, per_frame=False, required=True),
        TopicSpec(TOPIC_RUN_ESTIMATE, SCHEMA_TRACKER_ESTIMATE, per_frame=True, required=True),
        TopicSpec(TOPIC_RUN_DECISION, SCHEMA_SWITCH_DECISION, per_frame=True, required=True),
        TopicSpec(TOPIC_RUN_PARTICLES, SCHEMA_PARTICLE_CLOUD, per_frame=True, required=False),
        TopicSpec(TOPIC_RUN_FITS, SCHEMA_MODEL_FITS, per_frame=True, required=False),
        TopicSpec(TOPIC_RUN_SCALARS, SCHEMA_RUN_SCALARS, per_frame=True, required=False),
        TopicSpec(TOPIC_TF, SCHEMA_FRAME_TRANSFORM, per_frame=False, required=False),
        TopicSpec(TOPIC_RUN_SCENE, SCHEMA_SCENE_UPDATE, per_frame=True, required=False),
        TopicSpec(TOPIC_RUN_ANNOTATIONS, SCHEMA_IMAGE_ANNOTATIONS, per_frame=True, required=False),
        TopicSpec(TOPIC_RUN_SHAPE, SCHEMA_RUN_SHAPE, per_frame=False, required=False),
        TopicSpec(TOPIC_RUN_RECOVERY, SCHEMA_TRACK_RECOVERY, per_frame=False, required=False),
        TopicSpec(TOPIC_RUN_SMOOTHED, SCHEMA_TRACKER_ESTIMATE, per_frame=False, required=False),
    )
}
"""The topics of a run, in the order the run writer registers them (the last four: views for
plotting tools and Foxglove, which the readers of runs do not need)."""

KEYPOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)  # fmt: skip
"""The 21 keypoints in OpenPose / MediaPipe order."""

SKELETON_EDGES: tuple[tuple[int, int], ...] = tuple(
    edge
    for base in (1, 5, 9, 13, 17)
    for edge in ((0, base), (base, base + 1), (base + 1, base + 2), (base + 2, base + 3))
)
"""The 20 bones as (parent, child) keypoint indices: wrist to each finger base, then along the finger."""
