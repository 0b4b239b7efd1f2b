"""Learning a confidence calibration from recordings with ground truth (what ``replay calibrate`` calls).

The pairs (confidence, pixel error) come from each recording's camera-0 keypoints, corrupted by a detector
error model when one is given, drawn from the seed exactly as ``replay run --corrupt SPEC --seed S`` draws
it (``replay.runner.corrupted_keypoints``), against its ground-truth joints projected through its camera:
the keypoints a run would see, and how far each lies from where the joint is. Every visible keypoint
(confidence > 0) with a finite joint in front of the camera is a pair; a joint the ground truth does not
measure (STB's joint 0, a palm centre: ``formats.recording.wrist_is_measured``) is left out. The numerics
are ``tracking.confidence_calibration``; the file ``formats.calibration_file``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handreplay.common.errors import InputError
from handreplay.common.provenance import code_version as code_version_of
from handreplay.formats.calibration_file import CalibrationFile
from handreplay.formats.recording import wrist_is_measured
from handreplay.replay.runner import corrupted_keypoints
from handreplay.tracking.confidence_calibration import DEFAULT_COVERAGE, ConfidenceCalibration
from handreplay.tracking.corruption import CorruptionSpec


@dataclass(frozen=True)
class Pairs:
    """One recording's pairs: confidences (n,) and pixel errors (n,), with what identifies the recording."""

    name: str
    sha256: str
    subject: str
    source: str
    confidence: np.ndarray
    error_px: np.ndarray


def recording_pairs(path: Path, corruption: CorruptionSpec, seed: int) -> Pairs:
    """The (confidence, error) pairs of one recording (module docstring); ``InputError`` naming the file where it
    has no ground-truth joints."""
    from handreplay.replay.pipeline import open_checked

    reader, digest = open_checked(path)
    with reader:
        if not reader.has_joints:
            raise InputError("has no ground-truth joints (/hand/joints): a calibration needs labelled frames", path)
        frames = list(reader.frames())
        clean, corrupted = corrupted_keypoints(reader, corruption, seed)
        keypoints = corrupted if corrupted is not None else np.stack([f.keypoints for f in frames])
        joints = np.stack([np.full((21, 3), np.nan) if f.joints is None else np.asarray(f.joints, dtype=float)
                           for f in frames])
        projected = reader.camera.project(joints)
        info = reader.info
    del clean
    conf = np.asarray(keypoints[..., 2], dtype=float)
    error = np.linalg.norm(np.asarray(keypoints[..., :2], dtype=float) - projected, axis=-1)
    usable = (conf > 0) & np.isfinite(error) & (joints[..., 2] > 0)
    if not wrist_is_measured(info):
        usable[:, 0] = False
    return Pairs(path.name, digest, info.subject, info.source, conf[usable], error[usable])


def train_confidence_calibration(paths: Sequence[Path], corruption: CorruptionSpec, seed: int, *,
                                 coverage: float = DEFAULT_COVERAGE, threshold_px: float | None = None,
                                 code_version: dict[str, object] | None = None,
                                 progress: Callable[[int], None] | None = None) -> CalibrationFile:
    """A calibration fitted on every recording's pairs, each subject weighing the same, with its provenance."""
    pairs = []
    for path in paths:
        pairs.append(recording_pairs(path, corruption, seed))
        if progress is not None:
            progress(1)
    if not any(p.confidence.size for p in pairs):
        raise InputError("the recordings hold no visible keypoint with a ground-truth joint to calibrate on")
    conf = np.concatenate([p.confidence for p in pairs])
    error = np.concatenate([p.error_px for p in pairs])
    subjects = np.concatenate([np.full(p.confidence.size, p.subject, dtype=object) for p in pairs]).astype(str)
    try:
        calibration = ConfidenceCalibration(coverage, threshold_px).fit(conf, error, subjects)
    except ValueError as error_:
        raise InputError(f"cannot calibrate: {error_}") from None
    training = [{"name": p.name, "sha256": p.sha256, "subject": p.subject, "source": p.source,
                 "pairs": int(p.confidence.size)} for p in pairs]
    return CalibrationFile(calibration, training, None if corruption.empty else corruption.to_dict(), seed,
                           dict(code_version if code_version is not None else code_version_of()))


__all__ = ["Pairs", "recording_pairs", "train_confidence_calibration"]
