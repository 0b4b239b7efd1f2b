"""Drive a tracker over a recording, frame by frame, and hand every step to the outputs.

One run = one recording, one tracker with its settings, one seed, one occlusion spec and one
detector error model (``tracking/corruption.py``). The seed gives independent streams
(``numpy.random.SeedSequence(seed).spawn(3)``): the tracker's and the occlusion's (``rngs``),
and the corruption's (``corruption_rng``), so changing one never changes another's draws. The
occlusion mask and the corruption cover the whole recording (a frame range sees the same
occlusion and corruption on its frames as a full replay). A tracker starts from a visible
hand, as a detector-initialised one would: on the first frame of the range that shows at least
``MIN_START_KEYPOINTS`` keypoints, never occluded (frames before it get no estimate).

Compiling: numba compiles a kernel on its first use in a process unless its disk cache holds it
(``tracking/kernels``), tens of seconds for a tracker's kernels. ``warm_up`` runs a copy of the
tracker over a few synthetic frames first, so that the compile happens (announced) before any
frame is timed; whatever compiles later still (a code path the synthetic frames did not take) is
measured by numba's compile events and left out of the frame's compute time and the wall time.
Either way a run's ``Summary.compile_seconds`` says how long it compiled.
"""

from __future__ import annotations

import copy
import gc
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.formats.recording_reader import Frame, RecordingReader
from handreplay.formats.run_file import FrameResult, finite_or_none
from handreplay.replay.sinks import Sink
from handreplay.tracking.camera import Camera
from handreplay.tracking.confidence_calibration import ConfidenceCalibration
from handreplay.tracking.corruption import CorruptionSpec, corrupt
from handreplay.tracking.hand_model import neutral_pose, project_keypoints
from handreplay.tracking.keypoint_fit import MIN_START_KEYPOINTS
from handreplay.tracking.metrics import joint_errors, pixel_errors, root_aligned_errors, scored_joints
from handreplay.tracking.occlusion import OcclusionSpec, occlusion_mask, occlusion_masks
from handreplay.tracking.tracker import Estimate, Observation, Tracker

MAX_SEED = 2**32 - 1
"""Seeds are unsigned 32-bit integers (0 to 4,294,967,295), as ``numpy.random.seed`` takes: a run
written in the lineage with seed 2**70 would be a seed no other tool reproduces."""


def check_seed(seed: int, option: str = "--seed") -> int:
    """``seed`` when it is an unsigned 32-bit integer, else ``InputError`` naming ``option``."""
    if seed < 0:
        raise InputError(f"{option} must be a non-negative integer, got {seed}")
    if seed > MAX_SEED:
        raise InputError(f"{option} must be an integer from 0 to {MAX_SEED:,} (seeds are unsigned 32-bit), got {seed}")
    return seed


def rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(tracker, occlusion) generators of a run's seed."""
    tracker_seq, occlusion_seq = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(tracker_seq), np.random.default_rng(occlusion_seq)


def corruption_rng(seed: int, camera: int = 0) -> np.random.Generator:
    """The detector error model's generator of a run's seed for ``camera``: camera 0's is the third child of the
    seed's sequence (the first two, ``rngs``, are the same children whatever the spawn count, so clean runs keep
    their draws), camera c's (c >= 1) the c-th child of that child's key, so that each camera's detector errs
    independently and camera 0's errors do not depend on how many cameras there are."""
    if camera == 0:
        return np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[2])
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2, camera)))


