"""Pieces the importers share: camera options, option checks and timestamps, simulated 2D detections, fitting.

Simulated detections (``simulate_keypoints``), used where an importer has 3D joints but no
detector output: each joint is projected with the camera, then

- pixel noise: ``(u, v) += n`` with ``n ~ N(0, noise_px^2 I)`` drawn per keypoint from the
  generator passed in (importers seed one per sequence from ``(seed, sequence id)``, so a
  sequence's noise does not depend on which other sequences are imported, or in what order);
- confidence: ``c = exp(-|n|^2 / (8 noise_px^2))``, a detector that is less sure where it is
  further off (1 at zero error, 0.61 at 2 sigma, 0.14 at 4 sigma); ``c = 1`` when
  ``noise_px`` is 0;
- ``c = 0`` for a joint behind the camera (z <= 0) or whose noisy position lies outside the
  image ``0 <= u < width, 0 <= v < height``; its x, y are kept (finite) but ignored.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handreplay.common import json_limits
from handreplay.common.errors import InputError
from handreplay.common.inputs import open_input
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape

#: Bounds of ``--fps``: below MIN_FPS a long sequence's nanosecond timestamps leave int64,
#: above MAX_FPS no camera we import from runs.
MIN_FPS = 1e-3
MAX_FPS = 1e4
#: Bound of ``--noise-px``: beyond it the simulated keypoints say nothing about the hand.
MAX_NOISE_PX = 100.0
#: Largest image width or height (pixels) of a camera.
MAX_IMAGE_SIZE = 100_000
#: ``info.generator["confidence_model"]`` of the importers that simulate keypoints.
CONFIDENCE_MODEL = "exp(-|noise|^2/(8 noise_px^2)); 0 behind the camera or outside the image"
_INT64_MAX = np.iinfo(np.int64).max
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")


def check_fps(fps: float, what: str = "--fps") -> float:
    """``fps`` as a float, or InputError unless it is finite and within MIN_FPS..MAX_FPS."""
    fps = float(fps)
    if not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise InputError(f"{what} must be a finite frame rate in {MIN_FPS:g}..{MAX_FPS:g}, got {fps:g}")
    return fps


def frame_timestamps(frames: int | np.ndarray, fps: float) -> np.ndarray:
    """Timestamps (ns, int64) of frame indices ``frames`` (or of ``0..frames-1``) at ``fps``.

    ``t_i = round(frames_i * 1e9 / fps)``; InputError for a bad ``fps`` or timestamps beyond int64.
    """
    fps = check_fps(fps)
    index = np.arange(int(frames)) if np.ndim(frames) == 0 else np.asarray(frames)
    ns = np.round(index.astype(np.float64) * (1e9 / fps))
    if ns.size and not np.max(np.abs(ns)) < _INT64_MAX:
        raise InputError(f"--fps {fps:g}: the timestamps of {index.size} frames exceed the int64 nanosecond range")
    return ns.astype(np.int64)


def check_noise(noise_px: float) -> float:
    """``--noise-px`` as a float, or InputError unless finite and within 0..MAX_NOISE_PX."""
    noise_px = float(noise_px)
    if not (math.isfinite(noise_px) and 0.0 <= noise_px <= MAX_NOISE_PX):
        raise InputError(f"--noise-px must be a finite number of pixels in 0..{MAX_NOISE_PX:g}, got {noise_px:g}")
    return noise_px


def check_seed(seed: int) -> int:
    """``--seed``, or InputError unless it is a non-negative integer (numpy's SeedSequence needs that)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"--seed must be a non-negative integer, got {seed}")
    return int(seed)


def find_npz(path: str | Path) -> Path:
    """The archive: ``path`` itself, or the one .npz inside the folder ``path``."""
    path = Path(path)
    if not path.exists():
        raise InputError("no such file or folder", path)
    if path.is_dir():
        npzs = sorted(path.glob("*.npz"))
        if len(npzs) != 1:
            raise InputError(f"expected exactly one .npz in the folder, found {len(npzs)}", path)
        return npzs[0]
    return path


def check_npz(path: Path) -> None:
    """InputError unless ``path`` starts like a zip archive (an .npz); before ``np.load``, whose
    message for other files ("pickled (object) data") misleads."""
    try:
        with open_input(path, ".npz file") as f:
            magic = f.read(4)
    except OSError as error:
        raise InputError(f"cannot read: {error.strerror or error}", path) from None
    if magic not in _ZIP_MAGIC:
        raise InputError("not an .npz file (no zip archive)", path)


def camera_from_args(args: argparse.Namespace, base: Camera | None = None) -> Camera:
    """The camera of ``options.add_camera_arguments``: ``base`` (or the calibration file, or the default)
    with single values overridden by the flags given."""
    camera = base or Camera()
    path = getattr(args, "calibration", None)
    if path is not None:
        camera = load_calibration(path)
    values = {name: getattr(args, name, None) for name in ("fx", "fy", "cx", "cy", "width", "height")}
    merged = {name: getattr(camera, name) if v is None else v for name, v in values.items()}
    return checked_camera(merged, "camera options")


def checked_camera(values: Mapping[str, object], where: str | Path) -> Camera:
    """A Camera from a mapping, or InputError naming ``where`` and the bad value."""
    out: dict[str, float | int] = {}
    for name in ("fx", "fy", "cx", "cy"):
        value = values.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(_as_float(value)):
            raise InputError(f"{name} must be a finite number, got {_short(value)}", where)
        out[name] = float(value)
    for name in ("width", "height"):
        value = values.get(name)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= MAX_IMAGE_SIZE:
            raise InputError(f"{name} must be a positive integer up to {MAX_IMAGE_SIZE}, got {_short(value)}", where)
        out[name] = value
    if out["fx"] <= 0 or out["fy"] <= 0:
        raise InputError(f"focal lengths must be positive, got fx={out['fx']}, fy={out['fy']}", where)
    return Camera(out["fx"], out["fy"], out["cx"], out["cy"], int(out["width"]), int(out["height"]))


def _as_float(value: float) -> float:
    """``float(value)``, or inf for an integer beyond the float range (JSON allows any length)."""
    try:
        return float(value)
    except OverflowError:
        return math.inf


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:20]}...({len(text)} characters)"


