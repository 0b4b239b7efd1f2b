"""A run as a table, one row a frame, and its exports: CSV, Parquet, JSON and MediaPipe-style landmarks.

``run_table`` flattens a ``Run`` (``formats.run_file.read_run``) into named columns (the
list is in docs/EXPORT.md); ``write_export`` writes them in one of ``FORMATS`` through
``common.atomic``, so an export is complete or absent. Every writer is deterministic: the same
run gives the same bytes (floats are written as Python's shortest round-trip text, so a CSV's
values read back equal the run file's to the last bit).

The MediaPipe export follows MediaPipe's ``NormalizedLandmark``: ``x`` and ``y`` are the 2D
reprojection divided by the image width and height, ``z`` the depth relative to the wrist, on
the scale of ``x`` (``mediapipe_landmarks``). Code written against MediaPipe's hand landmarker
results reads it with its own field names.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.atomic import atomic_path, write_errors
from handreplay.common.errors import InputError
from handreplay.formats.run_file import Run
from handreplay.schemas import KEYPOINT_NAMES
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import POSE_NAMES

FORMATS = ("csv", "parquet", "json", "mediapipe")
"""What ``write_export`` writes (``replay export --format``)."""
SUFFIXES = {"csv": ".csv", "parquet": ".parquet", "json": ".json", "mediapipe": ".mediapipe.json"}
"""The default output name's ending, replacing the run file's ``.mcap``."""
TABLE_FORMAT = "handreplay.run-table"
"""The name the Parquet and JSON exports carry beside the run's lineage."""


def _point_columns(prefix: str, values: np.ndarray, axes: str) -> dict[str, np.ndarray]:
    """(T, 21, len(axes)) values as ``{prefix}{keypoint}_{axis}`` columns, keypoint by keypoint."""
    return {f"{prefix}{name}_{axis}": values[:, k, a]
            for k, name in enumerate(KEYPOINT_NAMES) for a, axis in enumerate(axes)}


def run_table(run: Run) -> dict[str, np.ndarray]:
    """The run's columns in their documented order (docs/EXPORT.md), each a (T,) array.

    Always: ``frame``, ``timestamp_ns``, ``model`` and ``phase`` (the estimate's), ``decision`` and
    ``reason``, ``posterior_{model}`` and ``log_evidence_{model}`` for each model of the run, ``latent_{i}``
    (NaN where the frame's model has fewer coordinates), ``pose_{name}`` (the 27 parameters),
    ``joint_{keypoint}_{x,y,z}`` (metres, camera frame), ``keypoint_{keypoint}_{u,v}`` (the joints'
    reprojection, pixels), ``hidden_{keypoint}`` and ``compute_seconds``. Where the run has them: the
    smoothed estimate (``smoothed_pose_...``, ``smoothed_joint_...``, ``smoothed_keypoint_...``), and each of
    ``error_mm``, ``wrist_aligned_error_mm``, ``pixel_error`` and ``ess`` that some frame has (NaN on the
    others: errors need ground truth, ESS a particle filter).
    """
    columns: dict[str, np.ndarray] = {
        "frame": run.frames, "timestamp_ns": run.timestamps_ns,
        "model": np.array(run.models, dtype=object), "phase": run.phases,
        "decision": np.array(run.decisions, dtype=object), "reason": np.array(run.reasons, dtype=object),
    }
    for m, name in enumerate(run.model_names):
        columns[f"posterior_{name}"] = run.posterior[:, m]
    for m, name in enumerate(run.model_names):
        columns[f"log_evidence_{name}"] = run.log_evidence[:, m]
    for i in range(run.latents.shape[1]):
        columns[f"latent_{i}"] = run.latents[:, i]

    def estimate(prefix: str, poses: np.ndarray, joints: np.ndarray, keypoints: np.ndarray) -> None:
        columns.update({f"{prefix}pose_{name}": poses[:, j] for j, name in enumerate(POSE_NAMES)})
        columns.update(_point_columns(f"{prefix}joint_", joints, "xyz"))
        columns.update(_point_columns(f"{prefix}keypoint_", keypoints, "uv"))

    estimate("", run.poses, run.joints, run.keypoints)
    columns.update({f"hidden_{name}": run.hidden[:, k] for k, name in enumerate(KEYPOINT_NAMES)})
    columns["compute_seconds"] = run.compute_seconds
    if run.smoothed is not None:
        estimate("smoothed_", run.smoothed.poses, run.smoothed.joints, run.smoothed.keypoints)
    if run.scalars is not None:
        for name in ("error_mm", "wrist_aligned_error_mm", "pixel_error", "ess"):
            values = getattr(run.scalars, name)
            if np.isfinite(values).any():
                columns[name] = values
    return columns


def to_pandas(run: Run) -> Any:
    """``run_table`` as a ``pandas.DataFrame`` (``Run.to_pandas``); pandas comes with the ``export`` extra."""
    try:
        import pandas as pd
    except ImportError:
        raise InputError("Run.to_pandas needs pandas: pip install 'handreplay[export]'") from None
    return pd.DataFrame(run_table(run))


