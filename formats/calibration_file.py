"""The confidence-calibration file: a ``tracking.confidence_calibration.ConfidenceCalibration`` and how it was made
(``.npz``, no pickles).

Layout (``common.npz``): ``metadata`` JSON with the format name and version, the calibration's settings and
fit (threshold, scale, inlier share, pair and subject counts), the training recordings (name, sha256,
subject, source, pairs), the detector error model the pairs were drawn under (``corruption``: the spec's
``to_dict()``, or None for the recordings' own keypoints) with its ``seed``, and the code version; the
float64 arrays ``knots_confidence`` and ``knots_probability``. Identical inputs give identical bytes. Making
one (``replay calibrate``) is ``replay.calibration.train_confidence_calibration``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.common.npz import npz_bytes, read_npz, write_npz
from handreplay.formats.model_check import ModelCheck, check_format, float_array
from handreplay.tracking.confidence_calibration import ConfidenceCalibration

FORMAT_NAME = "handreplay.confidence_calibration"
FORMAT_VERSION = 1
WHAT = "confidence-calibration file"
MAX_KNOTS = 1_000_000
"""Most knots a file may hold (a fit has at most one per distinct training confidence, two per block)."""


@dataclass(frozen=True)
class CalibrationFile:
    """A confidence calibration and its provenance."""

    calibration: ConfidenceCalibration
    training: list[dict[str, Any]] = field(default_factory=list)
    """One entry per training recording: name, sha256, subject, source, pairs."""
    corruption: dict[str, Any] | None = None
    """The detector error model the training keypoints were drawn under (``CorruptionSpec.to_dict``); None: none."""
    seed: int = 0
    """The seed the corruption was drawn from (as ``replay run --corrupt --seed``)."""
    code_version: dict[str, Any] = field(default_factory=dict)


def _fit_record(c: ConfidenceCalibration) -> dict[str, Any]:
    return {"threshold_px": c.threshold_px_, "scale_px": c.scale_px_, "inlier_share": c.inlier_share_,
            "n_pairs": c.n_pairs_, "n_subjects": c.n_groups_}


def calibration_bytes(file: CalibrationFile) -> bytes:
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "settings": file.calibration.settings(),
            "fit": _fit_record(file.calibration), "training": file.training, "corruption": file.corruption,
            "seed": file.seed, "code_version": file.code_version}
    arrays = file.calibration.to_arrays()
    return npz_bytes(meta, [(key, np.asarray(value, dtype="<f8")) for key, value in sorted(arrays.items())])


def save_calibration(path: str | os.PathLike[str], file: CalibrationFile, *, overwrite: bool = False) -> None:
    write_npz(path, calibration_bytes(file), what=WHAT, overwrite=overwrite)


def load_calibration(path: str | os.PathLike[str]) -> CalibrationFile:
    """Read and check a confidence-calibration file; every problem is an ``InputError`` naming the file."""
    path = Path(path)
    meta, arrays = read_npz(path, what=WHAT)
    check_format(meta, FORMAT_NAME, FORMAT_VERSION, WHAT, path)
    c = ModelCheck(path)
    settings = c.typed(meta, "settings", dict)
    coverage = c.number(c.typed(settings, "coverage", (int, float), "settings"), "settings.coverage", 0.0, 1.0)
    fixed = c.typed(settings, "threshold_px", (int, float, type(None)), "settings")
    if fixed is not None:
        fixed = c.number(fixed, "settings.threshold_px", 0.0, None)
    floor = c.number(c.typed(settings, "min_confidence", (int, float), "settings"), "settings.min_confidence",
                     0.0, 1.0)
    fit = c.typed(meta, "fit", dict)
    threshold = c.number(c.typed(fit, "threshold_px", (int, float), "fit"), "fit.threshold_px", 0.0, None)
    scale = c.typed(fit, "scale_px", (int, float, type(None)), "fit")
    if scale is not None:
        scale = c.number(scale, "fit.scale_px", 0.0, None)
    share = c.number(c.typed(fit, "inlier_share", (int, float), "fit"), "fit.inlier_share", 0.0, 1.0)
    n_pairs = c.integer(fit, "n_pairs", low=1, where="fit")
    n_subjects = c.integer(fit, "n_subjects", low=1, where="fit")
    training = c.typed(meta, "training", list)
    for i, t in enumerate(training):
        entry = c.typed({f"training[{i}]": t}, f"training[{i}]", dict)
        c.typed(entry, "sha256", str, f"training[{i}]")
    corruption = c.typed(meta, "corruption", (dict, type(None)))
    if corruption is not None:
        c.typed(corruption, "spec", str, "corruption")
    seed = c.integer(meta, "seed", low=0)
    code_version = c.typed(meta, "code_version", dict, default={})
    if set(arrays) != {"knots_confidence", "knots_probability"}:
        raise InputError(f"{WHAT} holds arrays {sorted(arrays)}, expected knots_confidence and knots_probability",
                         path)
    n = arrays["knots_confidence"].shape[0] if arrays["knots_confidence"].ndim == 1 else -1
    if not 1 <= n <= MAX_KNOTS:
        raise InputError(f"array 'knots_confidence' has shape {arrays['knots_confidence'].shape}, expected (k,) "
                         f"with 1 <= k <= {MAX_KNOTS:,}", path)
    knots = {key: float_array(arrays, key, (n,), path) for key in arrays}
    try:
        calibration = ConfidenceCalibration.from_arrays(
            knots, threshold_px=threshold, scale_px=scale, inlier_share=share, n_pairs=n_pairs, n_groups=n_subjects,
            coverage=coverage, fixed_threshold_px=fixed, min_confidence=floor)
    except ValueError as error:
        raise InputError(f"malformed {WHAT}: {error}", path) from None
    return CalibrationFile(calibration, list(training), corruption, seed, dict(code_version))


def summary_lines(file: CalibrationFile, *, points: int = 8, max_training: int | None = 5) -> list[str]:
    """What ``replay calibrate`` and ``replay calibrate --info`` print: the fit and the curve at a few points."""
    c = file.calibration
    lo, hi = float(c.knots_confidence_[0]), float(c.knots_confidence_[-1])
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    threshold = (f"inlier: error < {c.threshold_px_:.2f} px" +
                 (f" (the {100 * c.coverage:g} % radius of the errors' core, scale {c.scale_px_:.2f} px)"
                  if c.scale_px_ is not None else " (given)"))
    lines = [
        f"confidence calibration: {c.n_pairs_:,} keypoints of {c.n_groups_} subject(s), every subject weighing the "
        f"same; {len(c.knots_confidence_)} knots",
        f"{threshold}; inlier share {100 * c.inlier_share_:.1f} %",
        f"corruption: {file.corruption['spec'] if file.corruption else 'none'} (seed {file.seed})",
        "curve: " + ", ".join(f"{x:.2f} -> {p:.3f}" for x, p in zip(grid, c.transform(grid))),
        f"code: {file.code_version}",
    ]
    shown = file.training if max_training is None else file.training[:max_training]
    for t in shown:
        lines.append(f"  {str(t.get('sha256', ''))[:16]}  {t.get('name')}  ({t.get('subject')}, {t.get('pairs')} "
                     "keypoints)")
    if len(shown) < len(file.training):
        lines.append(f"  ... {len(file.training) - len(shown)} more")
    return lines


__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "CalibrationFile", "calibration_bytes", "load_calibration",
           "save_calibration", "summary_lines"]
