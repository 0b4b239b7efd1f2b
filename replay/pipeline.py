"""The run API: what ``replay run``, ``replay sweep``, ``experiments/report.py`` and the benchmarks call.

A run is described by a frozen :class:`RunSpec` (the recording, the tracker and its
settings, the priors, the occlusion, the seed, the frames and the outputs). ``prepare(spec)``
opens the recording (one pass that checks its CRCs and hashes it), loads the priors, builds
the tracker, the occlusion mask and the lineage with its run id, and checks the outputs;
``execute(prepared)`` tracks and writes the run file (and the Rerun log), returning the
run's :class:`~handreplay.replay.runner.Summary`. ``run(spec)`` does both::

    from handreplay.replay.pipeline import RunSpec, run
    summary = run(RunSpec("recordings/demo.mcap", tracker="lm", rerun="none"))

Everything is deterministic from ``spec.seed`` (``replay.runner``), so one spec gives one
run file, byte for byte, when ``timings=False``. Adding an option: docs/API.md.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.atomic import OutputGroup, atomic_path, check_output
from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.common.inputs import check_regular
from handreplay.common.pacing import Pacer
from handreplay.common.provenance import code_version
from handreplay.formats.bundled import DEFAULT_PRIORS, DEMO_RECORDING, bundled_file
from handreplay.formats.calibration_file import load_calibration
from handreplay.formats.priors_file import Priors, load_priors, save_priors
from handreplay.formats.recording import HAND_SHAPE_DEFAULT, HAND_SHAPE_TRUTH, shape_is_ground_truth, wrist_is_measured
from handreplay.formats.recording_io import Frame, RecordingReader
from handreplay.formats.shape_file import BUNDLED_SHAPE_MODEL, ShapeModelFile, load_shape_model
from handreplay.recorder.dataset import check_membership
from handreplay.replay.defaults import DEFAULT_COMPONENTS, KEPT_PARTICLES, KEPT_PER_MODEL
from handreplay.replay.realtime import RealtimeRunFileSink, paced_frames, realtime_note
from handreplay.replay.run_lineage import run_lineage
from handreplay.replay.runner import (
    Summary,
    calibrated_frames,
    check_seed,
    corrupted_frames,
    corrupted_keypoints,
    corrupted_views,
    replay_frames,
    rngs,
    run_mask,
    run_masks,
    warm_up,
)
from handreplay.replay.sinks import BaseSink, RunFileSink, Sink, end_run
from handreplay.replay.smoothing_sink import SmoothingSink, SmoothSpec, parse_smooth
from handreplay.replay.training import TrainingSource, check_training_settings, train_priors
from handreplay.tracking.confidence_calibration import ConfidenceCalibration
from handreplay.tracking.corruption import CorruptionSpec, parse_corruption
from handreplay.tracking.finger_prior import FingerPrior
from handreplay.tracking.hand_model import HandShape, default_shape
from handreplay.tracking.occlusion import parse_occlusion
from handreplay.tracking.registry import DEFAULT_PARTICLES, describe, make_tracker
from handreplay.tracking.shape_model import ShapeModel
from handreplay.tracking.supervisor import SHAPE_SOURCES, Supervisor, supervise

BUNDLED_PRIORS = bundled_file(DEFAULT_PRIORS)
"""Priors trained on the bundled synthetic recordings (package data; None where this install lacks them)."""
BUNDLED_DEMO = bundled_file(DEMO_RECORDING)
"""The demo recording (package data): what a spec without a recording replays."""
LIVE_BLOCK_FRAMES = 8
"""Frames per Rerun batch when streaming to a viewer: small, so the viewer keeps up with the run."""
VIEWER_TIMEOUT_S = 10.0
"""Most seconds to wait for a viewer (``--spawn``, ``--connect``) to take the last data: a viewer that
never answers (nothing listening, no display) must not keep the run file from being written."""
FILE_BLOCK_FRAMES = 256
"""Frames per Rerun batch when writing an .rrd file."""
RERUN_MODES = ("file", "spawn", "connect", "none")
"""``RunSpec.rerun``: write an .rrd file, stream to a new or a running viewer, or no Rerun output."""


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines one run of a tracker over a recording, and where its outputs go.

    Parameters
    ----------
    recording : path, optional
        The input recording (.mcap); default: the bundled demo recording.
    tracker : str
        One of ``TRACKERS`` (``pf``, ``lm``, ``pf-free``, ``lm-free``, or a variant of ``tracking.registry.VARIANTS``).
    priors : path, optional
        Action priors (.npz) for ``pf`` and ``lm``; default: the bundled ``recordings/priors.npz``.
        Ignored (with a note) by the ``-free`` trackers.
    particles : int
        Particles of ``pf`` and ``pf-free``.
    seed : int
        Seed of every random draw (tracker, occlusion and corruption draw from independent streams).
    occlusion : str
        Occlusion spec of ``tracking/occlusion.py`` (e.g. ``"drop=0.4,burst=8"``).
    corruption : str
        Detector error model of ``tracking/corruption.py`` (docs/DETECTORS.md, e.g.
        ``"outliers=0.05:30-80,swap=0.1"``): the keypoints the tracker sees are the recording's with a
        detector's errors, drawn from the seed; the occlusion hides keypoints on top. ``"none"``: as recorded.
    confidence_calibration : path, optional
        A confidence-calibration file (``replay calibrate``, ``formats/calibration_file.py``): every keypoint's
        confidence (after the corruption) is replaced by its calibrated inlier probability before the outlier
        gate and the tracker see it (docs/DETECTORS.md). None: the confidences as given.
    frames : str, optional
        ``"A:B"``: replay frames A..B-1 only (either side may be left out).
    out : path, optional
        Run file to write; default ``RECORDING-TRACKER.run.mcap`` in the current directory.
    runs_dir : path, optional
        Instead of ``out``: write the run to ``runs_dir/<run_id>.mcap`` (what sweeps do).
    rerun : str
        ``"file"`` (an .rrd file, ``rrd`` or beside the run file), ``"spawn"`` (a new viewer),
        ``"connect"`` (the viewer at ``connect``) or ``"none"``.
    rrd : path, optional
        The .rrd file for ``rerun="file"``.
    connect : str, optional
        The viewer's URL for ``rerun="connect"`` (e.g. ``rerun+http://127.0.0.1:9876/proxy``).
    save_particles : bool
        Store the particle clouds in the run file (pf trackers).
    kept_particles : int, optional
        Keep the ``kept_particles`` heaviest particles of each frame's cloud (at least
        ``KEPT_PER_MODEL`` of each model that has particles) in the run file and the Rerun log;
        ``None``: the whole cloud (``--full-particles``). See ``schemas/RUNS.md``.
    timings : bool
        Record compute times; ``False`` records 0 so identical runs give identical bytes.
    foxglove : bool
        Also write the Foxglove views into the run file (``/tf``, ``/run/scene``, ``/run/keypoints/annotations``,
        ``/run/scalars``; ``replay/run_foxglove.py``).
    scene_particles : int
        Draw the K heaviest particles as skeletons in ``/run/scene`` (0: estimate and ground truth only).
    shape : str, optional
        The hand shape the tracker uses: ``"recording"`` (the recording's ``/hand/shape``), ``"default"``
        (the default adult hand) or ``"estimate"`` (from the keypoints, ``tracking/shape_fit.py``);
        None: ``"recording"`` where the recording's shape is ground truth, else ``"estimate"``
        (schemas/TOPICS.md says how a recording tells).
    shape_model : path, optional
        The shape model (.npz, ``replay train-shape``) for ``shape="estimate"``; default: the bundled one.
    hand_length : float, optional
        The hand's length in metres (wrist to middle fingertip), when known: one camera cannot see it,
        so an estimated shape otherwise takes the shape model's prior median.
    recovery : bool
        Detect lost tracks and re-initialise them from the current frame (``tracking/track_recovery.py``).
    outliers : bool
        Gate each frame's keypoints against the last estimate with a per-keypoint outlier process
        (``tracking/outliers.py``): a keypoint far from where the hand's motion takes it counts little.
    smooth : str, optional
        Also write a smoothed estimate of every frame (``/run/smoothed``; ``replay/smoothing_sink.py``):
        ``"interval"`` (fixed-interval Rauch-Tung-Striebel, every frame from the whole run) or
        ``"lag=N"`` (fixed-lag: frame t from frames up to t + N). Needs a tracker that filters
        under the learnt prior (``pf``, ``lm`` and their variants but ``-thesis``).
    cameras : int, optional
        How many of the recording's cameras the tracker fuses: the first N (camera 0 first); None: all of
        them. 1 tracks camera 0 alone, exactly as a one-camera recording is tracked.
    realtime : bool
        Replay at the recording's own rate, dropping the frames the tracker falls behind on, as a live
        camera would (``replay/realtime.py``): not reproducible, which frames drop depends on the machine.
    force : bool
        Replace existing outputs (inputs are never replaced).
    """

    recording: Path | None = None
    tracker: str = "pf"
    priors: Path | None = None
    particles: int = DEFAULT_PARTICLES
    seed: int = 0
    occlusion: str = "none"
    corruption: str = "none"
    confidence_calibration: Path | None = None
    frames: str | None = None
    out: Path | None = None
    runs_dir: Path | None = None
    rerun: str = "file"
    rrd: Path | None = None
    connect: str | None = None
    save_particles: bool = True
    kept_particles: int | None = KEPT_PARTICLES
    timings: bool = True
    foxglove: bool = True
    scene_particles: int = 0
    shape: str | None = None
    shape_model: Path | None = None
    hand_length: float | None = None
    recovery: bool = True
    outliers: bool = True
    smooth: str | None = None
    realtime: bool = False
    force: bool = False
    cameras: int | None = None

    def __post_init__(self) -> None:
        for name in ("recording", "priors", "out", "runs_dir", "rrd", "shape_model", "confidence_calibration"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                object.__setattr__(self, name, Path(value))


@dataclass
class Prepared:
    """A run ready to execute: the open recording, the tracker, the mask and the lineage.

    Use as a context manager (or call ``close``) when not handing it to ``execute``, which
    closes it.
    """

    spec: RunSpec
    reader: RecordingReader
    priors_path: Path | None
    tracker: Supervisor
    """The tracker as a run drives it: shape estimation and lost-track recovery around ``make_tracker``'s."""
    mask: np.ndarray
    """(n_frames, 21) bool: keypoints the occlusion spec hides."""
    frame_range: tuple[int, int]
    lineage: dict[str, Any]
    """The run's lineage record (schemas/RUNS.md), ``run_id`` included."""
    out: Path
    rrd: Path | None
    inputs: list[Path]
    """Files the run reads: never outputs, whatever ``force`` says."""
    smooth: SmoothSpec | None = None
    """The smoothing (``RunSpec.smooth`` parsed), None without."""
    notes: list[str] = field(default_factory=list)
    """Warnings for the user (a changed dataset member, an ignored option, a viewer that went away)."""
    corruption: CorruptionSpec | None = None
    """``RunSpec.corruption`` parsed; None for a clean run."""
    compile_seconds: float | None = None
    """Seconds the kernels took to compile before the run (``compile``); None until then."""
    view_masks: np.ndarray | None = None
    """(n_cameras - 1, n_frames, 21) bool: what the occlusion hides in the further cameras the tracker fuses;
    None when it tracks camera 0 alone."""
    calibration: ConfidenceCalibration | None = None
    """The confidence calibration (``RunSpec.confidence_calibration`` loaded); None without."""
    _keypoints: tuple[np.ndarray | None, np.ndarray | None] | None = field(default=None, init=False, repr=False)
    _views: list[np.ndarray] | None = field(default=None, init=False, repr=False)

    @property
    def run_id(self) -> str:
        return str(self.lineage["run_id"])

    @property
    def corrupted(self) -> np.ndarray | None:
        """(n_frames, 21, 3): the keypoints the tracker sees under ``RunSpec.corruption`` (the whole recording's,
        in the stored dtype); None for a clean run. Drawn on first use, not in ``prepare``: a sweep prepares a
        run to learn its id, and a reused run never needs them."""
        return self._corruption_drawn()[1]

    @property
    def clean_keypoints(self) -> np.ndarray | None:
        """(n_frames, 21, 3): the recording's own keypoints, where ``corrupted`` replaces them."""
        return self._corruption_drawn()[0]

    @property
    def corrupted_views(self) -> list[np.ndarray]:
        """The further cameras the tracker fuses (``view_masks``), each (n_frames, 21, 3) under
        ``RunSpec.corruption``, camera by camera; empty for a clean run or one that tracks camera 0 alone."""
        if self._views is None:
            fused = 0 if self.view_masks is None else len(self.view_masks)
            self._views = ([] if self.corruption is None or not fused
                           else corrupted_views(self.reader, self.corruption, self.spec.seed, fused))
        return self._views

    def _corruption_drawn(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        if self._keypoints is None:
            self._keypoints = ((None, None) if self.corruption is None
                               else corrupted_keypoints(self.reader, self.corruption, self.spec.seed))
        return self._keypoints

    def compile(self, *, announce: Callable[[str], None] | None = None) -> float:
        """Compile the tracker's kernels now (``runner.warm_up``), so that no frame's time includes it;
        ``announce`` gets one line before a compile starts. ``execute`` does it when nobody did before.
        Returns the seconds spent compiling (0 when every kernel came from numba's disk cache)."""
        if self.compile_seconds is None:
            self.compile_seconds = warm_up(self.tracker, self.reader.camera, announce=announce)
        return self.compile_seconds

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> Prepared:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_checked(path: Path) -> tuple[RecordingReader, str]:
    """The recording opened with its CRCs checked, and the sha256 of its bytes: one pass over the file
    (``RecordingReader(path, sha256=True)``), so a run reads it twice in all (this pass and the frames)."""
    reader = RecordingReader(path, sha256=True)
    assert reader.sha256 is not None
    return reader, reader.sha256


def parse_frame_range(text: str | None, n_frames: int, path: Path) -> tuple[int, int]:
    """``"A:B"`` as [start, stop) within a recording of ``n_frames`` frames; ``InputError`` otherwise."""
    if text is None:
        return 0, n_frames
    a, sep, b = text.partition(":")
    try:
        start = int(a) if a.strip() else 0
        stop = int(b) if b.strip() else n_frames
    except ValueError:
        raise InputError(f"--frames {text!r} is not A:B") from None
    if not sep or not 0 <= start < stop <= n_frames:
        raise InputError(f"--frames {text!r} must be A:B with 0 <= A < B <= {n_frames} (frames in the recording)", path)
    return start, stop


def priors_path_of(spec: RunSpec, notes: list[str] | None = None) -> Path | None:
    """The priors file a run uses: ``spec.priors``, else the bundled one; None for the ``-free`` trackers."""
    if not describe(spec.tracker).uses_priors:
        if spec.priors is not None and notes is not None:
            notes.append(f"note: {spec.tracker} uses no priors; --priors is ignored")
        return None
    if spec.priors is not None:
        return spec.priors
    if BUNDLED_PRIORS is not None:
        return BUNDLED_PRIORS
    raise InputError(f"tracker {spec.tracker} needs action priors: give --priors FILE.npz (make one with replay train)")


def recording_of(spec: RunSpec) -> Path:
    """The recording to replay: the one given, else the bundled demo."""
    if spec.recording is not None:
        return spec.recording
    if BUNDLED_DEMO is None:
        raise InputError("give a recording (.mcap): this install has no bundled demo recording")
    return BUNDLED_DEMO


MAX_PARTICLES = 100_000
"""Most particles a run may ask for: about 0.4 GB and half a second a frame (20 million did not
finish a frame in two minutes; a billion ran out of memory)."""

def fused_cameras(spec: RunSpec, reader: RecordingReader) -> int:
    """The cameras a run's tracker fuses (``RunSpec.cameras``); ``InputError`` beyond the recording's."""
    if spec.cameras is None:
        return int(reader.n_cameras)
    if not 1 <= spec.cameras <= reader.n_cameras:
        raise InputError(f"--cameras {spec.cameras}: the recording has {reader.n_cameras} camera(s)", spec.recording)
    return int(spec.cameras)


def check_spec(spec: RunSpec) -> None:
    """``InputError`` (one line) for settings of ``spec`` no run can have; ``replay sweep`` checks its grid here."""
    try:
        describe(spec.tracker)
    except ValueError as error:
        raise InputError(str(error)) from None
    if spec.particles < 1:
        raise InputError(f"--particles must be at least 1, got {spec.particles}")
    if spec.particles > MAX_PARTICLES:
        raise InputError(f"--particles must be at most {MAX_PARTICLES:,}, got {spec.particles:,} (memory and time per "
                         f"frame grow with the cloud: {MAX_PARTICLES:,} particles take about 0.4 GB and 0.5 s a frame)")
    if spec.kept_particles is not None and spec.kept_particles < 1:
        raise InputError(f"kept_particles must be at least 1 (None keeps the whole cloud), got {spec.kept_particles}")
    check_seed(spec.seed)
    if spec.shape is not None and spec.shape not in SHAPE_SOURCES:
        raise InputError(f"--shape must be one of {', '.join(SHAPE_SOURCES)}, got {spec.shape!r}")
    if spec.hand_length is not None and not 0.05 <= spec.hand_length <= 0.4:
        raise InputError(f"--hand-length must be a hand's length, 50 to 400 mm, got {1000 * spec.hand_length:g} mm")
    if spec.hand_length is not None and spec.shape not in (None, "estimate"):
        raise InputError("--hand-length sets the size of an estimated shape: it needs --shape estimate")
    if not 0 <= spec.scene_particles <= MAX_PARTICLES:
        raise InputError(f"--scene-particles must be 0 to {MAX_PARTICLES:,}, got {spec.scene_particles:,}")
    if spec.rerun not in RERUN_MODES:
        raise InputError(f"rerun must be one of {', '.join(RERUN_MODES)}, got {spec.rerun!r}")
    if spec.rerun == "connect" and not spec.connect:
        raise InputError("rerun='connect' needs the viewer's URL (--connect URL)")
    if spec.out is not None and spec.runs_dir is not None:
        raise InputError("give the run file or the runs folder, not both")


def _run_file(spec: RunSpec, run_id_: str | None) -> Path:
    if spec.runs_dir is not None:
        return spec.runs_dir / f"{run_id_}.mcap"
    out = spec.out or Path(f"{recording_of(spec).stem}-{spec.tracker}.run.mcap")
    if out.suffix != ".mcap":
        raise InputError("the run file must end in .mcap", out)
    return out


def _rrd_file(spec: RunSpec, out: Path) -> Path | None:
    if spec.rerun != "file":
        return None
    rrd = spec.rrd or out.with_name(out.name.removesuffix(".mcap") + ".rrd")
    if rrd.suffix != ".rrd":
        raise InputError("the Rerun file must end in .rrd", rrd)
    return rrd


def _check_outputs(spec: RunSpec, out: Path, rrd: Path | None, inputs: list[Path]) -> None:
    check_output(out, overwrite=spec.force, what="run file", inputs=inputs)
    if rrd is not None:
        if rrd.resolve() == out.resolve():
            raise InputError("the run file and the Rerun file must differ", rrd)
        check_output(rrd, overwrite=spec.force, what=".rrd file", inputs=inputs)


@dataclass(frozen=True)
class ShapeChoice:
    """The hand shape a run uses: where it comes from, the tracker's first shape, the shape-model file."""

    source: str
    initial: HandShape
    recording_shape: str
    """What the recording's own shape is: ``ground-truth`` or ``default`` (schemas/TOPICS.md)."""
    file: ShapeModelFile | None = None
    """The shape model (for an estimated shape) and finger prior (for the recovery), when used."""
    path: Path | None = None
    sha256: str | None = None
    hand_length: float | None = None

    @property
    def model(self) -> ShapeModel | None:
        return self.file.model if self.file is not None and self.source == "estimate" else None

    @property
    def finger_prior(self) -> FingerPrior | None:
        return self.file.finger_prior if self.file is not None else None

    def lineage(self) -> dict[str, Any]:
        model = {"path": str(self.path), "sha256": self.sha256} if self.path else None
        return {"source": self.source, "recording_shape": self.recording_shape, "model": model,
                "hand_length_m": self.hand_length}


def shape_of(spec: RunSpec, reader: RecordingReader, model_file: ShapeModelFile | None = None) -> ShapeChoice:
    """The shape ``spec`` asks for on the recording of ``reader`` (``RunSpec.shape``); ``model_file``: the
    shape-model file already loaded from ``spec.shape_model`` (a sweep loads it once). The file is used for
    an estimated shape and, by the recovery, for its finger prior; a run that needs neither reads none."""
    truth = shape_is_ground_truth(reader.info, reader.shape)
    kind = HAND_SHAPE_TRUTH if truth else HAND_SHAPE_DEFAULT
    source = spec.shape or ("recording" if truth else "estimate")
    initial = reader.shape if source == "recording" else default_shape()
    path = spec.shape_model or BUNDLED_SHAPE_MODEL
    if source != "estimate" and not spec.recovery:
        return ShapeChoice(source, initial, kind)
    if path is None:
        if source == "estimate":
            raise InputError("estimating the hand shape needs a shape model: give --shape-model FILE.npz (make one "
                             "with replay train-shape) or --shape recording|default")
        return ShapeChoice(source, initial, kind)  # recovery without the finger prior
    if model_file is None:
        model_file = load_shape_model(path)
    if source == "estimate":
        initial = model_file.model.mean_shape()
    return ShapeChoice(source, initial, kind, model_file, path, sha256_file(path),
                       spec.hand_length if source == "estimate" else None)


def prepare(spec: RunSpec, *, priors: Priors | None = None, shape_model: ShapeModelFile | None = None) -> Prepared:
    """Check ``spec``, open its recording (CRCs checked, hashed) and set up the run.

    Parameters
    ----------
    spec : RunSpec
        The run.
    priors : Priors, optional
        The priors already loaded from the spec's priors file (a sweep loads each file once).
    shape_model : ShapeModelFile, optional
        The shape model already loaded from the spec's shape-model file (likewise).

    Returns
    -------
    Prepared
        The open recording, tracker, occlusion mask, frame range, lineage (with the run id)
        and output paths; hand it to ``execute``.

    Raises
    ------
    InputError
        For anything wrong with the spec, the recording, the priors or the outputs (one line).
    """
    recording = recording_of(spec)
    spec = replace(spec, recording=recording)
    check_spec(spec)
    try:
        occlusion = parse_occlusion(spec.occlusion)
    except ValueError as error:
        raise InputError(f"--occlude: {error}") from None
    try:
        corruption = parse_corruption(spec.corruption)
    except ValueError as error:
        raise InputError(f"--corrupt: {error}") from None
    notes: list[str] = []
    priors_path = priors_path_of(spec, notes)
    # Inputs are never outputs, whatever force says: the recording, the priors and the shape model in use.
    inputs = [recording] + ([priors_path] if priors_path else []) + ([spec.shape_model] if spec.shape_model else [])
    inputs += [spec.confidence_calibration] if spec.confidence_calibration else []
    if spec.runs_dir is None:  # known before reading anything: refuse a bad output first
        out = _run_file(spec, None)
        rrd = _rrd_file(spec, out)
        _check_outputs(spec, out, rrd, inputs)
    if priors_path is not None and priors is None:
        priors = load_priors(priors_path)
    calibration, calibration_lineage = None, None
    if spec.confidence_calibration is not None:
        check_regular(spec.confidence_calibration, "confidence-calibration file")
        calibration = load_calibration(spec.confidence_calibration).calibration
        calibration_lineage = {"path": str(spec.confidence_calibration),
                               "sha256": sha256_file(spec.confidence_calibration)}
    reader, digest = open_checked(recording)
    try:
        frame_range = parse_frame_range(spec.frames, reader.n_frames, recording)
        tracker_rng, occlusion_rng = rngs(spec.seed)
        models = priors.models() if priors_path is not None and priors is not None else None
        pose_prior = priors.pose_prior() if priors_path is not None and priors is not None else None
        shape = shape_of(spec, reader, shape_model)
        try:
            inner = make_tracker(spec.tracker, reader.camera, shape.initial, models, tracker_rng,
                                 n_particles=spec.particles, pose_prior=pose_prior)
            fused = fused_cameras(spec, reader)
            tracker = supervise(inner, source=shape.source, model=shape.model, hand_length=spec.hand_length,
                                recovery=spec.recovery, finger_prior=shape.finger_prior, outliers=spec.outliers,
                                views=fused)
        except ValueError as error:
            raise InputError(str(error)) from None
        smooth = parse_smooth(spec.smooth)
        if smooth is not None and not describe(spec.tracker).can_smooth:
            raise InputError(f"--smooth needs a tracker that filters under the learnt prior (pf, lm and their "
                             f"variants but the -thesis ones), not {spec.tracker}")
        lineage = run_lineage(spec, reader, digest, priors_path, tracker.settings(), str(occlusion),
                              occlusion.to_dict(), frame_range, notes, shape=shape.lineage(), smooth=smooth,
                              corruption=None if corruption.empty else corruption,
                              confidence_calibration=calibration_lineage)
        if spec.realtime:  # recorded, outside the run id: the frames a realtime run drops are not a setting
            lineage["realtime"] = True
        view_masks = None
        if fused > 1:
            try:
                masks = run_masks(occlusion, reader.n_frames, fused, frame_range[0], occlusion_rng)
            except ValueError as error:
                raise InputError(f"--occlude: {error}") from None
            mask, view_masks = masks[0], masks[1:]
        else:
            mask = run_mask(occlusion, reader.n_frames, frame_range[0], occlusion_rng)
        if spec.runs_dir is not None:
            out = _run_file(spec, lineage["run_id"])
            rrd = _rrd_file(spec, out)
            _check_outputs(spec, out, rrd, inputs)
    except BaseException:
        reader.close()
        raise
    return Prepared(spec, reader, priors_path, tracker, mask, frame_range, lineage, out, rrd, inputs, smooth, notes,
                    None if corruption.empty else corruption, view_masks=view_masks, calibration=calibration)


def execute(prepared: Prepared, *, progress: Callable[[int], None] | None = None) -> Summary:
    """Track every frame of the prepared run and write its outputs; closes ``prepared``.

    Parameters
    ----------
    prepared : Prepared
        What ``prepare`` returned.
    progress : callable, optional
        Called with 1 after each frame (e.g. a tqdm bar's ``update``).

    Returns
    -------
    Summary
        The run's totals (frames, speed, switches, time per model, mean errors), also stored in
        the run file. Outputs are written atomically: an error leaves none half-written.
    """
    # imported here so that `import handreplay` does not load Rerun
    from handreplay.formats.run_file import open_run

    p, spec = prepared, prepared.spec
    compiled = p.compile()
    group = OutputGroup()  # the run file and its .rrd appear together or not at all
    with prepared, ExitStack() as stack:
        writer = stack.enter_context(open_run(
            p.out, lineage=p.lineage, camera=p.reader.camera, model_names=p.tracker.model_names,
            particles=describe(spec.tracker).has_particles and spec.save_particles,
            fits=describe(spec.tracker).has_fits, timings=spec.timings, overwrite=spec.force, inputs=p.inputs,
            views=spec.foxglove, group=group, smoothed=spec.smooth is not None,
            view_cameras=0 if p.view_masks is None else len(p.view_masks)))
        pacer: Pacer[Frame] | None = Pacer() if spec.realtime else None
        sinks: list[Sink] = [RunFileSink(writer, timings=spec.timings) if pacer is None else
                             RealtimeRunFileSink(writer, timings=spec.timings, pacer=pacer)]
        if spec.foxglove:
            from handreplay.replay.run_foxglove import FoxgloveViews

            sinks.append(FoxgloveViews(writer, timings=spec.timings, shape=p.reader.shape,
                                       scene_particles=spec.scene_particles))
        sinks += _rerun_sinks(p, stack, group)
        if p.smooth is not None:  # last: it feeds the smoothed frames to the sinks before it
            sinks.append(SmoothingSink(p.smooth, p.reader.camera, lambda: p.tracker.shape, tuple(sinks)))
        try:
            frames: Iterable[Frame] = p.reader.frames()
            if p.corrupted is not None:  # the tracker (and every sink) sees the detector's keypoints
                frames = corrupted_frames(frames, p.corrupted, p.corrupted_views)
            if p.calibration is not None:  # after the corruption: the detector's confidences, calibrated
                frames = calibrated_frames(frames, p.calibration)
            if pacer is not None:
                frames = paced_frames(frames, p.frame_range, pacer)
            summary = replay_frames(frames, p.tracker, p.mask, sinks, frame_range=p.frame_range,
                                    camera_project=p.reader.camera.project, progress=progress,
                                    kept_particles=(spec.kept_particles, KEPT_PER_MODEL),
                                    clean_keypoints=p.clean_keypoints, view_masks=p.view_masks,
                                    wrist_measured=wrist_is_measured(p.reader.info))
        except InputError as error:
            raise InputError(error.message, error.path or spec.recording) from None
        summary.compile_seconds += compiled
        end_run(sinks, summary)
    if pacer is not None:
        p.notes.append(realtime_note(pacer))
    return summary


def run(spec: RunSpec, *, progress: Callable[[int], None] | None = None) -> Summary:
    """One run, start to end: ``execute(prepare(spec))``.

    Parameters
    ----------
    spec : RunSpec
        The run.
    progress : callable, optional
        Called with 1 after each frame.

    Returns
    -------
    Summary
        The run's totals (``to_dict()`` for JSON values).
    """
    return execute(prepare(spec), progress=progress)


def _rerun_sinks(p: Prepared, stack: ExitStack, group: OutputGroup) -> list[Sink]:
    """The Rerun log's sinks: none, the logger (``rerun="file"``), or the logger and the wait for its viewer."""
    spec = p.spec
    if spec.rerun == "none":
        return []

    from handreplay.replay.rerun_recording import open_stream
    from handreplay.replay.rerun_run import RerunRunLogger, run_blueprint

    stream = open_stream(p.run_id)
    particles = describe(spec.tracker).has_particles
    blueprint = run_blueprint(p.tracker.model_names, p.reader.has_joints, particles=particles, timings=spec.timings)
    block = FILE_BLOCK_FRAMES
    if spec.rerun == "file":
        assert p.rrd is not None
        from handreplay.replay.rerun_recording import attach_file_sink, finish_file_stream, rrd_problem

        tmp = stack.enter_context(atomic_path(p.rrd, overwrite=spec.force, what=".rrd file",
                                              inputs=p.inputs + [p.out], check=rrd_problem, group=group))
        attach_file_sink(stream, tmp, blueprint)
        # Disconnect before the rename: the sink writes from its own thread until then.
        stack.callback(finish_file_stream, stream, tmp)
    else:
        # A viewer that cannot show or does not answer must not hold the run up: no viewer then.
        from handreplay.replay.rerun_recording import display_problem, viewer_problem

        problem = display_problem() if spec.rerun == "spawn" else viewer_problem(str(spec.connect))
        if problem is not None:
            where = "--spawn" if spec.rerun == "spawn" else f"--connect {spec.connect}"
            p.notes.append(f"warning: {where}: {problem}; running without a viewer (the run file is written; "
                           "--rrd FILE keeps a Rerun file to open later)")
            return []
        if spec.rerun == "spawn":
            stream.spawn(default_blueprint=blueprint)
        else:
            try:
                stream.connect_grpc(spec.connect, default_blueprint=blueprint)
            except RuntimeError as error:
                raise InputError(f"--connect {spec.connect}: {str(error).splitlines()[0]}") from None
        block = LIVE_BLOCK_FRAMES
    logger = RerunRunLogger(stream, p.reader.camera, p.tracker.model_names, image_format=p.reader.image_format,
                            timings=spec.timings, block_frames=block, t0_ns=p.reader.start_ns, shape=p.reader.shape,
                            has_truth=p.reader.has_joints, particles=particles, frame_range=p.frame_range)
    # a file stream is flushed and closed by finish_file_stream, a viewer's when the run ends
    return [logger] if spec.rerun == "file" else [logger, _ViewerWait(stream, p.notes)]


class _ViewerWait(BaseSink):
    """When a run streamed to a viewer ends (after the logger's ``close``): wait at most ``VIEWER_TIMEOUT_S`` for
    the viewer to take the last data. A viewer that went away costs a warning in ``notes``, not the run file."""

    def __init__(self, stream: Any, notes: list[str]) -> None:
        self.stream = stream
        self.notes = notes

    def finish(self, summary: Summary) -> None:
        try:
            self.stream.flush(timeout_sec=VIEWER_TIMEOUT_S)
        except RuntimeError as error:
            from handreplay.replay.rerun_recording import abandon

            self.notes.append(f"warning: Rerun stream failed ({str(error).splitlines()[0][:200]}); "
                              "the run file is complete")
            abandon(self.stream)


def expand_mcaps(items: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Files as given and the ``*.mcap`` files of folders (sorted); ``InputError`` for a missing path or an empty folder."""
    paths: list[Path] = []
    for item in map(Path, items):
        if item.is_dir():
            found = sorted(item.glob("*.mcap"))
            if not found:
                raise InputError("directory holds no .mcap files", item)
            paths += found
        elif item.exists():
            paths.append(check_regular(item, ".mcap file"))  # a FIFO or device: refused now, not read later
        else:
            raise InputError("no such file or directory", item)
    return paths


# -- training


@dataclass(frozen=True)
class TrainSpec:
    """Training action priors from recording files (``replay train``).

    Parameters
    ----------
    recordings : sequence of path
        Training recordings (.mcap with ground-truth poses) or folders of them.
    out : path, optional
        Priors file to write (.npz); None trains without saving.
    n_components : int, optional
        Latent dimensions per action (default ``DEFAULT_COMPONENTS`` unless ``variance`` is given).
    variance : float, optional
        Instead: the smallest latent dimension explaining this fraction of each action's variance.
    n_frames : int
        Aligned frames per execution.
    seed : int
        Seed of the EM initialisation.
    max_iter : int
        Most EM iterations per action.
    algorithm : str
        ``"px-em"`` (parameter-expanded EM) or ``"em"`` (the thesis's plain EM).
    code_version : str, optional
        Record this text as the code version (to rebuild a bundled file byte-identically).
    force : bool
        Overwrite an existing output file.
    """

    recordings: tuple[Path, ...]
    out: Path | None = None
    n_components: int | None = None
    variance: float | None = None
    n_frames: int = 12
    seed: int = 0
    max_iter: int = 1000
    algorithm: str = "px-em"
    code_version: str | None = None
    force: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "recordings", tuple(Path(r) for r in self.recordings))
        if self.out is not None and not isinstance(self.out, Path):
            object.__setattr__(self, "out", Path(self.out))


@dataclass(frozen=True)
class Trained:
    """What ``train`` did: the priors, the recordings used and notes for the user."""

    priors: Priors
    paths: list[Path]
    notes: list[str]


def train(spec: TrainSpec, *, progress: Callable[[int], None] | None = None) -> Trained:
    """Read ``spec.recordings`` (each distinct content once), train priors and save them to ``spec.out``.

    Settings and the output are checked before any recording is read.

    Parameters
    ----------
    spec : TrainSpec
        The recordings, settings and output.
    progress : callable, optional
        Called with 1 after each recording read.

    Returns
    -------
    Trained
        The priors, the recordings used and notes for the user (skipped duplicates, changed
        dataset members).

    Raises
    ------
    InputError
        One line, for bad settings, files or outputs.
    """
    components = spec.n_components if spec.n_components is not None or spec.variance is not None \
        else DEFAULT_COMPONENTS
    if not spec.recordings:
        raise InputError("no training recordings given")
    check_training_settings(n_components=components, variance=spec.variance, n_frames=spec.n_frames,
                            seed=spec.seed, max_iter=spec.max_iter)
    paths = expand_mcaps(spec.recordings)
    if spec.out is not None:  # before hours of training, not after
        check_output(spec.out, overwrite=spec.force, what="priors file", inputs=paths)
    # imported here so that `import handreplay` does not load the whole MCAP reader
    from handreplay.formats.recording_io import read_recording

    notes: list[str] = []
    sources = []
    seen: dict[str, Path] = {}
    for path in paths:
        digest = sha256_file(path)
        if digest in seen:  # the same recording twice would count its executions twice
            notes.append(f"skipping duplicate {path} (same content as {seen[digest]})")
        else:
            seen[digest] = path
            sources.append(TrainingSource(path.name, digest, read_recording(path), _dataset_of(path, digest, notes)))
        if progress is not None:
            progress(1)
    priors = train_priors(sources, n_components=components, variance=spec.variance, n_frames=spec.n_frames,
                          seed=spec.seed, code_version=code_version(spec.code_version), max_iter=spec.max_iter,
                          algorithm=spec.algorithm)
    if spec.out is not None:
        save_priors(spec.out, priors, overwrite=spec.force)
    return Trained(priors, paths, notes)


def _dataset_of(path: Path, digest: str, notes: list[str]) -> dict[str, str] | None:
    """The committed dataset version holding this recording as it is, for the priors' lineage."""
    ref, matches = check_membership(path, digest)
    if ref is None or ref["version"] is None:
        return None
    if not matches:
        notes.append(f"warning: {path} has changed since dataset version {ref['version'][:12]} ({ref['root']}); "
                     "the priors will not name that version (`recorder dataset status`)")
        return None
    return {"version": ref["version"], "path": ref["path"]}


def spec_fields() -> tuple[str, ...]:
    """The names of ``RunSpec``'s fields (what a sweep's ``options`` may set)."""
    return tuple(f.name for f in fields(RunSpec))


__all__: Sequence[str] = (
    "BUNDLED_DEMO", "BUNDLED_PRIORS", "Prepared", "RunSpec", "TrainSpec", "Trained", "check_spec", "execute",
    "expand_mcaps", "open_checked", "parse_frame_range", "prepare", "priors_path_of", "run", "train",
)
