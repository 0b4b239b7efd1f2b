"""Run files: what a tracker did on every frame of a recording, as MCAP (``schemas/RUNS.md``).

``RunWriter`` streams a run frame by frame (memory stays flat however long the run) into a
temporary file that replaces the output only when the run finished; zstd chunks with CRCs,
explicit log times and a fixed header, so identical runs give identical bytes (with
``timings=False``: compute times are the one thing two identical runs do not share).
``read_run`` loads a finished run's per-frame estimates and decisions for evaluation.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from google.protobuf.message import DecodeError
from mcap.writer import CompressionType
from mcap_protobuf.schema import build_file_descriptor_set

import handreplay.schemas as S
from handreplay.common import json_limits
from handreplay.common.atomic import OutputGroup, atomic_path, write_problem
from handreplay.common.errors import DamagedFileError, InputError
from handreplay.common.mcap_file import McapFile, topics_of
from handreplay.common.mcap_writer import Writer as McapWriter
from handreplay.formats.recording_reader import Frame, check_calibration, check_topics
from handreplay.formats.recording_writer import calibration_message
from handreplay.schemas.arrays import decode_array, encode_array
from handreplay.schemas.messages import MESSAGE_TYPES
from handreplay.schemas.v1 import handreplay_pb2 as pb
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape
from handreplay.tracking.tracker import Decision, Estimate, ModelFit, ParticleCloud, Recovery, ShapeChange

LIBRARY = "handreplay replay (schema handreplay.v1)"
DEFAULT_CHUNK_SIZE = 4 << 20
"""Whole particle clouds (``--full-particles``) are ~100 kB a frame: larger chunks than a recording's keep the index small."""


VIEW_TOPICS = (S.TOPIC_RUN_SCALARS, S.TOPIC_TF, S.TOPIC_RUN_SCENE, S.TOPIC_RUN_ANNOTATIONS)
"""Topics other writers add to a run file through ``RunWriter.add_view`` (the Foxglove views,
``replay.run_foxglove``): the run writer registers them, and knows nothing of their content."""


@dataclass(frozen=True)
class FrameResult:
    """One step of a run, as the outputs receive it."""

    frame: Frame
    estimate: Estimate
    hidden: np.ndarray
    """(21,) bool: keypoints the tracker did not see (occluded by the spec or missing)."""
    occluded: np.ndarray
    """(21,) bool: keypoints hidden by the occlusion spec only."""
    compute_seconds: float
    error_mm: float | None = None
    """Mean 3D joint error (mm) against ground truth, when the recording has it."""
    aligned_error_mm: float | None = None
    pixel_error: float | None = None
    """Mean 2D error (px) against the ground-truth projection, else against the visible observations."""
    wrist_measured: bool = True
    """Whether the recording's joint 0 is a measured wrist, i.e. how the errors above were scored
    (``formats.recording.wrist_is_measured``, ``tracking.metrics.root_aligned_errors``)."""
    view_occluded: np.ndarray | None = None
    """(n, 21) bool: keypoints the occlusion spec hid in each further camera the tracker fused (cameras 1 .. n of
    ``frame.views``); None for a one-camera run, and where a run file is read back (it stores camera 0's)."""


@dataclass(frozen=True)
class SmoothedFrame:
    """One smoothed frame: what the run file's ``/run/smoothed`` holds."""

    frame: int
    timestamp_ns: int
    pose: np.ndarray
    joints: np.ndarray
    keypoints: np.ndarray
    model: str
    phase: float