def _corrupt(spec: CorruptionSpec, clean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(n_frames, 21, 3) ``clean`` keypoints as the error model ``spec`` gives them (same dtype)."""
    result = corrupt(spec, clean[..., :2], clean[..., 2], rng)
    return np.concatenate([result.keypoints, result.confidence[..., None]], axis=2).astype(clean.dtype)


def corrupted_keypoints(reader: RecordingReader, spec: CorruptionSpec, seed: int
                        ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(clean, corrupted) (n_frames, 21, 3) keypoints of the whole recording under ``spec``, drawn from the run's
    seed (``corruption_rng``), so that a frame range sees the same corruption as a full replay; (None, None) for
    the empty spec (nothing is read)."""
    if spec.empty:
        return None, None
    clean = np.stack(list(reader.keypoints())) if reader.n_frames else np.zeros((0, 21, 3), dtype=np.float32)
    return clean, _corrupt(spec, clean, corruption_rng(seed))


def corrupted_views(reader: RecordingReader, spec: CorruptionSpec, seed: int, n_views: int) -> list[np.ndarray]:
    """Cameras 1 .. ``n_views``'s (n_frames, 21, 3) keypoints under ``spec``, each camera's from its own stream
    (``corruption_rng(seed, c)``): a detector runs on each image apart."""
    views = reader.view_keypoints()[:n_views]
    return [_corrupt(spec, clean, corruption_rng(seed, c)) for c, clean in enumerate(views, start=1)]


def corrupted_frames(frames: Iterable[Frame], camera0: np.ndarray, views: Sequence[np.ndarray]) -> Iterator[Frame]:
    """``frames`` with camera 0's keypoints from ``camera0`` and the first ``len(views)`` further cameras' from
    ``views`` (the corrupted keypoints, each (n_frames, 21, 3)); the other cameras' as recorded."""
    for f in frames:
        seen = tuple(replace(v, keypoints=views[c][f.index]) if c < len(views) else v for c, v in enumerate(f.views))
        yield replace(f, keypoints=camera0[f.index], views=seen)


def calibrated_frames(frames: Iterable[Frame], calibration: ConfidenceCalibration) -> Iterator[Frame]:
    """``frames`` with every camera's confidences mapped by ``calibration`` (``replay run --confidence-calibration``):
    the gate, the tracker, the recovery and every sink see the calibrated confidences, as from a calibrated
    detector; a missing keypoint (confidence 0) stays missing."""
    def mapped(keypoints: np.ndarray) -> np.ndarray:
        out = np.array(keypoints, copy=True)
        out[:, 2] = calibration.transform(out[:, 2])
        return out

    for f in frames:
        seen = tuple(replace(v, keypoints=mapped(v.keypoints)) for v in f.views)
        yield replace(f, keypoints=mapped(f.keypoints), views=seen)


def run_mask(spec: OcclusionSpec, n_frames: int, first: int, rng: np.random.Generator) -> np.ndarray:
    """(n_frames, 21) occlusion of a run starting at frame ``first`` (which stays visible)."""
    mask = occlusion_mask(spec, n_frames, rng)
    if 0 <= first < n_frames:
        mask[first] = False
    return mask


def run_masks(spec: OcclusionSpec, n_frames: int, n_cameras: int, first: int, rng: np.random.Generator) -> np.ndarray:
    """(n_cameras, n_frames, 21) occlusion of a run fusing ``n_cameras`` views, starting at frame ``first`` (which
    stays visible in every view); camera 0's is ``run_mask``'s (``occlusion_masks`` draws it first)."""
    masks = occlusion_masks(spec, n_frames, n_cameras, rng)
    if 0 <= first < n_frames:
        masks[:, first] = False
    return masks


@dataclass
class Summary:
    """Running totals of a run (constant memory), reported at the end and stored in the run file."""

    model_names: Sequence[str]
    frames: int = 0
    first_frame: int | None = None
    """The frame the tracker started on."""
    compute_seconds: float = 0.0
    switches: int = 0
    model_frames: dict[str, int] = field(default_factory=dict)
    sums: dict[str, list[float]] = field(default_factory=dict)
    """Per error: [sum, count]."""
    wall_seconds: float = 0.0
    shape_source: str | None = None
    """Where the hand shape came from (``ShapeChange.source``), when the tracker reported it."""
    hand_length_mm: float | None = None
    """The hand length of the last shape in use."""
    shape_updates: int = 0
    """Shape changes after the first frame (an estimated shape's updates)."""
    recoveries: int = 0
    """Lost tracks detected and re-initialised."""
    smoothing_seconds: float | None = None
    """Time of the smoothing's backward pass (``replay run --smooth``), None without smoothing."""
    compile_seconds: float = 0.0
    """Time numba spent compiling kernels for this run (its warm-up and any frame), left out of
    ``compute_seconds`` and ``wall_seconds``; 0 when every kernel came from the disk cache."""

    def add(self, result: FrameResult) -> None:
        change = result.estimate.shape_change
        if change is not None:
            self.shape_updates += int(self.frames > 0)
            self.shape_source = change.source
            self.hand_length_mm = 1000.0 * change.shape.hand_length()
        self.recoveries += int(result.estimate.recovery is not None)
        if self.first_frame is None:
            self.first_frame = result.frame.index
        self.frames += 1
        self.compute_seconds += result.compute_seconds
        self.switches += int(result.estimate.decision.switched)
        model = result.estimate.decision.model
        self.model_frames[model] = self.model_frames.get(model, 0) + 1
        for name, value in (("error_mm", result.error_mm), ("aligned_mm", result.aligned_error_mm),
                            ("pixels", result.pixel_error)):
            if value is not None:
                total = self.sums.setdefault(name, [0.0, 0])
                total[0] += value
                total[1] += 1

    def _mean(self, name: str) -> float | None:
        total = self.sums.get(name)
        return finite_or_none(total[0] / total[1]) if total else None

    def to_dict(self, *, timings: bool = True) -> dict[str, Any]:
        """The summary as JSON values; ``timings=False`` leaves the speeds out (they differ between identical runs)."""
        out = {
            "frames": self.frames,
            "first_frame": self.first_frame,
            "tracking_fps": finite_or_none(self.frames / self.compute_seconds) if timings and self.compute_seconds else None,
            "wall_fps": finite_or_none(self.frames / self.wall_seconds) if timings and self.wall_seconds else None,
            "switches": self.switches,
            "model_fraction": {m: self.model_frames.get(m, 0) / max(self.frames, 1) for m in self.model_names},
            "mean_error_mm": self._mean("error_mm"),
            "mean_wrist_aligned_error_mm": self._mean("aligned_mm"),
            "mean_pixel_error": self._mean("pixels"),
            "shape": {"source": self.shape_source, "hand_length_mm": finite_or_none(self.hand_length_mm)
                                                        if self.hand_length_mm is not None else None,
                      "updates": self.shape_updates} if self.shape_source is not None else None,
            "recoveries": self.recoveries,
            "compile_seconds": finite_or_none(round(self.compile_seconds, 3)) if timings else None,
        }
        if self.smoothing_seconds is not None:
            out["smoothing_seconds"] = finite_or_none(self.smoothing_seconds) if timings else None
        return out


def replay_frames(
    frames: Iterable[Frame],
    tracker: Tracker,
    mask: np.ndarray,
    sinks: Sequence[Sink],
    *,
    frame_range: tuple[int, int],
    camera_project: Callable[[np.ndarray], np.ndarray],
    progress: Callable[[int], None] | None = None,
    kept_particles: tuple[int | None, int] = (None, 0),
    clean_keypoints: np.ndarray | None = None,
    view_masks: np.ndarray | None = None,
    wrist_measured: bool = True,
) -> Summary:
    """Run ``tracker`` over the frames in ``frame_range`` [start, stop) and feed every step to ``sinks``.

    ``camera_project`` maps ground-truth joints (21, 3) to pixels for the 2D error. ``InputError``
    when no frame of the range shows enough keypoints to start from. ``kept_particles`` (k, per
    model): the sinks see each particle cloud's ``ParticleCloud.heaviest(k, per_model)`` (k None:
    the whole cloud, with its per-model mass and counts). ``clean_keypoints`` (n_frames, 21, 3): where the
    frames carry corrupted keypoints (``RunSpec.corruption``), the recording's own, which the 2D error of a
    recording without joints is measured against. ``view_masks`` (n_views, n_frames, 21): the occlusion of
    cameras 1 .. n_views of the frames' further views, which the tracker then fuses with camera 0's (``mask``);
    None: camera 0 alone, whatever cameras the frames hold. ``wrist_measured``: whether the frames' joint 0 is a
    measured wrist (``formats.recording.wrist_is_measured``), which decides how the errors are scored.
    """
    with _old_objects_frozen():
        return _replay(frames, tracker, mask, sinks, frame_range, camera_project, progress, kept_particles,
                       clean_keypoints, view_masks, wrist_measured)


@contextmanager
def _old_objects_frozen() -> Iterator[None]:
    """Python's cycle collector without the objects that exist before the frames (``gc.freeze``) until the end.

    A run allocates many objects a frame (estimates, messages), so the collector runs often, and its
    full collections walk every object in the process: numba's, LLVM's, Rerun's and the MCAP
    reader's, over 100,000 of them. Two or three such walks cost lm-free 0.4-0.6 s of an 806-frame
    run at load 10-15 (3 % to 21 % of its frames/s tracking); frozen, 0.06-0.09 s. The
    frame's own garbage is collected as before, and the old objects are given back to the collector
    at the end; a caller that froze objects itself keeps its own arrangement.
    """
    if gc.get_freeze_count():
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def _replay(frames: Iterable[Frame], tracker: Tracker, mask: np.ndarray, sinks: Sequence[Sink],
            frame_range: tuple[int, int], camera_project: Callable[[np.ndarray], np.ndarray],
            progress: Callable[[int], None] | None, kept_particles: tuple[int | None, int],
            clean_keypoints: np.ndarray | None, view_masks: np.ndarray | None = None,
            wrist_measured: bool = True) -> Summary:
    start, stop = frame_range
    summary = Summary(tracker.model_names)
    wall0 = time.perf_counter()
    compiled0 = compile_seconds()
    first = True
    for frame in frames:
        if frame.index < start:
            continue
        if frame.index >= stop:
            break
        if first:
            if np.count_nonzero(frame.keypoints[:, 2] > 0) < MIN_START_KEYPOINTS:
                if progress is not None:
                    progress(1)
                continue
            occluded = np.zeros(len(frame.keypoints), dtype=bool)
        else:
            occluded = mask[frame.index]
        observation = Observation.from_array(frame.keypoints, hidden=occluded)
        view_occluded = None
        if view_masks is not None and len(view_masks):
            # the first frame is seen whole in every view, as in camera 0
            view_occluded = view_masks[:, frame.index] & (not first)
            observation = with_views(observation, frame, view_occluded)
        c0, t0 = compile_seconds(), time.perf_counter()
        try:
            estimate = tracker.start(observation) if first else tracker.step(observation)
        except (np.linalg.LinAlgError, FloatingPointError) as error:
            raise InputError(f"frame {frame.index}: tracking failed numerically ({type(error).__name__}: {error}); "
                             "check the recording's camera, keypoints and the priors") from None
        seconds = max(time.perf_counter() - t0 - (compile_seconds() - c0), 0.0)  # a compile is not tracking
        check_estimate(estimate, frame.index)
        first = False
        if estimate.particles is not None:
            k, per_model = kept_particles
            cloud = estimate.particles
            estimate = replace(estimate, particles=cloud.heaviest(cloud.size if k is None else k, per_model,
                                                                  len(tracker.model_names)))
        result = frame_result(frame, estimate, ~observation.visible, occluded, seconds, camera_project,
                              None if clean_keypoints is None else clean_keypoints[frame.index],
                              wrist_measured=wrist_measured, view_occluded=view_occluded)
        summary.add(result)
        for sink in sinks:
            sink.add(result)
        if progress is not None:
            progress(1)
    compiled = compile_seconds() - compiled0
    summary.compile_seconds += compiled
    summary.wall_seconds = time.perf_counter() - wall0 - compiled
    if first:
        raise InputError(f"no frame in {start}:{stop} shows the {MIN_START_KEYPOINTS} keypoints a tracker needs to start")
    return summary


def with_views(observation: Observation, frame: Frame, hidden: np.ndarray) -> Observation:
    """``observation`` (camera 0's) with the frame's further views: the first ``len(hidden)`` of them, each with
    its occlusion ``hidden`` (n_views, 21)."""
    n = len(hidden)
    if n > len(frame.views):
        raise InputError(f"frame {frame.index}: {n} further cameras to fuse, the frame has {len(frame.views)}")
    views = []
    for c, view in enumerate(frame.views[:n]):
        kp = np.asarray(view.keypoints, dtype=float)
        conf = kp[:, 2].copy()
        conf[hidden[c]] = 0.0
        views.append(Observation(kp[:, :2], conf, camera=view.camera))
    return observation.with_views(tuple(views))


def compile_seconds() -> float:
    """Seconds this process has spent compiling kernels (``kernels.jit.compile_seconds``); 0 before any kernel
    module is loaded (looked up, not imported: a process that never tracks never loads numba)."""
    jit = sys.modules.get("handreplay.tracking.kernels.jit")
    return 0.0 if jit is None else float(jit.compile_seconds())


WARM_UP_FRAMES = 5
"""Synthetic frames ``warm_up`` tracks: a start, steps, and steps with hidden keypoints."""


def uncached_kernels(tracker: Tracker | None = None) -> int:
    """How many kernels would compile on first use in this process (``kernels.jit.uncached_kernels``): of those
    ``tracker``'s steps reach (``pending_kernels``), or of every kernel; every kernel module is loaded first so
    that none is missed (this imports numba)."""
    if tracker is None:
        from handreplay.tracking import kernels
        from handreplay.tracking.kernels import jit

        for name in kernels.MODULES:
            getattr(kernels, name)
        return jit.uncached_kernels()
    return len(pending_kernels(tracker))


def pending_kernels(tracker: Tracker | None = None) -> list[str]:
    """The kernels (``kernels.jit.kernel_name``) that would compile on first use in this process: of those
    ``tracker`` calls (``tracking.registry.reached_kernels`` of its name and its cameras; their callees compile
    inside them), or of every kernel where ``tracker`` is None or not one of the registry's."""
    from handreplay.tracking import kernels
    from handreplay.tracking.kernels import jit
    from handreplay.tracking.registry import reached_kernels

    for name in kernels.MODULES:
        getattr(kernels, name)
    reached = None
    if tracker is not None:
        try:
            reached = reached_kernels(str(getattr(tracker, "name", "")), views=int(getattr(tracker, "views", 1)))
        except ValueError:  # a tracker of its own (a test's, a library user's): every kernel may be its
            reached = None
    return jit.pending_kernels(reached)


def warm_up(tracker: Tracker, camera: Camera, *, announce: Callable[[str], None] | None = None) -> float:
    """Compile (or load from the disk cache) the kernels ``tracker`` uses, before a run times anything.

    A deep copy of ``tracker`` (its random generator included, so the run draws what it would have drawn
    without this) tracks ``WARM_UP_FRAMES`` synthetic frames: the hand at rest in front of ``camera``,
    moving a little, some keypoints hidden. ``announce`` gets one line just before the first kernel
    compiles, with the time it will take: ``COMPILE_SECONDS_PER_KERNEL`` a kernel of those ``tracker`` calls
    that the cache lacks (``pending_kernels``), times the machine's load a core (``_load_factor``); nothing
    when every kernel is in the cache. Returns the seconds spent compiling.
    """
    from handreplay.tracking.kernels import jit

    pending = uncached_kernels(tracker)  # what this tracker compiles, not every kernel of every tracker
    estimate = max(5, 5 * round(pending * jit.COMPILE_SECONDS_PER_KERNEL * _load_factor() / 5))
    line = f"compiling the tracking kernels (first use only, about {estimate} s)"
    c0 = jit.compile_seconds()
    with jit.on_compile(lambda: announce(line) if announce is not None else None):
        try:
            copied = copy.deepcopy(tracker)
            observations = _warm_up_observations(camera, copied)
            copied.start(observations[0])
            for observation in observations[1:]:
                copied.step(observation)
        except Exception:  # a tracker that cannot be copied or fails on these frames: it compiles in the run, timed apart
            pass
    return jit.compile_seconds() - c0


def _load_factor() -> float:
    """How much longer than on an idle core a compile takes now: the runnable processes a core (the last minute's
    load average over the cores), at least 1. pf's 21 kernels take 24 s idle and 80 s at a load of 8 on 2 cores
    (``kernels.jit.COMPILE_SECONDS_PER_KERNEL``): 21 s times 4."""
    try:
        return max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))
    except OSError:  # no load average on this platform
        return 1.0