def load_calibration(path: Path) -> Camera:
    """Read the ``--calibration`` JSON: an object with fx, fy, cx, cy (numbers), width, height (integers)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("calibration file not found", path)
    data = json_limits.load_file(path, "calibration")
    if not isinstance(data, dict):
        raise InputError("calibration must be a JSON object with fx, fy, cx, cy, width, height", path)
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
    if missing:
        raise InputError(f"calibration lacks {', '.join(missing)}", path)
    return checked_camera(data, path)


def simulate_keypoints(joints: np.ndarray, camera: Camera, noise_px: float, rng: np.random.Generator) -> np.ndarray:
    """Keypoints (T, 21, 3) float32 from joints (T, 21, 3) by the model of the module docstring."""
    joints = np.asarray(joints, dtype=float)
    z = joints[..., 2]
    # Points behind the camera are projected as if at z = 1 m: finite x, y for a confidence-0 keypoint.
    safe = np.where((z > 0)[..., None], joints, np.concatenate([joints[..., :2], np.ones_like(z)[..., None]], axis=-1))
    uv = camera.project(safe)
    if noise_px > 0:
        noise = rng.normal(0.0, noise_px, size=uv.shape)
        uv = uv + noise
        conf = np.exp(-np.sum(noise**2, axis=-1) / (8.0 * noise_px**2))
    else:
        conf = np.ones(uv.shape[:-1])
    inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < camera.width) & (uv[..., 1] >= 0) & (uv[..., 1] < camera.height)
    conf = np.where(inside, conf, 0.0)
    return np.concatenate([uv, conf[..., None]], axis=-1).astype(np.float32)


def sequence_rng(seed: int, key: int) -> np.random.Generator:
    """The generator of one sequence: independent of the other sequences imported."""
    return np.random.default_rng([int(seed), int(key)])


def mirror_x(joints: np.ndarray) -> np.ndarray:
    """Mirror points about the camera's y-z plane (x -> -x): a left hand becomes a right hand."""
    out = np.array(joints, dtype=float, copy=True)
    out[..., 0] *= -1.0
    return out