def canonical_json(value: Any) -> str:
    """Sorted keys, no spaces, NaN refused: the same value always gives the same text."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


class RunWriter:
    """Write one run; use ``open_run`` (a context manager) to get one."""

    def __init__(self, stream: IO[bytes], *, lineage: Mapping[str, Any], camera: Camera, model_names: tuple[str, ...],
                 particles: bool, fits: bool, timings: bool, chunk_size: int, views: bool = True,
                 smoothed: bool = False, view_cameras: int = 0) -> None:
        self.model_names = model_names
        self._timings = timings
        self._writer = McapWriter(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                                  enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile=S.PROFILE, library=LIBRARY)
        present = {S.TOPIC_RUN_PARTICLES: particles, S.TOPIC_RUN_FITS: fits, S.TOPIC_RUN_SMOOTHED: smoothed}
        present.update({t: views for t in VIEW_TOPICS})
        self._channels: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        for topic, spec in S.RUN_TOPICS.items():
            if not present.get(topic, True):
                continue
            schema_id = self._writer.register_schema(
                name=spec.schema, encoding=S.SCHEMA_ENCODING,
                data=build_file_descriptor_set(MESSAGE_TYPES[spec.schema]).SerializeToString())
            schema_ids[topic] = schema_id
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=S.MESSAGE_ENCODING, schema_id=schema_id)
        self._view_topics = set(VIEW_TOPICS)
        if views and view_cameras > 0:  # after the contract's topics: a one-camera run's file is as before
            schema_id = schema_ids[S.TOPIC_RUN_ANNOTATIONS]  # every camera's annotations share camera 0's schema
            for c in range(1, view_cameras + 1):
                topic = S.run_view_annotations_topic(c)
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=S.MESSAGE_ENCODING, schema_id=schema_id)
                self._view_topics.add(topic)
        self._writer.add_metadata(S.METADATA_RUN, {"lineage": canonical_json(dict(lineage))})
        self._camera = camera
        self._n = 0
        self._last: dict[str, tuple[tuple[Any, ...], Any]] = {}
        """Per topic, the content of the last message built (``_content``) and the message."""
        source = lineage.get("input")
        self._source = source.get("path") if isinstance(source, Mapping) else None
        """The recording this run is of (errors name it)."""

    def _add(self, topic: str, message: Any, ts: int, sequence: int) -> None:
        # Log times are the recording's frame times (the one clock of schemas/RUNS.md): a run and its
        # recording open together in a viewer lie on one timeline.
        self._writer.add_message(channel_id=self._channels[topic], log_time=ts, publish_time=ts,
                                 data=message.SerializeToString(), sequence=sequence)

    def log_time(self, timestamp_ns: int) -> int:
        """The log time of a frame at ``timestamp_ns`` (after the first ``add``)."""
        return int(timestamp_ns)

    def add_view(self, topic: str, message: Any, timestamp_ns: int, sequence: int) -> None:
        """A message of one of ``VIEW_TOPICS`` (or a fused camera's annotations, ``view_cameras``) at a frame's log
        time (registered when ``views``)."""
        if topic not in self._view_topics:
            raise ValueError(f"{topic} is not a view topic of a run file")
        self._add(topic, message, int(timestamp_ns), sequence)

    def add(self, result: FrameResult) -> None:
        """One frame's estimate, decision and tracker state."""
        frame, ts = result.frame.index, int(result.frame.timestamp_ns)
        estimate, hidden, compute_seconds = result.estimate, result.hidden, result.compute_seconds
        if self._n == 0:
            self._add(S.TOPIC_CALIBRATION, calibration_message(self._camera, ts), ts, 0)
        arrays = (np.asarray(estimate.pose, dtype="<f8"), np.asarray(estimate.joints, dtype="<f8"),
                  np.asarray(estimate.keypoints, dtype="<f8"), np.asarray(estimate.latent, dtype="<f8"),
                  np.asarray(hidden, dtype=bool))
        content = _content(arrays)
        msg = self._reused(S.TOPIC_RUN_ESTIMATE, content)
        if msg is None:
            problem = _beyond(frame, dict(zip(("pose", "joints", "keypoints"), arrays[:3])))
            if problem is not None:  # what every reader of runs would refuse (the runner has refused NaN already)
                raise InputError(f"{problem}: nothing written; check the recording's camera and keypoints",
                                 self._source)
            msg = self._keep(S.TOPIC_RUN_ESTIMATE, content, pb.TrackerEstimate())
            for out, array in zip((msg.pose, msg.joints, msg.keypoints, msg.latent, msg.hidden), arrays):
                encode_array(array, out=out)
        msg.frame, msg.timestamp_ns, msg.model, msg.phase = frame, ts, estimate.model, float(estimate.phase)
        msg.compute_seconds = float(compute_seconds) if self._timings else 0.0
        self._add(S.TOPIC_RUN_ESTIMATE, msg, ts, frame)
        d = estimate.decision
        evidence = (np.array([d.log_evidence[m] for m in self.model_names], dtype="<f8"),
                    np.array([d.posterior[m] for m in self.model_names], dtype="<f8"))
        content = _content(evidence)
        decision = self._reused(S.TOPIC_RUN_DECISION, content)
        if decision is None:
            decision = self._keep(S.TOPIC_RUN_DECISION, content, pb.SwitchDecision(models=list(self.model_names)))
            encode_array(evidence[0], out=decision.log_evidence)
            encode_array(evidence[1], out=decision.posterior)
        decision.frame, decision.timestamp_ns = frame, ts
        decision.model, decision.previous, decision.reason = d.model, d.previous, d.reason
        self._add(S.TOPIC_RUN_DECISION, decision, ts, frame)
        cloud = estimate.particles
        if cloud is not None and S.TOPIC_RUN_PARTICLES in self._channels:
            pc = pb.ParticleCloud(frame=frame, timestamp_ns=ts, ess=float(cloud.ess), resampled=bool(cloud.resampled))
            encode_array(np.asarray(cloud.poses, dtype="<f4"), out=pc.poses)
            encode_array(np.asarray(cloud.weights, dtype="<f4"), out=pc.weights)
            encode_array(np.asarray(cloud.model_ids, dtype="|u1"), out=pc.model_ids)
            encode_array(np.asarray(cloud.phases, dtype="<f4"), out=pc.phases)
            encode_array(np.asarray(cloud.latents, dtype="<f4"), out=pc.latents)
            if cloud.indices is not None:
                pc.n_particles = int(cloud.size)
                encode_array(np.asarray(cloud.indices, dtype="<u2"), out=pc.indices)
            if cloud.model_mass is not None:
                encode_array(np.asarray(cloud.model_mass, dtype="<f4"), out=pc.model_mass)
                encode_array(np.asarray(cloud.model_count, dtype="<u4"), out=pc.model_count)
            self._add(S.TOPIC_RUN_PARTICLES, pc, ts, frame)
        if estimate.fits is not None and S.TOPIC_RUN_FITS in self._channels:
            items = [(name, (float(fit.cost), float(fit.data_cost), float(fit.phase)), int(fit.iterations),
                      np.asarray(fit.pose, dtype="<f8"), np.asarray(fit.latent, dtype="<f8"))
                     for name, fit in estimate.fits.items()]
            content = tuple((name, struct.pack("<3d", *numbers), iterations) + _content((pose, latent))
                            for name, numbers, iterations, pose, latent in items)
            fits = self._reused(S.TOPIC_RUN_FITS, content)
            if fits is None:
                fits = self._keep(S.TOPIC_RUN_FITS, content, pb.ModelFits())
                for name, (cost, data_cost, phase), iterations, pose, latent in items:
                    entry = fits.fits.add(model=name, cost=cost, data_cost=data_cost, phase=phase,
                                          iterations=iterations)
                    encode_array(pose, out=entry.pose)
                    encode_array(latent, out=entry.latent)
            fits.frame, fits.timestamp_ns = frame, ts
            self._add(S.TOPIC_RUN_FITS, fits, ts, frame)
        if estimate.shape_change is not None and S.TOPIC_RUN_SHAPE in self._channels:
            self._add(S.TOPIC_RUN_SHAPE, shape_message(estimate.shape_change, frame, ts), ts, frame)
        if estimate.recovery is not None and S.TOPIC_RUN_RECOVERY in self._channels:
            self._add(S.TOPIC_RUN_RECOVERY, recovery_message(estimate.recovery, frame, ts), ts, frame)
        self._n += 1

    def _reused(self, topic: str, content: tuple[Any, ...]) -> Any:
        """The message of ``topic`` built for an earlier frame when its arrays held the same ``content``, else None.

        A frame with nothing observed repeats the last estimate, decision and fits: re-encoding their
        arrays was most of what such a frame cost (issue 23, class 7). The caller sets every field
        outside ``content`` (frame, time, names, scalars) again, so the bytes are those of a message
        built afresh (``tests/test_hostile_sizes.py`` holds it)."""
        last = self._last.get(topic)
        return last[1] if last is not None and last[0] == content else None

    def _keep(self, topic: str, content: tuple[Any, ...], message: Any) -> Any:
        self._last[topic] = (content, message)
        return message

    def add_smoothed(self, smoothed: SmoothedFrame) -> None:
        """One smoothed frame (``replay run --smooth``) on ``/run/smoothed``, at its frame's log time.

        Fixed-lag smoothing writes frame t after frame t + N's other messages: log times are then
        not in write order, which MCAP allows (readers order by log time)."""
        for name in ("pose", "joints", "keypoints"):
            value = np.asarray(getattr(smoothed, name), dtype=np.float64)
            if not np.isfinite(value).all():
                raise InputError(f"frame {smoothed.frame}: the smoothed estimate is not finite "
                                 f"({int(np.count_nonzero(~np.isfinite(value)))} of {value.size} {name} values are "
                                 "NaN or infinite): nothing written", self._source)
        ts = int(smoothed.timestamp_ns)
        msg = pb.TrackerEstimate(frame=smoothed.frame, timestamp_ns=ts, model=smoothed.model,
                                 phase=float(smoothed.phase), compute_seconds=0.0)
        encode_array(np.asarray(smoothed.pose, dtype="<f8"), out=msg.pose)
        encode_array(np.asarray(smoothed.joints, dtype="<f8"), out=msg.joints)
        encode_array(np.asarray(smoothed.keypoints, dtype="<f8"), out=msg.keypoints)
        self._add(S.TOPIC_RUN_SMOOTHED, msg, ts, smoothed.frame)

    def finish(self, summary: Mapping[str, Any]) -> None:
        """The summary metadata record, then the MCAP summary section."""
        self._writer.add_metadata(S.METADATA_RUN_SUMMARY, {"json": canonical_json(dict(summary))})
        self._writer.finish()


def _content(arrays: Sequence[np.ndarray]) -> tuple[Any, ...]:
    """What an ``Array`` message of each array holds, comparable: shapes and bytes (their dtypes are fixed
    by the field they go to). Bytes, not values: NaN equals itself, and -0.0 differs from 0.0."""
    return tuple((array.shape, array.tobytes()) for array in arrays)


def shape_message(change: ShapeChange, frame: int, ts: int) -> pb.RunShape:
    """The ``/run/shape`` message of a shape change."""
    msg = pb.RunShape(frame=frame, timestamp_ns=ts, source=change.source, hand_length=change.shape.hand_length(),
                      size_observed=False, frames=int(change.frames), start_pixel_error=float(change.start_pixel_error),
                      pixel_error=float(change.pixel_error))
    for name, array in sorted(change.shape.to_arrays().items()):
        encode_array(np.asarray(array, dtype="<f8"), out=msg.shape.arrays.add(name=name).array)
    coordinates = np.zeros(0) if change.coordinates is None else change.coordinates
    encode_array(np.asarray(coordinates, dtype="<f8"), out=msg.coordinates)
    encode_array(np.asarray(change.posterior_std_ratio, dtype="<f8"), out=msg.posterior_std_ratio)
    return msg


def recovery_message(recovery: Recovery, frame: int, ts: int) -> pb.TrackRecovery:
    """The ``/run/recovery`` message of a recovery."""
    msg = pb.TrackRecovery(frame=frame, timestamp_ns=ts, reason=recovery.reason,
                           cost_before=recovery.cost_before, cost_after=recovery.cost_after,
                           pixel_error_before=recovery.pixel_error_before,
                           pixel_error_after=recovery.pixel_error_after, hypotheses=recovery.hypotheses)
    encode_array(np.asarray(recovery.pose, dtype="<f8"), out=msg.pose)
    encode_array(np.asarray(recovery.previous_pose, dtype="<f8"), out=msg.previous_pose)
    return msg


@contextmanager
def open_run(path: str | os.PathLike[str], *, lineage: Mapping[str, Any], camera: Camera, model_names: tuple[str, ...],
             particles: bool, fits: bool, timings: bool = True, overwrite: bool = False,
             inputs: Sequence[str | os.PathLike[str]] = (), chunk_size: int = DEFAULT_CHUNK_SIZE,
             views: bool = True, group: OutputGroup | None = None, smoothed: bool = False,
             view_cameras: int = 0) -> Iterator[RunWriter]:
    """A ``RunWriter`` on a temporary file that becomes ``path`` when the block ends without error.

    ``views``: register the ``VIEW_TOPICS`` that the Foxglove views (``replay.run_foxglove``) add;
    ``smoothed``: the run carries smoothed estimates (``/run/smoothed``, ``RunWriter.add_smoothed``);
    ``view_cameras``: the further cameras the tracker fuses, each with its image annotations among the views
    (``schemas.run_view_annotations_topic``).
    The caller must call ``finish`` inside the block; an error (or Ctrl-C) leaves ``path`` as it was.
    ``group``: outputs written beside it (the Rerun file) that appear with it or not at all.
    """
    with atomic_path(path, overwrite=overwrite, what="run file", inputs=inputs, group=group) as tmp:
        try:
            with open(tmp, "xb") as stream:
                yield RunWriter(stream, lineage=lineage, camera=camera, model_names=model_names,
                                particles=particles, fits=fits, timings=timings, chunk_size=chunk_size,
                                views=views, smoothed=smoothed, view_cameras=view_cameras)
        except OSError as error:
            raise InputError(write_problem(error), path) from None


@dataclass(frozen=True)
class Run:
    """A finished run, per frame (T rows), without the particle clouds and fits."""

    path: Path
    lineage: dict[str, Any]
    summary: dict[str, Any]
    model_names: tuple[str, ...]
    frames: np.ndarray
    """(T,) frame indices into the recording."""
    timestamps_ns: np.ndarray
    poses: np.ndarray
    joints: np.ndarray
    keypoints: np.ndarray
    hidden: np.ndarray
    """(T, 21) bool: keypoints the tracker did not see."""
    models: list[str]
    phases: np.ndarray
    decisions: list[str]
    reasons: list[str]
    log_evidence: np.ndarray
    """(T, M) per model, in ``model_names`` order."""
    posterior: np.ndarray
    compute_seconds: np.ndarray
    shapes: list[RunShapeRecord] = field(default_factory=list)
    """The shape in use from each frame where it changed (``/run/shape``), in frame order."""
    recoveries: list[RunRecoveryRecord] = field(default_factory=list)
    """Every lost-track recovery (``/run/recovery``), in frame order."""
    smoothed: SmoothedRun | None = None
    """The smoothed estimates (``replay run --smooth``), on the same frames, or None."""
    latents: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """(T, Q) each frame's latent coordinates (``/run/estimate``'s ``latent``: empty on free frames,
    q of the decided action's model otherwise), NaN-padded to the longest."""
    camera: Camera | None = None
    """The recording's intrinsics, from the run's ``/camera/calibration`` (None in a run without it)."""
    scalars: RunScalarSeries | None = None
    """The per-frame errors and ESS of ``/run/scalars`` (None in a ``--no-foxglove`` run)."""

    def to_pandas(self) -> Any:
        """The run as a ``pandas.DataFrame``, one row a frame (``formats.run_table``; needs the
        ``export`` extra: ``pip install 'handreplay[export]'``)."""
        from handreplay.formats.run_table import to_pandas

        return to_pandas(self)


@dataclass(frozen=True)
class RunScalarSeries:
    """``/run/scalars`` on the run's frames, NaN where a frame has no value: errors exist only where the
    recording has ground truth (``pixel_error`` is then against the true projection, else against the
    visible observations), ``ess`` only for particle filters."""

    error_mm: np.ndarray
    wrist_aligned_error_mm: np.ndarray
    pixel_error: np.ndarray
    ess: np.ndarray


@dataclass(frozen=True)
class SmoothedRun:
    """``/run/smoothed``: poses (T, 27), joints (T, 21, 3), keypoints (T, 21, 2) on the run's frames."""

    poses: np.ndarray
    joints: np.ndarray
    keypoints: np.ndarray


@dataclass(frozen=True)
class RunShapeRecord:
    """One ``/run/shape`` message."""

    frame: int
    source: str
    shape: HandShape
    hand_length: float
    coordinates: np.ndarray
    frames: int


@dataclass(frozen=True)
class RunRecoveryRecord:
    """One ``/run/recovery`` message."""

    frame: int
    reason: str
    pose: np.ndarray
    previous_pose: np.ndarray
    pixel_error_before: float
    pixel_error_after: float


# --- the lineage and summary records (schemas/RUNS.md) --------------------------------------

_NUMBER = (int, float)
_OPTIONAL = type(None)
_LINEAGE_FIELDS: dict[str, tuple[type, ...]] = {
    "format": (str,), "format_version": (int,), "run_id": (str,), "tracker": (str,), "settings": (dict,),
    "seed": (int,), "occlusion": (dict,), "frames": (list,), "input": (dict,), "priors": (dict, _OPTIONAL),
    "code_version": (dict,), "timings": (bool,),
}
_LINEAGE_OPTIONAL: dict[str, tuple[type, ...]] = {"shape": (dict, _OPTIONAL), "smooth": (dict, _OPTIONAL),
                                                  "realtime": (bool,), "confidence_calibration": (dict,)}
"""Fields that runs of some trackers or options lack: absent or of this type."""
_SUMMARY_FIELDS: dict[str, tuple[type, ...]] = {
    "frames": (int,), "first_frame": (int, _OPTIONAL), "switches": (int,), "model_fraction": (dict,),
    "tracking_fps": (*_NUMBER, _OPTIONAL), "mean_error_mm": (*_NUMBER, _OPTIONAL),
    "mean_wrist_aligned_error_mm": (*_NUMBER, _OPTIONAL), "mean_pixel_error": (*_NUMBER, _OPTIONAL),
}
_SUMMARY_OPTIONAL: dict[str, tuple[type, ...]] = {
    "wall_fps": (*_NUMBER, _OPTIONAL), "recoveries": (int,), "shape": (dict, _OPTIONAL),
    "smoothing_seconds": (*_NUMBER, _OPTIONAL), "realtime": (dict,),
    "compile_seconds": (*_NUMBER, _OPTIONAL),
}
_NESTED: dict[str, dict[str, tuple[type, ...]]] = {
    "input": {"path": (str,), "sha256": (str,)}, "priors": {"path": (str,), "sha256": (str,)},
    "occlusion": {"spec": (str,)}, "confidence_calibration": {"path": (str,), "sha256": (str,)},
}
_NESTED_OPTIONAL: dict[str, dict[str, tuple[type, ...]]] = {
    "input": {"subject": (str, _OPTIONAL), "source": (str, _OPTIONAL), "dataset": (dict, _OPTIONAL)},
    "shape": {"source": (str, _OPTIONAL)},
    "smooth": {"kind": (str,), "lag": (int, _OPTIONAL)},
    "realtime": {"frames_tracked": (int,), "dropped_frames": (int,), "dropped": (list,), "waited_seconds": _NUMBER},
}


def _check_fields(record: Any, fields: dict[str, tuple[type, ...]], optional: dict[str, tuple[type, ...]], what: str,
                  path: str | os.PathLike[str]) -> None:
    """One clear line for a run whose lineage or summary record lacks a field or has one of the wrong type."""
    def bad(name: str, value: Any) -> InputError:
        shown = "missing" if value is _MISSING else f"= {json.dumps(value, default=str)[:60]}"
        return InputError(f"run file whose {what} record has {name} {shown} (schemas/RUNS.md)", path)

    def wrong(value: Any, types: tuple[type, ...]) -> bool:
        if isinstance(value, float) and float in types and not math.isfinite(value):
            return True
        return not isinstance(value, types) or (isinstance(value, bool) and bool not in types)

    if not isinstance(record, dict):
        raise InputError(f"run file whose {what} record is not a JSON object", path)
    checks = [(name, types, True) for name, types in fields.items()]
    checks += [(name, types, False) for name, types in optional.items()]
    for name, types, required in checks:
        value = record.get(name, _MISSING)
        if value is _MISSING and not required:
            continue
        if value is _MISSING or wrong(value, types):
            raise bad(name, value)
        if isinstance(value, dict):
            nested = [(key, t, True) for key, t in _NESTED.get(name, {}).items()]
            nested += [(key, t, False) for key, t in _NESTED_OPTIONAL.get(name, {}).items()]
            for key, key_types, key_required in nested:
                inner = value.get(key, _MISSING)
                if inner is _MISSING and not key_required:
                    continue
                if inner is _MISSING or wrong(inner, key_types):
                    raise bad(f"{name}.{key}", inner)
    if what == "lineage":
        frames = record["frames"]
        if not (len(frames) == 2 and all(isinstance(f, int) and not isinstance(f, bool) for f in frames)
                and 0 <= frames[0] <= frames[1]):
            raise bad("frames", frames)
    if what == "summary" and not all(isinstance(k, str) and isinstance(v, _NUMBER) and math.isfinite(v)
                                     for k, v in record["model_fraction"].items()):
        raise bad("model_fraction", record["model_fraction"])


_MISSING: Any = object()


def check_lineage(lineage: Any, path: str | os.PathLike[str]) -> None:
    """``InputError`` naming ``path`` unless ``lineage`` is of the run format and version this code reads
    (``schemas.RUN_FORMAT``, ``RUN_FORMAT_VERSION``) and has every field of schemas/RUNS.md with its type."""
    if isinstance(lineage, dict):
        name, version = lineage.get("format", _MISSING), lineage.get("format_version", _MISSING)
        reads = f"this code reads {S.RUN_FORMAT} version {S.RUN_FORMAT_VERSION}"
        if name is not _MISSING and name != S.RUN_FORMAT:
            raise InputError(f"not a handreplay run: its lineage says format {json.dumps(name, default=str)[:60]} "
                             f"({reads})", path)
        if isinstance(version, int) and not isinstance(version, bool) and version > S.RUN_FORMAT_VERSION:
            raise InputError(f"run format version {version} is newer than this code ({reads}); "
                             "upgrade handreplay to read it", path)
        if isinstance(version, int) and not isinstance(version, bool) and version != S.RUN_FORMAT_VERSION:
            raise InputError(f"run format version {version} is not supported ({reads})", path)
    _check_fields(lineage, _LINEAGE_FIELDS, _LINEAGE_OPTIONAL, "lineage", path)


def check_summary(summary: Any, path: str | os.PathLike[str]) -> None:
    """``InputError`` naming ``path`` unless ``summary`` has every field of schemas/RUNS.md with its type."""
    _check_fields(summary, _SUMMARY_FIELDS, _SUMMARY_OPTIONAL, "summary", path)


def run_records(mcap: McapFile, path: Path) -> tuple[dict[str, Any], dict[str, Any] | None, dict[str, dict[str, Any]]]:
    """(lineage, summary or None, every metadata record) of an open run file, checked: what every reader of
    runs starts with (``read_run``, ``iter_run_frames``, ``read_lineage``, ``recorder info``). A run killed
    before its end has no summary."""
    meta = _parse_run_metadata(mcap, path)
    lineage = meta.get(S.METADATA_RUN, {}).get("lineage") or _not_a_run(path)
    check_lineage(lineage, path)
    summary = meta.get(S.METADATA_RUN_SUMMARY, {}).get("json")
    if summary is not None:
        check_summary(summary, path)
    return lineage, summary, meta


def read_lineage(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The lineage record of a run file, checked (``check_lineage``); ``InputError`` when the file is not a run."""
    path = Path(path)
    with McapFile(path, what="run file") as mcap:
        return run_records(mcap, path)[0]


def _not_a_run(path: Path) -> dict[str, Any]:
    raise InputError(f"not a handreplay run (no {S.METADATA_RUN} metadata record)", path)


def _parse_run_metadata(mcap: McapFile, path: Path) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name, values in mcap.metadata():
        record: dict[str, Any] = {}
        for key, value in values.items():
            if key in ("lineage", "json"):
                record[key] = json_limits.loads(value, f"metadata record {name[:80]}: {key}", path)
            else:
                record[key] = value
        out[name] = record
    return out


_RUN_MESSAGES = {topic: MESSAGE_TYPES[spec.schema] for topic, spec in S.RUN_TOPICS.items()}


def read_run(path: str | os.PathLike[str]) -> Run:
    """Load a run's estimates and decisions.

    Parameters
    ----------
    path : path
        A run file written by ``replay run`` (schemas/RUNS.md).

    Returns
    -------
    Run
        Per frame: estimated pose, joints and keypoints, hidden keypoints, model decisions
        with their evidence and compute times; plus the lineage and summary.

    Raises
    ------
    InputError
        Naming the file when it is not a valid run.
    """
    path = Path(path)
    with McapFile(path, what="run file") as mcap:
        lineage, summary, _ = run_records(mcap, path)
        channels = topics_of(mcap.summary, path)
        check_topics(channels, S.RUN_TOPICS, path, required=(S.TOPIC_RUN_ESTIMATE, S.TOPIC_RUN_DECISION))
        wanted = (S.TOPIC_RUN_ESTIMATE, S.TOPIC_RUN_DECISION, S.TOPIC_RUN_SHAPE, S.TOPIC_RUN_RECOVERY,
                  S.TOPIC_RUN_SMOOTHED, S.TOPIC_CALIBRATION, S.TOPIC_RUN_SCALARS)
        ids = {channels[t][0].id: t for t in wanted if t in channels}
        estimates: list[pb.TrackerEstimate] = []
        decisions: list[pb.SwitchDecision] = []
        shapes: list[RunShapeRecord] = []
        recoveries: list[RunRecoveryRecord] = []
        smoothed: list[pb.TrackerEstimate] = []
        scalars: list[pb.RunScalars] = []
        calibration: CameraCalibration | None = None
        try:
            for message in mcap.messages(ids):
                topic = ids[message.channel_id]
                if topic == S.TOPIC_RUN_SCALARS:
                    scalars.append(pb.RunScalars.FromString(message.data))
                elif topic == S.TOPIC_CALIBRATION:
                    calibration = CameraCalibration.FromString(message.data)
                elif topic == S.TOPIC_RUN_SMOOTHED:
                    smoothed.append(pb.TrackerEstimate.FromString(message.data))
                elif topic == S.TOPIC_RUN_ESTIMATE:
                    estimates.append(pb.TrackerEstimate.FromString(message.data))
                elif topic == S.TOPIC_RUN_DECISION:
                    decisions.append(pb.SwitchDecision.FromString(message.data))
                elif topic == S.TOPIC_RUN_SHAPE:
                    shapes.append(_shape_record(pb.RunShape.FromString(message.data)))
                else:
                    recoveries.append(_recovery_record(pb.TrackRecovery.FromString(message.data)))
        except (DecodeError, ValueError) as error:  # ValueError: a shape that is no HandShape
            raise DamagedFileError(f"a run message does not decode ({error})", path) from None
    for topic, messages in ((S.TOPIC_RUN_ESTIMATE, estimates), (S.TOPIC_RUN_DECISION, decisions),
                            (S.TOPIC_RUN_SMOOTHED, smoothed), (S.TOPIC_RUN_SHAPE, shapes),
                            (S.TOPIC_RUN_RECOVERY, recoveries), (S.TOPIC_RUN_SCALARS, scalars)):
        _check_frames([m.frame for m in messages], topic, lineage, path)
    # A run salvaged after a crash may end between a frame's estimate and its decision:
    # keep the frames that have both.
    both = {m.frame for m in estimates} & {m.frame for m in decisions}
    if not both:
        raise InputError(f"no frame with both an estimate and a decision ({len(estimates)} estimates, "
                         f"{len(decisions)} decisions)", path)
    estimates = sorted((m for m in estimates if m.frame in both), key=lambda m: m.frame)
    decisions = sorted((m for m in decisions if m.frame in both), key=lambda m: m.frame)
    model_names = tuple(decisions[0].models)
    M = len(model_names)
    if len(set(model_names)) != M:
        raise InputError(f"not a valid run: its decisions name a model twice ({', '.join(model_names)[:80]})", path)
    other = next((d for d in decisions if tuple(d.models) != model_names), None)
    if other is not None:
        raise InputError(f"not a valid run: frame {other.frame}'s decision is over models "
                         f"{', '.join(other.models)[:80]}, frame {decisions[0].frame}'s over {', '.join(model_names)[:80]}",
                         path)
    try:
        for e, d in zip(estimates, decisions):
            _check_estimate(e, d, path)
        return Run(
            path=path, lineage=lineage, summary=summary or {}, model_names=model_names,
            frames=np.array([m.frame for m in estimates], dtype=np.int64),
            timestamps_ns=np.array([m.timestamp_ns for m in estimates], dtype=np.int64),
            poses=_stack([decode_array(m.pose) for m in estimates], (27,)),
            joints=_stack([decode_array(m.joints) for m in estimates], (21, 3)),
            keypoints=_stack([decode_array(m.keypoints) for m in estimates], (21, 2)),
            hidden=_stack([decode_array(m.hidden) for m in estimates], (21,)).astype(bool),
            models=[m.model for m in estimates],
            phases=np.array([m.phase for m in estimates]),
            decisions=[d.model for d in decisions],
            reasons=[d.reason for d in decisions],
            log_evidence=_stack([decode_array(d.log_evidence) for d in decisions], (M,)),
            posterior=_stack([decode_array(d.posterior) for d in decisions], (M,)),
            compute_seconds=np.array([m.compute_seconds for m in estimates]),
            shapes=sorted(shapes, key=lambda r: r.frame),
            recoveries=sorted(recoveries, key=lambda r: r.frame),
            smoothed=_smoothed(smoothed, [m.frame for m in estimates], path),
            latents=_padded([decode_array(m.latent) for m in estimates]),
            camera=None if calibration is None else _camera(calibration, path),
            scalars=_scalar_series(scalars, [m.frame for m in estimates]),
        )
    except ValueError as error:  # decode_array's and _stack's: an array of the wrong size or dtype
        raise InputError(f"not a valid run ({error})", path) from None


def check_finite_run(run: Run, which: str = "filtered") -> None:
    """``InputError`` naming the run file when an estimate in it is NaN or infinite: such a run is refused,
    not scored (its errors would be NaN, or an SVD would not converge). ``replay run`` never writes one."""
    for name in ("poses", "joints", "keypoints"):
        values = getattr(run, name)
        bad = ~np.isfinite(values).reshape(len(values), -1).all(axis=1)
        if bad.any():
            j = int(np.argmax(bad))
            raise InputError(f"run holds non-finite {which} estimates ({name} of {int(bad.sum())} of {len(bad)} "
                             f"frames, first frame {int(run.frames[j])}): refused; rerun it with this code, which "
                             "refuses to write such runs", run.path)


MAX_MAGNITUDE = 1e100
"""Largest absolute value of an estimate's pose, joints or keypoints a run holds: far beyond any hand's (metres,
radians, pixels), and small enough that sums of squares stay finite (joints of 1e300 m made `replay diff`'s
distances infinite). ``RunWriter.add`` refuses to write beyond it, and every reader refuses to read beyond it."""


def _beyond(frame: int, arrays: Mapping[str, np.ndarray]) -> str | None:
    """What is wrong with one frame's estimate arrays (NaN, infinite, or beyond ``MAX_MAGNITUDE``), or None."""
    for name, values in arrays.items():
        if not (np.abs(values) <= MAX_MAGNITUDE).all():
            kind = "non-finite values (NaN or infinite)" if not np.isfinite(values).all() else \
                f"values beyond +-{MAX_MAGNITUDE:g}"
            return f"frame {frame}'s estimate holds {kind} in its {name}"
    return None


_ESTIMATE_DTYPES = {"pose": "<f8", "joints": "<f8", "keypoints": "<f8", "latent": "<f8", "hidden": "|b1"}
"""The dtype of each array of a ``/run/estimate`` message, as ``RunWriter.add`` writes them."""


def _check_estimate(e: pb.TrackerEstimate, d: pb.SwitchDecision, path: Path) -> None:
    """A run's estimate and decision of one frame hold what ``RunWriter.add`` writes: arrays of its dtypes,
    finite poses, joints and keypoints, a model of the run's, a phase that is NaN or in [0, 1]. A crafted run
    that holds anything else is refused, not drawn or scored (issue 23)."""
    where = f"not a valid run: frame {e.frame}'s estimate"
    for name, dtype in _ESTIMATE_DTYPES.items():
        if getattr(e, name).dtype != dtype:
            raise InputError(f"{where} has {name} of dtype {getattr(e, name).dtype[:12]!r}, not {dtype} "
                             "(schemas/RUNS.md)", path)
    problem = _beyond(e.frame, {name: decode_array(getattr(e, name), copy=False)
                                for name in ("pose", "joints", "keypoints")})
    if problem is not None:
        raise InputError(f"not a valid run: {problem}: refused; replay run never writes one", path)
    for name, value in (("estimate", e.model), ("decision", d.model)):
        if value not in d.models:
            raise InputError(f"not a valid run: frame {e.frame}'s {name} names model {value[:40]!r}, not one of the "
                             f"run's ({', '.join(d.models)[:80]})", path)
    if not (math.isnan(e.phase) or 0.0 <= e.phase <= 1.0):
        raise InputError(f"{where} has phase {e.phase:g}, neither NaN nor in [0, 1]", path)


def _check_frames(frames: list[int], topic: str, lineage: Mapping[str, Any], path: Path) -> None:
    """A topic of a run holds at most one message per frame, each inside the lineage's frame range."""
    first, stop = lineage["frames"]
    seen: set[int] = set()
    for frame in frames:
        if frame in seen:
            raise InputError(f"not a valid run: topic {topic} has two messages for frame {frame} "
                             "(duplicated or merged)", path)
        if not first <= frame < max(stop, first + 1):
            raise InputError(f"not a valid run: topic {topic} has a message for frame {frame}, outside the "
                             f"lineage's frames {first}:{stop}", path)
        seen.add(frame)


def _smoothed(messages: list[pb.TrackerEstimate], frames: list[int], path: Path) -> SmoothedRun | None:
    """The smoothed estimates on the run's frames; a run salvaged before its backward pass has none."""
    if not messages:
        return None
    by_frame = {m.frame: m for m in messages}
    if any(f not in by_frame for f in frames):
        return None  # incomplete (a killed run): the filtered estimates are still there
    chosen = [by_frame[f] for f in frames]
    return SmoothedRun(poses=_stack([decode_array(m.pose) for m in chosen], (27,)),
                       joints=_stack([decode_array(m.joints) for m in chosen], (21, 3)),
                       keypoints=_stack([decode_array(m.keypoints) for m in chosen], (21, 2)))


def _padded(arrays: list[np.ndarray]) -> np.ndarray:
    """(T, Q) from T vectors of up to Q values, NaN after each one's end; ``ValueError`` for one that is not 1-D."""
    for i, array in enumerate(arrays):
        if array.ndim != 1:
            raise ValueError(f"frame {i} has a latent of shape {array.shape}, expected a vector")
    out = np.full((len(arrays), max((a.size for a in arrays), default=0)), np.nan)
    for i, array in enumerate(arrays):
        out[i, :array.size] = array
    return out


def _camera(calibration: CameraCalibration, path: Path) -> Camera:
    """The run's ``/camera/calibration`` as a ``Camera``, checked as a recording's is."""
    K = list(calibration.K)
    if len(K) != 9:
        raise InputError(f"not a valid run: topic {S.TOPIC_CALIBRATION} has no 3 x 3 K", path)
    check_calibration(calibration, path)
    return Camera(fx=K[0], fy=K[4], cx=K[2], cy=K[5], width=int(calibration.width), height=int(calibration.height))


def _scalar_series(messages: list[pb.RunScalars], frames: list[int]) -> RunScalarSeries | None:
    """``/run/scalars``' optional fields on the run's frames, NaN where a frame lacks one."""
    if not messages:
        return None
    row = {f: i for i, f in enumerate(frames)}
    names = ("error_mm", "wrist_aligned_error_mm", "pixel_error", "ess")
    values = {name: np.full(len(frames), np.nan) for name in names}
    for m in messages:
        i = row.get(m.frame)
        if i is None:
            continue  # a salvaged run's last frame without its decision
        for name in names:
            if m.HasField(name):
                values[name][i] = getattr(m, name)
    return RunScalarSeries(**values)


def _stack(arrays: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    """(T, *shape) from T arrays that must each have ``shape``; ``ValueError`` naming the first that does not."""
    for i, array in enumerate(arrays):
        if array.shape != shape:
            raise ValueError(f"frame {i} has an array of shape {array.shape}, expected {shape}")
    return np.stack(arrays).reshape(len(arrays), *shape)


@dataclass(frozen=True)
class RunFrame:
    """One frame of a run file as the tracker reported it: what ``RunWriter.add`` stored."""

    frame: int
    timestamp_ns: int
    estimate: Estimate
    """With its decision, and its particle cloud (pf) or per-model fits (lm) where the file keeps them."""
    hidden: np.ndarray
    compute_seconds: float


def is_run_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` holds a run's lineage record (a quick look without the CRC pass; a file that
    cannot be read counts as "no", and the recording reader then says what is wrong with it)."""
    try:
        with McapFile(path, validate_crcs=False, what="run file") as mcap:
            return any(name == S.METADATA_RUN for name, _ in mcap.metadata())
    except InputError:
        return False


def iter_run_frames(path: str | os.PathLike[str]) -> Iterator[RunFrame]:
    """Every frame of a run with its full tracker state, in frame order, one chunk in memory.

    Frames that lack an estimate or a decision (the end of a salvaged run) are left out."""
    path = Path(path)
    topics = (S.TOPIC_RUN_ESTIMATE, S.TOPIC_RUN_DECISION, S.TOPIC_RUN_PARTICLES, S.TOPIC_RUN_FITS, S.TOPIC_RUN_SHAPE,
              S.TOPIC_RUN_RECOVERY)
    with McapFile(path, what="run file") as mcap:
        run_records(mcap, path)
        channels = topics_of(mcap.summary, path)
        check_topics(channels, S.RUN_TOPICS, path, required=(S.TOPIC_RUN_ESTIMATE, S.TOPIC_RUN_DECISION))
        ids = {channels[t][0].id: t for t in topics if t in channels}
        pending: dict[str, Any] = {}
        last = -1
        # A frame's messages share one log time, and the layer yields them in log-time order.
        for message in mcap.messages(ids):
            topic = ids[message.channel_id]
            try:
                decoded = _RUN_MESSAGES[topic].FromString(message.data)
            except DecodeError as error:
                raise DamagedFileError(f"a run message does not decode ({error})", path) from None
            if pending and decoded.frame != next(iter(pending.values())).frame:
                if decoded.frame < last:
                    raise InputError(f"not a valid run: topic {topic} has frame {decoded.frame} after frame {last}",
                                     path)
                if (frame := _run_frame(pending, path)) is not None:
                    yield frame
                pending = {}
            if topic in pending:
                raise InputError(f"not a valid run: topic {topic} has two messages for frame {decoded.frame} "
                                 "(duplicated or merged)", path)
            pending[topic] = decoded
            last = decoded.frame
        if pending and (frame := _run_frame(pending, path)) is not None:
            yield frame


def _run_frame(messages: dict[str, Any], path: Path) -> RunFrame | None:
    e, d = messages.get(S.TOPIC_RUN_ESTIMATE), messages.get(S.TOPIC_RUN_DECISION)
    if e is None or d is None:
        return None
    try:
        _check_estimate(e, d, path)
        names = list(d.models)
        decision = Decision(model=d.model, previous=d.previous, reason=d.reason,
                            log_evidence=dict(zip(names, decode_array(d.log_evidence).tolist(), strict=True)),
                            posterior=dict(zip(names, decode_array(d.posterior).tolist(), strict=True)))
        particles = fits = None
        if (pc := messages.get(S.TOPIC_RUN_PARTICLES)) is not None:
            n = int(decode_array(pc.weights).size)
            selected = pc.HasField("indices")
            particles = ParticleCloud(
                poses=decode_array(pc.poses).reshape(n, -1), weights=decode_array(pc.weights),
                model_ids=decode_array(pc.model_ids).astype(np.int64), phases=decode_array(pc.phases),
                latents=decode_array(pc.latents).reshape(n, -1), ess=pc.ess, resampled=pc.resampled,
                n_particles=int(pc.n_particles) if selected else None,
                indices=decode_array(pc.indices).astype(np.int64) if selected else None,
                model_mass=decode_array(pc.model_mass) if pc.HasField("model_mass") else None,
                model_count=decode_array(pc.model_count).astype(np.int64) if pc.HasField("model_count") else None)
        if (mf := messages.get(S.TOPIC_RUN_FITS)) is not None:
            fits = {f.model: ModelFit(pose=decode_array(f.pose), cost=f.cost, data_cost=f.data_cost, phase=f.phase,
                                      latent=decode_array(f.latent), iterations=f.iterations) for f in mf.fits}
        change = recovery = None
        if (rs := messages.get(S.TOPIC_RUN_SHAPE)) is not None:
            record = _shape_record(rs)
            change = ShapeChange(shape=record.shape, source=record.source,
                                 coordinates=record.coordinates if record.coordinates.size else None,
                                 frames=record.frames, pixel_error=rs.pixel_error,
                                 start_pixel_error=rs.start_pixel_error,
                                 posterior_std_ratio=decode_array(rs.posterior_std_ratio))
        if (rc := messages.get(S.TOPIC_RUN_RECOVERY)) is not None:
            recovery = Recovery(reason=rc.reason, pose=decode_array(rc.pose), previous_pose=decode_array(rc.previous_pose),
                                cost_before=rc.cost_before, cost_after=rc.cost_after,
                                pixel_error_before=rc.pixel_error_before, pixel_error_after=rc.pixel_error_after,
                                hypotheses=rc.hypotheses)
        estimate = Estimate(pose=decode_array(e.pose).reshape(27), joints=decode_array(e.joints).reshape(21, 3),
                            keypoints=decode_array(e.keypoints).reshape(21, 2), model=e.model, phase=e.phase,
                            latent=decode_array(e.latent), decision=decision, particles=particles, fits=fits,
                            shape_change=change, recovery=recovery)
        return RunFrame(frame=e.frame, timestamp_ns=e.timestamp_ns, estimate=estimate,
                        hidden=decode_array(e.hidden).reshape(21).astype(bool), compute_seconds=e.compute_seconds)
    except (ValueError, TypeError) as error:
        raise InputError(f"corrupt run file (frame {e.frame}: {error})", path) from None


def _shape_record(msg: pb.RunShape) -> RunShapeRecord:
    shape = HandShape.from_arrays({entry.name: decode_array(entry.array) for entry in msg.shape.arrays})
    return RunShapeRecord(frame=int(msg.frame), source=msg.source, shape=shape, hand_length=float(msg.hand_length),
                          coordinates=decode_array(msg.coordinates), frames=int(msg.frames))


def _recovery_record(msg: pb.TrackRecovery) -> RunRecoveryRecord:
    return RunRecoveryRecord(frame=int(msg.frame), reason=msg.reason, pose=decode_array(msg.pose),
                             previous_pose=decode_array(msg.previous_pose),
                             pixel_error_before=float(msg.pixel_error_before),
                             pixel_error_after=float(msg.pixel_error_after))


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN: summaries store None where a figure does not exist."""
    return None if value is None or not math.isfinite(value) else float(value)