def _warm_up_observations(camera: Camera, tracker: Tracker) -> list[Observation]:
    """``WARM_UP_FRAMES`` observations of the rest pose 0.5 m in front of ``camera``, drifting 2 mm a frame;
    the last two with four keypoints hidden."""
    shape = getattr(tracker, "shape", None)
    observations = []
    for i in range(WARM_UP_FRAMES):
        keypoints = project_keypoints(neutral_pose((0.002 * i, 0.0, 0.5)), camera, shape)
        hidden = np.zeros(len(keypoints), dtype=bool)
        hidden[-4:] = i >= WARM_UP_FRAMES - 2
        observations.append(Observation(keypoints, np.where(hidden, 0.0, 1.0)))
    return observations


def check_estimate(estimate: Estimate, index: int) -> None:
    """``InputError`` when a tracker's estimate of frame ``index`` is not finite: a run never holds NaN poses
    (the pipeline names the recording; the run file is then not written, outputs being atomic)."""
    for name, value in (("pose", estimate.pose), ("joints", estimate.joints), ("keypoints", estimate.keypoints)):
        value = np.asarray(value, dtype=np.float64)
        if not np.isfinite(value).all():
            bad = int(np.count_nonzero(~np.isfinite(value)))
            raise InputError(f"frame {index}: the tracker's estimate is not finite ({bad} of {value.size} {name} "
                             f"values are NaN or infinite; model {estimate.model}): nothing written; check the "
                             "recording's camera and keypoints and the priors")


