"""A run's lineage (schemas/RUNS.md): what produced the run, and its run id.

``run_lineage`` builds the record a run file stores; ``run_id`` is the content hash of its
identity (``identity``): the fields that determine what the tracker computes. The rest is
recorded but left out of the hash, so that a run keeps its id where only they change:

- the paths (``input.path``, ``input.resolved_path``, ``priors.path``, ``shape.model.path``,
  ``confidence_calibration.path``):
  the same inputs under another name are the same run;
- what follows from the input's bytes (``input.dataset``, ``schema_version``, ``subject``,
  ``source``), and the file format (``format``, ``format_version``);
- ``code_version``: a sweep tells a run of other code by it (``replay.sweep``), not by the id;
- ``timings``: whether the speeds were recorded, not what was computed.

The shape model's hash, the smoothing, the detector error model (``corruption``) and the confidence
calibration's hash (``confidence_calibration.sha256``) enter the identity only where a run has them,
so that other runs kept the ids they had before any existed.
The record is serialised by the run file's ``canonical_json`` (``formats.run_file``), as the run
file stores it.

``replay/trace.py`` is the other side: ``replay lineage`` following a finished file's lineage
back to its inputs.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import handreplay.schemas as S
from handreplay.common.hashing import sha256_file
from handreplay.common.provenance import code_version
from handreplay.formats.recording_io import RecordingReader
from handreplay.formats.run_file import canonical_json
from handreplay.recorder.dataset import check_membership
from handreplay.replay.smoothing_sink import SmoothSpec

if TYPE_CHECKING:
    from handreplay.replay.pipeline import RunSpec
    from handreplay.tracking.corruption import CorruptionSpec

IDENTITY_FIELDS = ("tracker", "settings", "seed", "occlusion", "frames")
"""Lineage fields hashed as they are; with them the input's and the priors' sha256, and where a run
has them the shape model's sha256, the smoothing and the corruption (``identity``)."""


def identity(lineage: dict[str, Any]) -> dict[str, Any]:
    """What determines a run's result, from its lineage: what ``run_id`` hashes (module docstring)."""
    core = {k: lineage.get(k) for k in IDENTITY_FIELDS}
    core["input"] = lineage["input"]["sha256"]
    core["priors"] = (lineage.get("priors") or {}).get("sha256")
    model = (lineage.get("shape") or {}).get("model")
    if model:  # only where a shape model is used, so that other runs keep their ids
        core["shape_model"] = model.get("sha256")
    if lineage.get("smooth"):  # likewise only smoothed runs
        core["smooth"] = lineage["smooth"]
    if lineage.get("corruption"):  # likewise only runs on corrupted keypoints
        core["corruption"] = lineage["corruption"]
    if lineage.get("confidence_calibration"):  # likewise only runs with calibrated confidences: the file's bytes
        core["confidence_calibration"] = lineage["confidence_calibration"]["sha256"]
    return core


def run_id(lineage: dict[str, Any]) -> str:
    """The run id: 16 hex digits of the sha256 of the lineage's ``identity`` as canonical JSON."""
    return hashlib.sha256(canonical_json(identity(lineage)).encode()).hexdigest()[:16]


def run_lineage(spec: RunSpec, reader: RecordingReader, digest: str, priors_path: Path | None,
                settings: dict[str, Any], occlusion_spec: str, occlusion: dict[str, Any],
                frame_range: tuple[int, int], notes: list[str], shape: dict[str, Any] | None = None,
                smooth: SmoothSpec | None = None, corruption: CorruptionSpec | None = None,
                confidence_calibration: dict[str, str] | None = None) -> dict[str, Any]:
    """The run's lineage record (schemas/RUNS.md), ``run_id`` included.

    Parameters
    ----------
    spec : RunSpec
        The run (its recording, tracker, seed and ``timings``).
    reader : RecordingReader
        The open recording; ``digest`` its sha256.
    priors_path : path, optional
        The priors file in use (hashed here); None for the ``-free`` trackers.
    settings : dict
        The tracker's ``settings()``.
    occlusion_spec, occlusion : str, dict
        The occlusion spec as text and as values.
    frame_range : (int, int)
        The frames replayed, [start, stop).
    notes : list of str
        Gets a warning when the recording has changed since the dataset version that holds it.
    shape : dict, optional
        The hand shape's record (``ShapeChoice.lineage``).
    smooth : SmoothSpec, optional
        The smoothing, for a smoothed run (``replay run --smooth``).
    corruption : CorruptionSpec, optional
        The detector error model, for a run on corrupted keypoints (``replay run --corrupt``; None for
        the empty spec).
    confidence_calibration : dict, optional
        ``{"path", "sha256"}`` of the confidence-calibration file, for a run with one
        (``replay run --confidence-calibration``).
    """
    assert spec.recording is not None  # prepare() puts the bundled demo where none was given
    claim, matches = check_membership(spec.recording, digest)
    if not matches:
        assert claim is not None  # only a recording that claims a version can differ from it
        notes.append(f"warning: {spec.recording} has changed since dataset version "
                     f"{claim['version'][:12]} of {claim['root']} (sha256 {digest[:12]}, the version holds "
                     f"{claim['sha256_expected'][:12]}); run `recorder dataset status --root {claim['root']}`")
    lineage: dict[str, Any] = {
        "format": S.RUN_FORMAT,
        "format_version": S.RUN_FORMAT_VERSION,
        "input": {"path": str(spec.recording), "resolved_path": str(spec.recording.resolve()), "sha256": digest,
                  "dataset": claim,
                  "schema_version": reader.schema_version, "subject": reader.info.subject,
                  "source": reader.info.source},
        "priors": {"path": str(priors_path), "sha256": sha256_file(priors_path)} if priors_path else None,
        "tracker": spec.tracker,
        "settings": settings,
        "shape": shape,
        "seed": spec.seed,
        "occlusion": {"spec": occlusion_spec, **occlusion},
        "frames": list(frame_range),
        "code_version": code_version(),
        "timings": spec.timings,
    }
    if smooth is not None:
        lineage["smooth"] = smooth.to_dict()
    if corruption is not None and not corruption.empty:
        lineage["corruption"] = corruption.to_dict()
    if confidence_calibration is not None:
        lineage["confidence_calibration"] = dict(confidence_calibration)
    lineage["run_id"] = run_id(lineage)
    return lineage


__all__ = ["IDENTITY_FIELDS", "identity", "run_id", "run_lineage"]
