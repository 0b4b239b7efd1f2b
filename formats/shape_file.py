"""The shape-model file: a ``tracking.shape_model.ShapeModel``, a ``tracking.finger_prior.FingerPrior`` and how
they were made (``.npz``, no pickles).

Layout (``common.npz``): ``metadata`` JSON with the format name and version, the model's
settings, the training shapes (recording name, sha256, subject, source, hand length) and the code
version; the float64 arrays of ``ShapeModel.to_arrays`` and ``FingerPrior.to_arrays`` under their names. Identical inputs give
identical bytes. Training one (``replay train-shape``) is ``replay.training.train_shape_model``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.common.npz import npz_bytes, read_npz, write_npz
from handreplay.formats.bundled import DEFAULT_SHAPE_MODEL, bundled_file
from handreplay.formats.model_check import MAX_ABS, SIGMA2_FLOOR, ModelCheck, check_format
from handreplay.tracking.finger_prior import FingerPrior
from handreplay.tracking.shape_model import ShapeModel

BUNDLED_SHAPE_MODEL = bundled_file(DEFAULT_SHAPE_MODEL)
"""The shape model trained on DexYCB subjects 01-07 and the bundled synthetic subjects (package data; None where
this install lacks it): what an estimated shape uses by default."""
FORMAT_NAME = "handreplay.shape_model"
FORMAT_VERSION = 1
WHAT = "shape-model file"
_UNBOUNDED = ("counts", "finger_settings", "finger_precision")
"""Arrays that hold counts (of subjects, shapes, frames) or precisions (inverse variances of angles: large
where the training frames agree): finite, not bounded by ``MAX_ABS``."""


@dataclass(frozen=True)
class ShapeModelFile:
    """A shape model and its provenance."""

    model: ShapeModel
    finger_prior: FingerPrior | None = None
    """Which finger postures are plausible (``tracking.finger_prior``), from the training recordings' poses."""
    training: list[dict[str, Any]] = field(default_factory=list)
    """One entry per training recording: name, sha256, subject, source, hand_length_mm."""
    code_version: dict[str, Any] = field(default_factory=dict)
    size_from: list[str] | None = None
    """The sources whose hand lengths made the size prior (None: all)."""

    @property
    def settings(self) -> dict[str, Any]:
        return {"n_components": int(self.model.n_learnt_), "lever": float(self.model.lever),
                "min_log_size_std": float(self.model.min_log_size_std), "size_from": self.size_from} | (
                    {"residual": True} if self.model.noise_variance_ > 0 else {})


def shape_model_bytes(file: ShapeModelFile) -> bytes:
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "settings": file.settings, "training": file.training,
            "code_version": file.code_version}
    named = {**file.model.to_arrays(), **(file.finger_prior.to_arrays() if file.finger_prior is not None else {})}
    return npz_bytes(meta, [(key, np.asarray(value, dtype="<f8")) for key, value in sorted(named.items())])


def save_shape_model(path: str | os.PathLike[str], file: ShapeModelFile, *, overwrite: bool = False) -> None:
    write_npz(path, shape_model_bytes(file), what=WHAT, overwrite=overwrite)


