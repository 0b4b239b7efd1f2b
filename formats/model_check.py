"""The values of model files (priors, shape models): one set of checks for every model format.

A model file that parses can still hold what no training writes: a metadata field of the wrong
type (``"n_components": "4"``), a noise variance of 1e-300 that makes a covariance singular, a
covariance that is not positive definite, arrays of 1e30. :class:`ModelCheck` refuses each as an
``InputError`` that names the file and the field (``formats.priors_file``, ``formats.shape_file``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.errors import InputError

SIGMA2_FLOOR = 1e-8
"""Smallest noise variance (rad^2; 0.006 deg) of a PPCA model: below it the models' covariances are
numerically singular (training floors its estimates far above: ours are ~5e-4)."""
COV_FLOOR = 1e-12
"""Smallest eigenvalue of a change covariance (rad^2 or m^2 per frame^2; ours >= 1e-7)."""
MAX_ABS = 1e3
"""Largest |value| of a model's arrays (radians, metres): ours are below 4."""


def float_array(arrays: Mapping[str, np.ndarray], key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    if key not in arrays:
        raise InputError(f"missing array {key!r}", path)
    a = arrays[key]
    if a.dtype.kind != "f" or a.shape != shape:
        raise InputError(f"array {key!r} has dtype {a.dtype} and shape {a.shape}, expected float {shape}", path)
    if not np.all(np.isfinite(a)):
        raise InputError(f"array {key!r} contains NaN or infinite values", path)
    return a.astype(np.float64)



def check_format(meta: Mapping[str, Any], name: str, version: int, what: str, path: Path) -> None:
    """``InputError`` unless the metadata names format ``name`` at ``version`` (``what``: the file's kind, in words)."""
    if meta.get("format") != name:
        raise InputError(f"not a {what} (format {meta.get('format')!r})", path)
    if meta.get("version") != version:
        raise InputError(f"{what} version {meta.get('version')!r} is not supported (this code reads {version})", path)


_ABSENT: Any = object()


class ModelCheck:
    """The checks of a model file's values: each names the file and the field, and says what was expected."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, message: str) -> InputError:
        return InputError(f"metadata is malformed: {message}", self.path)

    def typed(self, record: Mapping[str, Any], key: str, types: type | tuple[type, ...], where: str = "",
              default: Any = _ABSENT) -> Any:
        """``record[key]``, which must be of ``types`` (a bool is no number); ``default`` where absent."""
        name = f"{where}.{key}" if where and key != where else key
        if not isinstance(record, Mapping):
            raise self.fail(f"{where or 'metadata'} is not an object")
        value = record.get(key, _ABSENT)
        if value is _ABSENT:
            if default is not _ABSENT:
                return default
            raise self.fail(f"{name} is missing")
        kinds = types if isinstance(types, tuple) else (types,)
        if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
            expected = " or ".join(t.__name__ for t in kinds)
            raise self.fail(f"{name} is {json.dumps(value, default=str)[:60]}, expected {expected}")
        return value

    def integer(self, record: Mapping[str, Any], key: str, *, low: int | None = None, high: int | None = None,
                where: str = "") -> int:
        value = self.typed(record, key, int, where)
        if (low is not None and value < low) or (high is not None and value > high):
            raise self.fail(f"{where + '.' if where else ''}{key} is {value}, expected {low} .. {high}")
        return int(value)

    def number(self, value: Any, name: str, low: float | None = None, high: float | None = None) -> float:
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not np.isfinite(value):
            raise self.fail(f"{name} is {json.dumps(value, default=str)[:60]}, expected a finite number")
        if (low is not None and value < low) or (high is not None and value > high):
            raise self.fail(f"{name} is {value!r}, expected {low} .. {high}")
        return float(value)

    def sigma2(self, record: Mapping[str, Any], where: str) -> float:
        value = self.number(self.typed(record, "sigma2", (int, float), where), f"{where}.sigma2")
        if not value >= SIGMA2_FLOOR:
            raise InputError(f"{where}: sigma2 = {value!r} (noise variance) is below the floor of {SIGMA2_FLOOR:g} "
                             "(a singular model; formats.model_check.SIGMA2_FLOOR)", self.path)
        return value

    def array(self, arrays: Mapping[str, np.ndarray], key: str, shape: tuple[int, ...]) -> np.ndarray:
        a = float_array(arrays, key, shape, self.path)
        if a.size and float(np.max(np.abs(a))) > MAX_ABS:
            raise InputError(f"array {key!r} holds {float(np.max(np.abs(a)))!r}, beyond the bound of {MAX_ABS:g}",
                             self.path)
        return a

    def floor(self, C: np.ndarray, key: str) -> None:
        """A positive definite covariance whose smallest eigenvalue is at least ``COV_FLOOR`` (symmetry and
        definiteness are the tracker's checks; this adds that it is not numerically singular)."""
        smallest = float(np.linalg.eigvalsh((C + C.T) / 2).min())
        if not smallest >= COV_FLOOR:
            raise InputError(f"covariance {key!r} is numerically singular (smallest eigenvalue {smallest:.3g}, "
                             f"the floor is {COV_FLOOR:g})", self.path)