def frame_result(frame: Frame, estimate: Estimate, hidden: np.ndarray, occluded: np.ndarray, seconds: float,
                 camera_project: Callable[[np.ndarray], np.ndarray],
                 clean_keypoints: np.ndarray | None = None, *, wrist_measured: bool = True,
                 view_occluded: np.ndarray | None = None) -> FrameResult:
    """One step's result with its errors against the frame's ground truth (``replay view`` of a run rebuilds
    the steps of a run file with it); without joints, the 2D error is against ``clean_keypoints`` (21, 3)
    where given (the recording's keypoints, when the frame carries corrupted ones), else the frame's. Where joint 0
    is not a measured wrist (``wrist_measured`` False) the errors leave it out and align at the MCPs, as
    ``replay eval`` scores them (``tracking.metrics.root_aligned_errors``). ``view_occluded`` (n, 21): what the
    occlusion hid in the further cameras fused (``FrameResult.view_occluded``)."""
    error = aligned = px = None
    if frame.joints is not None:
        scored = slice(None) if wrist_measured else scored_joints(False)
        error = 1000.0 * float(joint_errors(estimate.joints, frame.joints)[scored].mean())
        aligned = 1000.0 * float(root_aligned_errors(estimate.joints, frame.joints, wrist_measured)[1:].mean())
        px = float(pixel_errors(estimate.keypoints, camera_project(frame.joints))[scored].mean())
    else:
        reference = frame.keypoints if clean_keypoints is None else clean_keypoints
        visible = reference[:, 2] > 0
        if visible.any():
            px = float(pixel_errors(estimate.keypoints[visible], reference[visible, :2]).mean())
    return FrameResult(frame, estimate, hidden, occluded, seconds, error, aligned, px, wrist_measured, view_occluded)