def load_shape_model(path: str | os.PathLike[str]) -> ShapeModelFile:
    """Read and check a shape-model file; every problem is an ``InputError`` naming the file."""
    path = Path(path)
    meta, arrays = read_npz(path, what=WHAT)
    check_format(meta, FORMAT_NAME, FORMAT_VERSION, WHAT, path)
    c = ModelCheck(path)
    settings = c.typed(meta, "settings", dict, default={})
    min_std = settings.get("min_log_size_std")
    size_from = c.typed(settings, "size_from", (list, type(None)), "settings", default=None)
    if size_from is not None and not all(isinstance(x, str) for x in size_from):
        raise c.fail(f"settings.size_from is {json.dumps(size_from, default=str)[:60]}, expected a list of names")
    for key in ("n_components",):
        if key in settings:
            c.integer(settings, key, low=1, where="settings")
    if "lever" in settings:
        c.number(settings["lever"], "settings.lever", 0.0, None)
    training = c.typed(meta, "training", list, default=[])
    for i, t in enumerate(training):
        c.typed({f"training[{i}]": t}, f"training[{i}]", dict)
    code_version = c.typed(meta, "code_version", dict, default={})
    for key, value in arrays.items():
        if value.dtype.kind not in "fiu":
            raise InputError(f"array {key!r} has dtype {value.dtype}, expected numbers", path)
        bound = math.inf if key in _UNBOUNDED else MAX_ABS
        if value.size and not (np.isfinite(value).all() and float(np.max(np.abs(value))) <= bound):
            raise InputError(f"array {key!r} holds non-finite values or values beyond {bound:g}", path)
    try:
        model = ShapeModel.from_arrays(arrays)
        prior = FingerPrior.from_arrays(arrays) if "finger_mean" in arrays else None
        if min_std is not None:
            model.min_log_size_std = c.number(min_std, "settings.min_log_size_std", 0.0, None)
        mean_shape = model.mean_shape()
    except (ValueError, TypeError, FloatingPointError, np.linalg.LinAlgError) as error:
        raise InputError(f"malformed {WHAT}: {error}", path) from None
    if float(np.min(model.variances_)) < SIGMA2_FLOOR:
        raise InputError(f"malformed {WHAT}: a proportion's variance is {float(np.min(model.variances_))!r}, below "
                         f"the floor of {SIGMA2_FLOOR:g}", path)
    if not float(np.exp(model.log_size_mean_)) < 1.0:
        raise InputError(f"malformed {WHAT}: median hand length {float(np.exp(model.log_size_mean_))!r} m", path)
    if prior is not None:
        P = prior.precision_
        if not np.allclose(P, np.swapaxes(P, 1, 2), atol=1e-9 * max(1.0, float(np.max(np.abs(P))))):
            raise InputError(f"malformed {WHAT}: finger_precision is not symmetric", path)
        if float(np.linalg.eigvalsh((P + np.swapaxes(P, 1, 2)) / 2).min()) <= 0:
            raise InputError(f"malformed {WHAT}: finger_precision is not positive definite", path)
        if not 0 < prior.quantile < 1 or not prior.ridge >= 0 or np.any(prior.threshold_ <= 0):
            raise InputError(f"malformed {WHAT}: finger prior settings (quantile {prior.quantile!r}, ridge "
                             f"{prior.ridge!r}) or thresholds out of range", path)
    del mean_shape
    return ShapeModelFile(model, prior, list(training), dict(code_version),
                          None if size_from is None else list(size_from))


def summary_lines(file: ShapeModelFile, *, max_training: int | None = 5) -> list[str]:
    """What ``replay train-shape --info`` prints."""
    m = file.model
    k = m.n_learnt_
    sources: dict[str, int] = {}
    for t in file.training:
        sources[str(t.get("source"))] = sources.get(str(t.get("source")), 0) + 1
    residual = (f", and the other {m.components_.shape[0] - k} directions at a held-out residual std of "
                f"{np.sqrt(m.noise_variance_):.4f} hand lengths each" if m.noise_variance_ > 0 else "")
    lines = [
        f"shape model: log hand length + {k} proportions{residual}, trained on {m.n_shapes_} shapes of {m.n_subjects_} subjects "
        f"({', '.join(f'{n} {s}' for s, n in sorted(sources.items()))}), every subject weighing the same",
        f"hand-length prior: median {1000 * np.exp(m.log_size_mean_):.1f} mm, log-std {m.log_size_std_:.3f} "
        f"(x/÷ {np.exp(m.log_size_std_):.3f}), from "
        f"{'every training subject' if not file.size_from else 'the ' + ', '.join(file.size_from) + ' subjects'}; "
        "one camera cannot observe it",
        "proportions: explained variance " + ", ".join(f"{100 * r:.1f} %" for r in m.explained_variance_ratio_[:k])
        + f" (total {100 * m.explained_variance_ratio_.sum():.1f} %)",
        ("finger prior: none" if file.finger_prior is None else
         f"finger prior: per-finger Gaussians of {file.finger_prior.n_frames_} training frames' angles, implausible "
         f"beyond their {100 * file.finger_prior.quantile:.1f} % quantile"),
        f"code: {file.code_version}",
    ]
    shown = file.training if max_training is None else file.training[:max_training]
    for t in shown:
        lines.append(f"  {str(t.get('sha256', ''))[:16]}  {t.get('name')}  ({t.get('subject')}, "
                     f"{t.get('hand_length_mm')} mm)")
    if len(shown) < len(file.training):
        lines.append(f"  ... {len(file.training) - len(shown)} more")
    return lines