def handedness(joints: np.ndarray) -> np.ndarray:
    """+1 where joints (..., 21, 3) look like a right hand of the model's convention, -1 for a left.

    In the model's palm frame (``tracking.hand_model.palm_frame``) a right hand's fingertips
    curl towards -z; the sign of the mean fingertip z (relative to the palm centre) tells the
    chirality. Reliable when the fingers are at least slightly flexed, as in a grasp.
    """
    joints = np.asarray(joints, dtype=float)
    wrist = joints[..., 0, :]
    mcp_c = joints[..., [5, 9, 13, 17], :].mean(axis=-2)
    y = wrist - mcp_c
    x = joints[..., 5, :] - joints[..., 17, :]
    z = np.cross(x, y)
    tips = joints[..., [4, 8, 12, 16, 20], :].mean(axis=-2) - 0.5 * (wrist + mcp_c)
    return np.where(np.sum(tips * z, axis=-1) < 0, 1, -1)


@dataclass
class FitResult:
    shape: HandShape
    poses: np.ndarray
    residual: np.ndarray


def fit_sequence(joints: np.ndarray) -> FitResult:
    """Calibrate the hand shape on one sequence's joints (right hand) and fit every frame."""
    from handreplay.tracking.ik import calibrate_shape, fit_poses

    shape = calibrate_shape(joints)
    poses, residual = fit_poses(joints, shape)
    return FitResult(shape, np.asarray(poses, dtype=np.float64), np.asarray(residual, dtype=np.float64))


@dataclass
class Summary:
    """Per-subject counts and fit residuals of an import."""

    residuals: dict[str, list[np.ndarray]] = field(default_factory=dict)
    sequences: dict[str, int] = field(default_factory=dict)
    frames: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    outputs: list[Path] = field(default_factory=list)

    def add(self, subject: str, frames: int, dropped: int, residual: np.ndarray | None, output: Path) -> None:
        self.sequences[subject] = self.sequences.get(subject, 0) + 1
        self.frames[subject] = self.frames.get(subject, 0) + frames
        self.dropped[subject] = self.dropped.get(subject, 0) + dropped
        if residual is not None:
            self.residuals.setdefault(subject, []).append(np.asarray(residual, dtype=float))
        self.outputs.append(output)

    def rows(self) -> list[dict[str, object]]:
        """One dict per subject plus ``"all"``: sequences, frames, dropped, residual mean/p95 (mm)."""
        out = []
        subjects = sorted(self.sequences)
        for subject in subjects + ["all"]:
            keys = subjects if subject == "all" else [subject]
            res = [r for k in keys for r in self.residuals.get(k, [])]
            flat = np.concatenate(res) if res else np.zeros(0)
            out.append({
                "subject": subject,
                "sequences": sum(self.sequences[k] for k in keys),
                "frames": sum(self.frames[k] for k in keys),
                "dropped_frames": sum(self.dropped[k] for k in keys),
                "residual_mean_mm": float(flat.mean() * 1000) if flat.size else float("nan"),
                "residual_p95_mm": float(np.percentile(flat, 95) * 1000) if flat.size else float("nan"),
            })
        return out

    def format(self) -> str:
        lines = [f"{'subject':<14}{'seqs':>6}{'frames':>8}{'dropped':>9}{'res mean mm':>13}{'res p95 mm':>12}"]
        for row in self.rows():
            lines.append(
                f"{row['subject']:<14}{row['sequences']:>6}{row['frames']:>8}{row['dropped_frames']:>9}"
                f"{row['residual_mean_mm']:>13.2f}{row['residual_p95_mm']:>12.2f}"
            )
        return "\n".join(lines)


def parse_list(values: Sequence[str] | None) -> list[str]:
    """Repeatable, comma-separated option values -> flat list (empty entries dropped)."""
    out: list[str] = []
    for value in values or []:
        out.extend(v.strip() for v in value.split(",") if v.strip())
    return out