def mediapipe_landmarks(joints: np.ndarray, keypoints: np.ndarray, camera: Camera) -> np.ndarray:
    """(T, 21, 3) landmarks as MediaPipe's ``NormalizedLandmark`` defines them.

    ``x``, ``y``: the keypoint's pixel position over the image width and height (0 to 1 inside the
    image). ``z``: the depth relative to the wrist, smaller nearer the camera, on the scale of ``x``:
    a depth step dZ at the wrist's depth Z0 counts as the lateral step that moves ``x`` as much,
    ``z = fx dZ / (Z0 width)`` (the weak-perspective reading of MediaPipe's "roughly the same scale
    as x"). ``joints`` (T, 21, 3) metres in the camera frame, ``keypoints`` (T, 21, 2) pixels.
    """
    joints = np.asarray(joints, dtype=float)
    keypoints = np.asarray(keypoints, dtype=float)
    depth = joints[..., 2]
    wrist = depth[:, :1]
    out = np.empty(joints.shape[:-1] + (3,))
    out[..., 0] = keypoints[..., 0] / camera.width
    out[..., 1] = keypoints[..., 1] / camera.height
    out[..., 2] = camera.fx * (depth - wrist) / (wrist * camera.width)
    return out


def _texts(column: np.ndarray) -> list[str]:
    """A column's CSV fields: floats as their shortest round-trip text (``repr``; NaN an empty field,
    infinities ``inf`` / ``-inf``), booleans as true / false, the rest as ``str``."""
    values = np.asarray(column).tolist()
    if column.dtype.kind == "f":
        return ["" if v != v else repr(v) for v in values]  # v != v: NaN
    if column.dtype.kind == "b":
        return ["true" if v else "false" for v in values]
    return list(map(str, values))


def csv_bytes(columns: dict[str, np.ndarray]) -> bytes:
    """The table as CSV (a header row, then one row a frame; ``\\n`` line ends, UTF-8)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(zip(*(_texts(c) for c in columns.values()), strict=True))
    return out.getvalue().encode()


def _json_value(value: Any) -> Any:
    """JSON has no NaN or infinity: NaN is null, an infinity the string ``"Infinity"`` or ``"-Infinity"``
    (a log-evidence of -Infinity: the model cannot explain the frame)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    return value


def json_bytes(columns: dict[str, np.ndarray], run: Run) -> bytes:
    """``{"format", "lineage", "columns", "rows"}``: rows as objects (column -> value; ``_json_value``)."""
    names = list(columns)
    values = [np.asarray(c).tolist() for c in columns.values()]
    rows = [dict(zip(names, map(_json_value, row), strict=True)) for row in zip(*values, strict=True)]
    document = {"format": TABLE_FORMAT, "lineage": run.lineage, "columns": names, "rows": rows}
    return (json.dumps(document, sort_keys=False, separators=(",", ":"), allow_nan=False) + "\n").encode()


def mediapipe_bytes(run: Run) -> bytes:
    """The MediaPipe-style export: per frame, ``hand_landmarks`` as a HandLandmarkerResult lists them (one
    hand of 21 ``{x, y, z}``), the frame, its time in ms, and the keypoints the tracker did not see."""
    if run.camera is None:
        raise InputError("the run file has no /camera/calibration: its image size, which MediaPipe's "
                         "coordinates are relative to, is unknown", run.path)
    landmarks = mediapipe_landmarks(run.joints, run.keypoints, run.camera)
    frames = [{"frame": int(f), "timestamp_ms": int(t) / 1e6,
               "hand_landmarks": [[{"x": p[0], "y": p[1], "z": p[2]} for p in points]],
               "hidden": [int(k) for k in np.flatnonzero(h)]}
              for f, t, points, h in zip(run.frames.tolist(), run.timestamps_ns.tolist(), landmarks.tolist(),
                                         run.hidden, strict=True)]
    document = {"format": "handreplay.mediapipe-landmarks", "image_width": run.camera.width,
                "image_height": run.camera.height, "landmark_names": list(KEYPOINT_NAMES),
                "run_id": run.lineage["run_id"], "frames": frames}
    return (json.dumps(document, separators=(",", ":"), allow_nan=False) + "\n").encode()


def _write_parquet(columns: dict[str, np.ndarray], run: Run, tmp: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({name: pa.array(np.asarray(c).tolist() if c.dtype == object else c)
                      for name, c in columns.items()})
    lineage = json.dumps(run.lineage, sort_keys=True, separators=(",", ":"))
    table = table.replace_schema_metadata({"format": TABLE_FORMAT, "lineage": lineage})
    pq.write_table(table, tmp, compression="zstd")


def write_export(run: Run, path: str | os.PathLike[str], fmt: str, *, overwrite: bool = False,
                 inputs: tuple[str | os.PathLike[str], ...] = ()) -> Path:
    """Write ``run`` to ``path`` as ``fmt`` (one of ``FORMATS``), complete or not at all; returns the path."""
    writers: dict[str, Callable[[Path], object]] = {
        "csv": lambda tmp: tmp.write_bytes(csv_bytes(run_table(run))),
        "json": lambda tmp: tmp.write_bytes(json_bytes(run_table(run), run)),
        "mediapipe": lambda tmp: tmp.write_bytes(mediapipe_bytes(run)),
        "parquet": lambda tmp: _write_parquet(run_table(run), run, tmp),
    }
    if fmt not in writers:
        raise InputError(f"unknown export format {fmt!r}: one of {', '.join(FORMATS)}")
    path = Path(path)
    with atomic_path(path, overwrite=overwrite, what=f"{fmt} export", inputs=inputs) as tmp, write_errors(path):
        writers[fmt](tmp)
    return path
