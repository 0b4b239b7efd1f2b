"""The protobuf message class of every schema name in the topic contract."""

from __future__ import annotations

from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

import handreplay.schemas as S
from handreplay.schemas.v1 import handreplay_pb2 as pb

MESSAGE_TYPES: dict[str, Any] = {
    S.SCHEMA_CAMERA_CALIBRATION: CameraCalibration,
    S.SCHEMA_COMPRESSED_IMAGE: CompressedImage,
    S.SCHEMA_IMAGE_ANNOTATIONS: ImageAnnotations,
    S.SCHEMA_POINT_CLOUD: PointCloud,
    S.SCHEMA_KEYPOINTS: pb.Keypoints2D,
    S.SCHEMA_HAND_POSE: pb.HandPose,
    S.SCHEMA_FRAME_LABEL: pb.FrameLabel,
    S.SCHEMA_HAND_SHAPE: pb.HandShape,
    S.SCHEMA_ARRAY: pb.Array,
    S.SCHEMA_TRACKER_ESTIMATE: pb.TrackerEstimate,
    S.SCHEMA_PARTICLE_CLOUD: pb.ParticleCloud,
    S.SCHEMA_MODEL_FITS: pb.ModelFits,
    S.SCHEMA_SWITCH_DECISION: pb.SwitchDecision,
    S.SCHEMA_RUN_SCALARS: pb.RunScalars,
    S.SCHEMA_SCENE_UPDATE: SceneUpdate,
    S.SCHEMA_FRAME_TRANSFORM: FrameTransform,
    S.SCHEMA_RUN_SHAPE: pb.RunShape,
    S.SCHEMA_TRACK_RECOVERY: pb.TrackRecovery,
}
"""Schema name (protobuf full name) -> generated message class."""

POINT_FIELD_TYPES: dict[np.dtype, int] = {
    np.dtype("<f4"): PackedElementField.FLOAT32,
    np.dtype("<f8"): PackedElementField.FLOAT64,
}
"""dtype of ``/gt/joints`` points -> ``foxglove.PackedElementField`` type of their x, y, z fields."""
