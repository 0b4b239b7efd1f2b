"""Import OpenPose per-frame JSON (``--write_json`` output) as a recording without ground truth.

Input: a folder of ``*.json`` files, one a frame, in natural name order (OpenPose's
``name_000000000012_keypoints.json``). Each holds an object with ``people``: a list of
people, each with ``hand_right_keypoints_2d`` / ``hand_left_keypoints_2d``: 63 numbers,
21 triples ``x, y, c`` (pixels, confidence in [0, 1]) in our keypoint order.

- ``--hand right|left`` picks the array. A person whose array is absent or empty has no
  hand; among the rest the person with the **largest total confidence** of that hand is
  taken (ties: the first listed), so a bystander's weakly detected hand does not win.
- A frame with no person (or no hand of that side) gets all confidences 0. A keypoint with
  confidence 0 keeps x, y = 0 (ignored).
- ``--mirror`` flips the keypoints ``u -> 2 cx - u`` (the image of mirroring ``x -> -x`` in
  3D), so that a left hand can be tracked with the right-hand model; ``info.extra`` records it.
- Camera: ``--calibration`` JSON (``{"fx", "fy", "cx", "cy", "width", "height"}``) or the
  defaults/flags of ``recorder.importers.options.add_camera_arguments``.
- Timestamps: frame ``i`` at ``i / fps`` seconds (``--fps``, default 30).
- No ground truth: poses, joints, labels and phase are None; the shape is the default hand.

Malformed input (not JSON, no ``people`` list, an array of another length, non-numbers,
NaN, values beyond 1e7 px, confidences outside [0, 1], an empty folder) raises ``InputError`` naming the file.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handreplay.common import json_limits
from handreplay.common.errors import InputError
from handreplay.formats.recording import HAND_SHAPE_DEFAULT, Recording, SequenceInfo
from handreplay.recorder.importers import shared
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import default_shape

#: Largest |x| or |y| accepted (pixels): far beyond any image, well within float32.
MAX_PIXEL = 1e7
HAND_KEYS = {"right": "hand_right_keypoints_2d", "left": "hand_left_keypoints_2d"}


@dataclass(frozen=True)
class OpenPoseImportOptions:
    hand: str = "right"
    camera: Camera = field(default_factory=Camera)
    fps: float = 30.0
    mirror: bool = False
    subject: str = "unknown"
    source: str = "openpose"


def natural_key(path: Path) -> list[object]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def list_frames(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.exists():
        raise InputError("no such folder", folder)
    if not folder.is_dir():
        raise InputError("expected a folder of OpenPose .json files", folder)
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() == ".json" and p.is_file()), key=natural_key)
    if not files:
        raise InputError("folder has no .json files", folder)
    return files


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number (NaN or infinite value)")


def parse_frame(path: Path, hand: str) -> tuple[np.ndarray, int, int]:
    """Keypoints (21, 3) of one JSON file, the index of the chosen person (-1: none), the number of people."""
    key = HAND_KEYS[hand]
    # Within the caps on depth and size every reader of JSON has; integers as floats: a 400-digit
    # one becomes inf (rejected below) instead of an int that overflows math.isfinite and float32.
    data = json_limits.load_file(path, "OpenPose frame", parse_constant=_reject_constant, parse_int=float)
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise InputError("expected an OpenPose object with a 'people' list", path)
    best, best_total, keypoints = -1, -1.0, np.zeros((21, 3), dtype=np.float32)
    for i, person in enumerate(data["people"]):
        if not isinstance(person, dict):
            raise InputError(f"people[{i}] is not an object", path)
        values = person.get(key)
        if values is None or values == []:
            continue
        if not isinstance(values, list) or len(values) != 63:
            n = len(values) if isinstance(values, list) else type(values).__name__
            raise InputError(f"people[{i}].{key} must hold 63 numbers (21 x, y, c), got {n}", path)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise InputError(f"people[{i}].{key} holds non-numbers", path)
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"people[{i}].{key} holds NaN, infinite or too large values", path)
        if not all(abs(v) <= MAX_PIXEL for v in values):
            raise InputError(f"people[{i}].{key} holds values beyond +-{MAX_PIXEL:g} px", path)
        triples = np.asarray(values, dtype=np.float64).reshape(21, 3)
        conf = triples[:, 2]
        if np.any((conf < 0) | (conf > 1)):
            raise InputError(f"people[{i}].{key} has confidences outside [0, 1]", path)
        total = float(conf.sum())
        if total > best_total:
            best, best_total = i, total
            keypoints = triples.astype(np.float32)
    if best_total <= 0:
        best, keypoints = -1, np.zeros((21, 3), dtype=np.float32)
    keypoints[keypoints[:, 2] == 0, :2] = 0.0
    return keypoints, best, len(data["people"])


def openpose_recording(folder: str | Path, options: OpenPoseImportOptions) -> Recording:
    """The recording of an OpenPose JSON folder (module docstring)."""
    if options.hand not in HAND_KEYS:
        raise InputError(f"--hand must be right or left, got {options.hand!r}")
    shared.check_fps(options.fps)
    files = list_frames(folder)
    parsed = [parse_frame(path, options.hand) for path in files]
    keypoints = np.stack([k for k, _, _ in parsed])
    if options.mirror:
        seen = keypoints[..., 2] > 0
        keypoints[..., 0] = np.where(seen, 2.0 * options.camera.cx - keypoints[..., 0], 0.0)
    chosen = [p for _, p, _ in parsed]
    info = SequenceInfo(
        subject=options.subject,
        source=options.source,
        fps=float(options.fps),
        hand_shape=HAND_SHAPE_DEFAULT,
        generator={
            "importer": "recorder import openpose",
            "folder": Path(folder).name,
            "hand": options.hand,
            "mirror": options.mirror,
            "person_choice": "largest total confidence of the hand",
            "camera": options.camera.to_dict(),
        },
        extra={
            "side": options.hand,
            "mirrored": "true" if options.mirror else "false",
            "frames_with_hand": str(sum(c >= 0 for c in chosen)),
            "first_file": files[0].name,
            "last_file": files[-1].name,
        },
    )
    return Recording(
        keypoints=keypoints,
        timestamps_ns=shared.frame_timestamps(len(files), options.fps),
        camera=options.camera,
        shape=default_shape(),
        info=info,
    )
