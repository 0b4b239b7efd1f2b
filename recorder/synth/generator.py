"""Synthetic grasp sequences: subjects, executions, free motion, global motion, observations.

A sequence alternates free-motion segments and executions of actions::

    free | execution | free | execution | ... | free

* **Subjects** (``make_subject``) differ in hand shape (overall scale and per-bone
  lengths), posture style and speed (their typical execution length).
* **Posture style** is low-rank and anatomically coupled, as real hands move in
  synergies: each action has four fixed style directions ``D_j`` over its 3 key
  postures x 20 angles (``recorder.synth.actions.style_synergies``, derived from the
  action's key postures: grasp curl (tightness / aperture), thumb opposition, finger
  spread, ulnar-radial progression of flexion). An execution's key postures are::

      keys = clip(definition + sum_j a_j D_j + r_subject + r_execution, limits)

  with amplitudes ``a_j = s_j (sqrt(1 - p) z_j + sqrt(p) z_aj + f z_ej)`` degrees:
  ``s = style_synergy_deg`` (8, 8, 5, 4), ``z_j`` the subject's (shared by all
  actions), ``z_aj`` the subject's per action (share ``p = style_action_share`` = 0.5
  of the variance), ``z_ej`` the execution's (``f = execution_synergy_fraction`` = 0.3),
  all standard normal truncated at ``STYLE_CLIP``. The residuals are independent per
  angle and key posture: 1 degree per subject and action (``style_residual_std``),
  0.7 per execution (``execution_residual_std``). Four directions hold ~92-95 % of the
  variance of an action's key postures over subjects (tested).
* **Contact**: for the precision grasps (``Action.contact``: pinch, tripod, lateral
  key) the end posture is then corrected (``close_contact``) with the subject's own
  hand shape: the thumb's four angles and the touched fingers' flexions move (at most
  ``contact_correction_deg`` each) until the thumb tip is at the definition's distance
  from the contact point, scaled by the subject's hand scale.
* **Executions** last 18 to 36 frames. The key postures (start, middle, end) sit at the
  first, a random middle and the last frame. Between two key postures each finger angle
  follows ``k0 + (k1 - k0) * s(w(t))``: ``t`` is linear time in the segment, ``w`` a random
  monotone warp ``w(t) = t + a1 sin(pi t) / pi + a2 sin(2 pi t) / (2 pi)`` with
  ``|a1| + |a2| < 1`` (so ``w' > 0``) and ``s`` the minimum-jerk profile
  ``10 t^3 - 15 t^4 + 6 t^5``: timing is non-uniform inside an execution and every angle
  stays between its key values, hence inside the joint limits.
* The labelled **phase** is the thesis's alignment (4.1.3): piecewise linear in frames,
  0 at the start key frame, 0.5 at the middle one, 1 at the end one
  (``tracking.alignment.frame_phases``); NaN on free frames.
* **Global motion**: during an execution the palm moves on a minimum-jerk path from an
  approach point to the grasp point and the wrist turns toward the action's grasp
  orientation; during free motion position and orientation wander through random
  waypoints. Positions are drawn in image/depth boxes (fractions of the image) so the hand stays in view.
* **Free motion**: waypoints every 10-20 frames, each ``free_step`` of the way from the
  previous one toward a random state (palm position, wrist rotation, a natural finger
  posture with a curl level per finger), joined by shape-preserving (PCHIP) cubic pieces, which never
  overshoot their knots, so angles stay inside the limits; the ends have zero velocity
  like the executions, so the whole sequence is smooth (C1). A free segment starts at the
  previous execution's end state and ends at the next one's start state.
* **Observations**: keypoints are the projection of the ground-truth joints plus
  Gaussian pixel noise (truncated at ``noise_clip`` standard deviations, std
  ``noise_px * (1.5 - confidence)``), confidences drawn from a Beta distribution; a
  keypoint observed outside the image gets confidence 0. No occlusion is baked in.

Randomness: every draw comes from ``np.random.default_rng`` seeded with an explicit
``np.random.SeedSequence(seed, spawn_key=...)``: subject ``i`` uses keys ``(i, 0)`` (body),
``(i, 1, crc32(action))`` (style of that action) and ``(i, 2, sequence)`` (a sequence), so
a subject does not change with the number of subjects or the actions requested.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields

import numpy as np
from scipy.interpolate import CubicHermiteSpline, PchipInterpolator

from handreplay.formats.recording import FREE_LABEL, Execution, Recording, SequenceInfo
from handreplay.recorder.synth.actions import (
    KEY_PHASES,
    Action,
    finger_limits,
    get_action,
    style_synergies,
)
from handreplay.tracking.alignment import frame_phases
from handreplay.tracking.camera import Camera, default_camera
from handreplay.tracking.hand_model import (
    HandShape,
    default_shape,
    forward_kinematics,
    forward_kinematics_local,
    neutral_pose,
    project_keypoints,
)
from handreplay.tracking.levenberg_marquardt import Damping, levenberg_marquardt
from handreplay.tracking.rotations import matrix_to_rotvec, rot_z, rotvec_to_matrix, rotvec_to_quat

GENERATOR_NAME = "recorder.synth"
GENERATOR_VERSION = 2


@dataclass(frozen=True)
class SynthSettings:
    """Every parameter of the generator (stored with each recording).

    Frame counts are in frames at ``fps``; angles in degrees; lengths in metres.
    """

    fps: float = 30.0
    execution_frames: tuple[int, int] = (18, 36)
    """Hard range of an execution's length, start to end key frame inclusive."""
    subject_mean_frames: tuple[float, float] = (21.0, 33.0)
    """Range of a subject's typical execution length (speed)."""
    execution_frames_std: float = 2.5
    """Spread of one subject's execution lengths around its typical length."""
    middle_fraction: tuple[float, float] = (0.35, 0.65)
    """Where the middle key posture falls, as a fraction of the execution."""
    warp_strength: float = 0.9
    """Bound on ``|a1| + |a2|`` of the time warp (< 1 keeps it monotone)."""
    free_frames: tuple[int, int] = (30, 75)
    """Range of the length of each free-motion segment (before, between, after executions)."""
    free_knot_spacing: tuple[int, int] = (10, 20)
    """Range of frames between random waypoints of free motion."""
    free_step: float = 0.6
    """Each free-motion waypoint moves this fraction of the way to a random state."""
    shape_scale: tuple[float, float] = (0.85, 1.15)
    """Range of a subject's overall hand scale (``HandShape.scaled``)."""
    bone_std: float = 0.03
    """Relative spread of each shape parameter on top of the scale (truncated at 2.5 std)."""
    style_synergy_deg: tuple[float, float, float, float] = (8.0, 8.0, 5.0, 4.0)
    """Degrees: a subject's spread (std) of the amplitude of each style synergy: grasp
    curl, thumb opposition, finger spread, ulnar-radial flexion progression (``style_synergies``)."""
    style_action_share: float = 0.5
    """Share of a subject's synergy variance drawn per action (the rest is shared by all actions)."""
    execution_synergy_fraction: float = 0.3
    """Std of one execution's synergy amplitudes around its subject's, relative to ``style_synergy_deg``."""
    style_residual_std: float = 1.0
    """Degrees: independent offset per subject, action, key posture and angle."""
    execution_residual_std: float = 0.7
    """Degrees: independent offset per execution, key posture and angle."""
    contact_correction_deg: float = 20.0
    """Degrees: bound on the per-angle thumb correction that restores a precision grasp's contact."""
    grasp_rotation_std: float = 10.0
    """Degrees: spread of the wrist orientation at the grasp around the action's."""
    free_rotation: tuple[float, float, float] = (25.0, 35.0, 30.0)
    """Degrees: bounds of the wrist rotation vector (about x, y, z) during free motion."""
    palm_u: tuple[float, float] = (0.33, 0.67)
    """Range of the palm centre's image column, as a fraction of the image width."""
    palm_v: tuple[float, float] = (0.5, 0.69)
    """Range of the palm centre's image row, as a fraction of the height (fingers point up)."""
    palm_depth: tuple[float, float] = (0.40, 0.65)
    """Metres: range of the palm centre's distance along the optical axis."""
    approach_distance: tuple[float, float] = (0.06, 0.15)
    """Metres: distance from the approach point to the grasp point."""
    noise_px: float = 1.5
    """Pixels: scale of the keypoint noise."""
    noise_clip: float = 4.0
    """Noise is truncated at this many standard deviations."""
    confidence_beta: tuple[float, float] = (6.0, 1.2)
    """Beta(a, b) of the keypoint confidences."""
    confidence_min: float = 0.05
    """Lowest confidence of a keypoint inside the image."""

    def to_dict(self) -> dict[str, object]:
        """JSON-serialisable form (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> SynthSettings:
        """Inverse of ``to_dict`` (e.g. from a recording's ``info.generator["settings"]``)."""
        known = {f.name: f for f in fields(cls)}
        unknown = set(d) - set(known)
        if unknown:
            raise ValueError(f"unknown generator settings: {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})  # type: ignore[arg-type]

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent setting."""
        lo, hi = self.execution_frames
        if not 5 <= lo <= hi:
            raise ValueError(f"execution_frames must satisfy 5 <= min <= max, got {self.execution_frames}")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        flo, fhi = self.free_frames
        if not 2 <= flo <= fhi:
            raise ValueError(f"free_frames must satisfy 2 <= min <= max, got {self.free_frames}")
        if not 0 <= self.warp_strength < 1:
            raise ValueError(f"warp_strength must be in [0, 1), got {self.warp_strength}")
        if not 0 < self.middle_fraction[0] <= self.middle_fraction[1] < 1:
            raise ValueError(f"middle_fraction must lie inside (0, 1), got {self.middle_fraction}")
        if not 0 < self.free_step <= 1:
            raise ValueError(f"free_step must be in (0, 1], got {self.free_step}")
        if not 1 <= self.free_knot_spacing[0] <= self.free_knot_spacing[1]:
            raise ValueError(f"free_knot_spacing must satisfy 1 <= min <= max, got {self.free_knot_spacing}")
        if not 0 < self.palm_depth[0] <= self.palm_depth[1]:
            raise ValueError(f"palm_depth must be positive, got {self.palm_depth}")
        if not 0 <= self.style_action_share <= 1:
            raise ValueError(f"style_action_share must be in [0, 1], got {self.style_action_share}")
        if len(self.style_synergy_deg) != N_SYNERGIES or not all(v >= 0 for v in self.style_synergy_deg):
            raise ValueError(f"style_synergy_deg must be {N_SYNERGIES} values >= 0, got {self.style_synergy_deg}")
        for name in ("bone_std", "execution_synergy_fraction", "style_residual_std", "execution_residual_std",
                     "contact_correction_deg", "grasp_rotation_std", "noise_px", "execution_frames_std"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


STYLE_CLIP = 2.5
"""Style and execution offsets are normal draws truncated at this many standard deviations."""

N_SYNERGIES = 4
"""Style synergies per action (``recorder.synth.actions.style_synergies``)."""


def max_key_deviation(settings: SynthSettings) -> float:
    """Radians: the largest possible difference between an execution's key posture and the
    action's definition (synergies, residuals and the thumb's contact correction; clipping
    to the limits only moves a value toward the definition)."""
    share = settings.style_action_share
    per_unit = np.sqrt(1.0 - share) + np.sqrt(share) + settings.execution_synergy_fraction
    total = STYLE_CLIP * (
        per_unit * sum(settings.style_synergy_deg) + settings.style_residual_std + settings.execution_residual_std
    )
    return float(np.deg2rad(total + settings.contact_correction_deg))


@dataclass(frozen=True)
class Subject:
    """A synthetic subject: hand shape, posture style and speed.

    Attributes:
        name: ``synth-sNN``.
        index: the subject's index under ``seed``.
        seed: the root seed the subject was drawn from.
        shape: hand shape (bone lengths, palm geometry).
        scale: the overall scale of ``shape`` relative to the default shape.
        mean_frames: typical execution length in frames.
        style_coefficients: (4,) standard-normal (truncated) amplitudes of the style
            synergies shared by all actions (scaled by ``style_synergy_deg``).
        grasp_rotation_offset: (3,) radians added to every grasp orientation.
    """

    name: str
    index: int
    seed: int
    shape: HandShape
    scale: float
    mean_frames: float
    style_coefficients: np.ndarray
    grasp_rotation_offset: np.ndarray
    settings: SynthSettings = field(default_factory=SynthSettings)

    def style(self, action: Action) -> tuple[np.ndarray, np.ndarray]:
        """This subject's style of ``action``: synergy amplitudes (4,) in degrees and the
        independent residual (3, 20) in radians."""
        settings = self.settings
        rng = np.random.default_rng(
            np.random.SeedSequence(self.seed, spawn_key=(self.index, 1, _stable_hash(action.name)))
        )
        share = settings.style_action_share
        z = np.sqrt(1.0 - share) * self.style_coefficients + np.sqrt(share) * _truncated_normal(rng, (N_SYNERGIES,), 1.0)
        residual = _truncated_normal(rng, (3, 20), np.deg2rad(settings.style_residual_std))
        return z * np.asarray(settings.style_synergy_deg, dtype=float), residual

    def key_postures(self, action: Action) -> np.ndarray:
        """(3, 20) this subject's key postures of ``action`` (style applied, contact kept,
        within limits); each execution varies them a little more."""
        amplitudes, residual = self.style(action)
        return _styled_keys(action, amplitudes, residual, self)


def _styled_keys(action: Action, amplitudes: np.ndarray, residual: np.ndarray, subject: Subject) -> np.ndarray:
    """Key postures ``clip(definition + sum_j amplitudes_j D_j + residual)``, then the
    thumb's contact correction at the end posture."""
    lower, upper = finger_limits()
    offset = np.deg2rad(np.tensordot(amplitudes, style_synergies(action), axes=1))
    keys = np.clip(action.key_postures + offset + residual, lower, upper)
    if action.contact:
        keys[2] = close_contact(keys[2], action, subject.shape, subject.scale, subject.settings)
    return keys


#: The contact correction's Gauss-Newton: a fixed, tiny Levenberg damping (H + 1e-8 I), i.e. the
#: minimum-norm step of the one residual, every step taken.
_CONTACT_DAMPING = Damping(initial=1e-8, decrease=1.0, increase=1.0, marquardt=False)


def close_contact(
    angles: np.ndarray, action: Action, shape: HandShape, scale: float, settings: SynthSettings
) -> np.ndarray:
    """(20,) ``angles`` with the thumb (its four angles) and the touched fingers (their three
    flexions) moved so that the distance from the thumb tip to the contact point (mean of
    the ``action.contact`` keypoints) is the definition's distance with the default shape
    times ``scale``: both sides of a pinch close on each other, as real hands do.

    Minimum-norm Gauss-Newton steps (``tracking.levenberg_marquardt``) on the one residual
    ``e = |tip - contact| - scale * d0`` (forward-difference Jacobian), steps of at most 6 degrees
    per angle, at most 12, until |e| < 0.1 mm; each angle moves at most
    ``contact_correction_deg`` in all and stays inside the limits; other angles are kept.
    """
    lower, upper = finger_limits()
    targets = list(action.contact)
    fingers = sorted({(k - 1) // 4 for k in targets if k > 0} - {0})
    free = np.array([0, 1, 2, 3] + [4 * f + j for f in fingers for j in (1, 2, 3)])
    ref = forward_kinematics_local(action.end, default_shape())
    rho = scale * float(np.linalg.norm(ref[4] - ref[targets].mean(axis=0)))
    bound = np.deg2rad(settings.contact_correction_deg)
    theta = np.asarray(angles, dtype=float).copy()
    lo = np.maximum(lower[free], theta[free] - bound)
    hi = np.minimum(upper[free], theta[free] + bound)
    pose = neutral_pose((0.0, 0.0, 0.0))

    def poses_of(x: np.ndarray) -> np.ndarray:
        p = np.tile(pose, (x.shape[0], 1))
        p[:, 7:] = theta
        p[:, 7 + free] = x
        return p

    def residual(x: np.ndarray) -> np.ndarray:
        joints = forward_kinematics(poses_of(x), shape)
        return np.linalg.norm(joints[:, 4] - joints[:, targets].mean(axis=1), axis=1) - rho

    def cost(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return 0.5 * residual(x) ** 2

    h = 1e-6
    n = len(free)

    def model(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Forward differences, as the bundled sample recordings were made: the analytic Jacobian
        # moves their key postures by up to 4e-7 rad, which would change every sample file and
        # the priors trained on them for no measurable gain.
        batch = np.repeat(x, n + 1, axis=0)
        batch[1 + np.arange(n), np.arange(n)] += h
        e = residual(batch)
        Je = ((e[1:] - e[0]) / h)[None]
        return Je * e[0], Je[:, :, None] * Je[:, None, :]

    def step(x: np.ndarray, delta: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return np.clip(x + delta, lo, hi)

    solved = levenberg_marquardt(theta[free][None], cost, model, step, damping=_CONTACT_DAMPING, max_iterations=12,
                                 min_cost=0.5e-8, max_step=np.deg2rad(6.0), monotone=False, keep_best=False)
    theta[free] = solved.x[0]
    return theta


def subject_name(index: int) -> str:
    return f"synth-s{index:02d}"


def make_subject(seed: int, index: int, settings: SynthSettings | None = None) -> Subject:
    """Subject ``index`` drawn from ``seed`` (independent of how many subjects are drawn)."""
    settings = settings or SynthSettings()
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, 0)))
    scale = rng.uniform(*settings.shape_scale)
    shape = _vary_shape(default_shape().scaled(float(scale)), rng, settings.bone_std)
    mean_frames = float(rng.uniform(*settings.subject_mean_frames))
    coefficients = _truncated_normal(rng, (N_SYNERGIES,), 1.0)
    grasp_offset = _truncated_normal(rng, (3,), np.deg2rad(0.5 * settings.grasp_rotation_std))
    return Subject(subject_name(index), index, int(seed), shape, float(scale), mean_frames, coefficients, grasp_offset, settings)


def make_subjects(seed: int, count: int, settings: SynthSettings | None = None, first: int = 0) -> list[Subject]:
    """Subjects ``first .. first + count - 1`` of ``seed``."""
    return [make_subject(seed, first + i, settings) for i in range(count)]


# A hand state is a (26,) vector: palm position (3), wrist rotation vector (3), fingers (20).


def generate_sequence(
    subject: Subject,
    actions: Sequence[str],
    *,
    executions_per_action: int = 1,
    sequence_index: int = 0,
    camera: Camera | None = None,
    shuffle: bool = True,
    extra_info: dict[str, object] | None = None,
) -> Recording:
    """One sequence of ``subject``: each action executed ``executions_per_action`` times.

    Executions come in random order when ``shuffle`` (else in the given order, repeated),
    separated by free motion; the sequence starts and ends with free motion. Settings are
    the subject's; randomness comes from ``(subject.seed, subject.index, sequence_index)``.
    ``extra_info`` is merged into ``info.generator``.
    """
    settings = subject.settings
    settings.validate()
    if executions_per_action < 1:
        raise ValueError(f"executions_per_action must be >= 1, got {executions_per_action}")
    if not actions:
        raise ValueError("at least one action is needed")
    action_objs = [get_action(name) for name in actions]
    camera = camera or default_camera()
    rng = np.random.default_rng(
        np.random.SeedSequence(subject.seed, spawn_key=(subject.index, 2, sequence_index))
    )

    plan = [a for a in action_objs for _ in range(executions_per_action)]
    if shuffle:
        plan = [plan[i] for i in rng.permutation(len(plan))]

    lower, upper = finger_limits()
    segments: list[np.ndarray] = []
    labels: list[str] = []
    phase_parts: list[np.ndarray] = []
    executions: list[Execution] = []
    frame = 0
    state = _random_state(rng, settings, camera, lower, upper)
    for action in plan:
        exec_vectors, exec_phase, middle = _execution(rng, subject, action, settings, camera)
        free = _free_motion(rng, state, exec_vectors[0], settings, camera, lower, upper)
        segments.append(free)
        labels += [FREE_LABEL] * len(free)
        phase_parts.append(np.full(len(free), np.nan))
        frame += len(free)
        n = len(exec_vectors)
        executions.append(Execution(action.name, frame, frame + middle, frame + n - 1))
        segments.append(exec_vectors)
        labels += [action.name] * n
        phase_parts.append(exec_phase)
        frame += n
        state = exec_vectors[-1]
    final = _step_toward(state, _random_state(rng, settings, camera, lower, upper), settings.free_step)
    free = _free_motion(rng, state, final, settings, camera, lower, upper)
    segments.append(free)
    labels += [FREE_LABEL] * len(free)
    phase_parts.append(np.full(len(free), np.nan))

    vectors = np.concatenate(segments)
    poses = _vectors_to_poses(vectors)
    joints = forward_kinematics(poses, subject.shape)
    keypoints = _observe(rng, poses, camera, subject.shape, settings)
    T = len(poses)
    timestamps = np.round(np.arange(T) * (1e9 / settings.fps)).astype(np.int64)

    unique_actions = list(dict.fromkeys(a.name for a in action_objs))
    generator = {
        "name": GENERATOR_NAME,
        "version": GENERATOR_VERSION,
        "seed": subject.seed,
        "subject_index": subject.index,
        "sequence_index": sequence_index,
        "actions": list(actions),
        "executions_per_action": executions_per_action,
        "shuffle": shuffle,
        "subject_scale": subject.scale,
        "subject_mean_frames": subject.mean_frames,
        "settings": settings.to_dict(),
    }
    if extra_info:
        generator.update(extra_info)
    info = SequenceInfo(
        subject=subject.name,
        source="synthetic",
        fps=float(settings.fps),
        actions=unique_actions,
        executions=executions,
        generator=generator,
    )
    recording = Recording(
        keypoints=keypoints,
        timestamps_ns=timestamps,
        camera=camera,
        shape=subject.shape,
        poses=poses,
        joints=np.asarray(joints, dtype=np.float64),
        labels=labels,
        phase=np.concatenate(phase_parts),
        info=info,
    )
    recording.validate()
    return recording


def generate_dataset(
    seed: int,
    n_subjects: int,
    actions: Sequence[str],
    *,
    executions_per_action: int = 1,
    settings: SynthSettings | None = None,
    first_subject: int = 0,
    camera: Camera | None = None,
) -> Iterable[Recording]:
    """One sequence per subject (lazily, so callers can show progress and write as they go)."""
    for subject in make_subjects(seed, n_subjects, settings, first_subject):
        yield generate_sequence(subject, actions, executions_per_action=executions_per_action, camera=camera)


# --- executions ------------------------------------------------------------------------


def min_jerk(t: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile ``10 t^3 - 15 t^4 + 6 t^5``: 0 -> 1 with zero end velocities."""
    t = np.asarray(t, dtype=float)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def time_warp(t: np.ndarray, a1: float, a2: float) -> np.ndarray:
    """Monotone warp of [0, 1] onto itself when ``|a1| + |a2| < 1``:
    ``w(t) = t + a1 sin(pi t) / pi + a2 sin(2 pi t) / (2 pi)``, ``w' = 1 + a1 cos(pi t) + a2 cos(2 pi t)``."""
    t = np.asarray(t, dtype=float)
    return t + a1 * np.sin(np.pi * t) / np.pi + a2 * np.sin(2.0 * np.pi * t) / (2.0 * np.pi)


def aligned_phase(n_frames: int, middle: int) -> np.ndarray:
    """Phase of each frame of an execution: 0 at frame 0, 0.5 at ``middle``, 1 at the last.

    ``tracking.alignment.frame_phases`` with key frames (0, middle, n_frames - 1), the warp
    the priors' training aligns executions with.
    """
    return frame_phases(n_frames, (0, middle, n_frames - 1), KEY_PHASES)


def _execution(
    rng: np.random.Generator,
    subject: Subject,
    action: Action,
    settings: SynthSettings,
    camera: Camera,
) -> tuple[np.ndarray, np.ndarray, int]:
    """(n, 26) states of one execution, its (n,) phase and the middle key frame's index."""
    lo, hi = settings.execution_frames
    n = int(np.clip(np.rint(subject.mean_frames + settings.execution_frames_std * rng.standard_normal()), lo, hi))
    middle = int(np.clip(np.rint((n - 1) * rng.uniform(*settings.middle_fraction)), 1, n - 2))
    keys = execution_key_postures(rng, subject, action)

    fingers = np.empty((n, 20))
    for k, (first, last) in enumerate(((0, middle), (middle, n - 1))):
        a1, a2 = _warp_coefficients(rng, settings.warp_strength)
        t = np.arange(last - first + 1) / (last - first)
        s = min_jerk(time_warp(t, a1, a2))[:, None]
        fingers[first : last + 1] = keys[k] + (keys[k + 1] - keys[k]) * s

    grasp = _random_position(rng, settings, camera)
    approach = _approach_point(rng, grasp, settings, camera)
    grasp_rot = action.grasp_rotvec + subject.grasp_rotation_offset
    grasp_rot = grasp_rot + _truncated_normal(rng, (3,), np.deg2rad(settings.grasp_rotation_std))
    approach_rot = 0.5 * _random_rotvec(rng, settings)
    s = min_jerk(np.arange(n) / (n - 1))[:, None]
    position = approach + (grasp - approach) * s
    rotvec = approach_rot + (grasp_rot - approach_rot) * s

    vectors = np.concatenate([position, rotvec, fingers], axis=1)
    return vectors, aligned_phase(n, middle), middle


def execution_key_postures(rng: np.random.Generator, subject: Subject, action: Action) -> np.ndarray:
    """(3, 20) key postures of one execution: the subject's synergy amplitudes plus
    ``execution_synergy_fraction`` of their spread, the subject's residual plus an
    execution residual, then the contact correction (within limits)."""
    settings = subject.settings
    amplitudes, residual = subject.style(action)
    spread = settings.execution_synergy_fraction * np.asarray(settings.style_synergy_deg, dtype=float)
    amplitudes = amplitudes + spread * _truncated_normal(rng, (N_SYNERGIES,), 1.0)
    residual = residual + _truncated_normal(rng, (3, 20), np.deg2rad(settings.execution_residual_std))
    return _styled_keys(action, amplitudes, residual, subject)


def _warp_coefficients(rng: np.random.Generator, strength: float) -> tuple[float, float]:
    a1, a2 = rng.uniform(-0.5, 0.5, size=2) * strength
    return float(a1), float(a2)


# --- free motion -----------------------------------------------------------------------


def _free_motion(
    rng: np.random.Generator,
    begin: np.ndarray,
    end: np.ndarray,
    settings: SynthSettings,
    camera: Camera,
    lower: np.ndarray,
    upper: np.ndarray,
) -> np.ndarray:
    """(n, 26) free-motion frames strictly between the states ``begin`` and ``end``.

    ``begin`` is the frame before the segment (the previous execution's last frame) and
    ``end`` the frame after it (the next execution's first frame); neither is emitted.
    """
    n = int(rng.integers(settings.free_frames[0], settings.free_frames[1] + 1))
    span = n + 1
    knots_x = [0.0]
    knot = 0.0
    while True:
        knot += float(rng.integers(settings.free_knot_spacing[0], settings.free_knot_spacing[1] + 1))
        if knot > span - settings.free_knot_spacing[0]:
            break
        knots_x.append(knot)
    knots_x.append(float(span))
    values = [begin]
    for _ in knots_x[1:-1]:
        values.append(_step_toward(values[-1], _random_state(rng, settings, camera, lower, upper), settings.free_step))
    values.append(end)
    x, y = np.array(knots_x), np.stack(values)
    # PCHIP slopes inside, zero at both ends: executions start and end at rest (minimum
    # jerk), so the whole sequence is C1; these slopes keep every piece inside its knots.
    slopes = PchipInterpolator(x, y, axis=0).derivative()(x)
    slopes[0] = 0.0
    slopes[-1] = 0.0
    return CubicHermiteSpline(x, y, slopes, axis=0)(np.arange(1, n + 1, dtype=float))


def _step_toward(state: np.ndarray, target: np.ndarray, step: float) -> np.ndarray:
    """A convex combination: stays inside the position boxes, rotation bounds and limits."""
    return state + step * (target - state)


def _random_state(
    rng: np.random.Generator, settings: SynthSettings, camera: Camera, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    return np.concatenate(
        [_random_position(rng, settings, camera), _random_rotvec(rng, settings), random_posture(rng, lower, upper)]
    )


def random_posture(rng: np.random.Generator, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """A natural random hand posture (20,): a curl level per finger with some joint noise.

    Covers open, relaxed, pointing and fist-like hands; clipped to ``[lower, upper]``.
    """
    curl = rng.uniform(0.0, 1.0, size=4)
    deg = np.empty((5, 4))
    deg[0] = rng.uniform([5.0, 0.0, 0.0, 0.0], [55.0, 40.0, 30.0, 35.0])
    spread = rng.uniform(-3.0, 15.0, size=4) * np.array([1.0, 0.3, 1.0, 1.0])
    deg[1:, 0] = spread * np.array([1.0, 1.0, -1.0, -1.0])
    deg[1:, 1] = curl * 70.0 + rng.uniform(-8.0, 8.0, size=4)
    deg[1:, 2] = curl * 85.0 + rng.uniform(-8.0, 8.0, size=4)
    deg[1:, 3] = curl * 45.0 + rng.uniform(-5.0, 5.0, size=4)
    return np.clip(np.deg2rad(deg).reshape(20), lower, upper)


# --- global motion ---------------------------------------------------------------------


def _random_position(rng: np.random.Generator, settings: SynthSettings, camera: Camera) -> np.ndarray:
    u = rng.uniform(*settings.palm_u) * camera.width
    v = rng.uniform(*settings.palm_v) * camera.height
    z = rng.uniform(*settings.palm_depth)
    return _back_project(camera, u, v, z)


def _back_project(camera: Camera, u: float, v: float, z: float) -> np.ndarray:
    return np.array([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z])


def _approach_point(
    rng: np.random.Generator, grasp: np.ndarray, settings: SynthSettings, camera: Camera
) -> np.ndarray:
    """A point ``approach_distance`` from ``grasp`` in a random direction, kept in the view box."""
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    point = grasp + rng.uniform(*settings.approach_distance) * direction
    z = float(np.clip(point[2], *settings.palm_depth))
    u = float(np.clip(camera.fx * point[0] / point[2] + camera.cx, *np.multiply(settings.palm_u, camera.width)))
    v = float(np.clip(camera.fy * point[1] / point[2] + camera.cy, *np.multiply(settings.palm_v, camera.height)))
    return _back_project(camera, u, v, z)


def _random_rotvec(rng: np.random.Generator, settings: SynthSettings) -> np.ndarray:
    bound = np.deg2rad(np.asarray(settings.free_rotation, dtype=float))
    return rng.uniform(-bound, bound)


def _vectors_to_poses(vectors: np.ndarray) -> np.ndarray:
    """(T, 26) [position, rotation vector, fingers] -> (T, 27) poses."""
    poses = np.empty((len(vectors), 27))
    poses[:, :3] = vectors[:, :3]
    poses[:, 3:7] = rotvec_to_quat(vectors[:, 3:6])
    poses[:, 7:] = vectors[:, 6:]
    return poses


# --- observations ----------------------------------------------------------------------


def _observe(
    rng: np.random.Generator, poses: np.ndarray, camera: Camera, shape: HandShape, settings: SynthSettings
) -> np.ndarray:
    """(T, 21, 3) float32 keypoints: noisy projections and confidences (0 outside the image)."""
    return observe_pixels(rng, np.asarray(project_keypoints(poses, camera, shape), dtype=float), camera, settings)


def observe_pixels(rng: np.random.Generator, uv: np.ndarray, camera: Camera, settings: SynthSettings) -> np.ndarray:
    """(..., 21, 3) float32 keypoints from exact pixels ``uv`` (..., 21, 2) of ``camera``: the generator's
    noise and confidences, confidence 0 outside the image (what every camera of a synthetic rig sees)."""
    a, b = settings.confidence_beta
    conf = np.clip(rng.beta(a, b, size=uv.shape[:-1]), settings.confidence_min, 1.0)
    noise = np.clip(rng.standard_normal(uv.shape), -settings.noise_clip, settings.noise_clip)
    observed = uv + noise * (settings.noise_px * (1.5 - conf))[..., None]
    inside = (
        (observed[..., 0] >= 0.0)
        & (observed[..., 0] < camera.width)
        & (observed[..., 1] >= 0.0)
        & (observed[..., 1] < camera.height)
        & np.all(np.isfinite(observed), axis=-1)
    )
    keypoints = np.empty(uv.shape[:-1] + (3,), dtype=np.float32)
    keypoints[..., :2] = observed
    keypoints[..., 2] = np.where(inside, conf, 0.0)
    return keypoints


def noise_bound(confidence: np.ndarray, settings: SynthSettings) -> np.ndarray:
    """Largest possible pixel offset (per coordinate) of an observed keypoint of ``confidence``."""
    return settings.noise_clip * settings.noise_px * (1.5 - np.asarray(confidence, dtype=float))


# --- helpers ---------------------------------------------------------------------------


def _truncated_normal(rng: np.random.Generator, size: tuple[int, ...], std: float) -> np.ndarray:
    return np.clip(rng.standard_normal(size), -STYLE_CLIP, STYLE_CLIP) * std


def _stable_hash(text: str) -> int:
    return zlib.crc32(text.encode("utf-8"))


def _vary_shape(shape: HandShape, rng: np.random.Generator, rel_std: float) -> HandShape:
    """Per-subject proportions on top of the overall scale.

    Each bone length and the palm's width (x) and length (y) change by a factor
    ``1 + e`` (``e`` normal with ``rel_std``, truncated at 2.5 std); each finger's fan
    angle about the palm normal by up to a few degrees. The palm scaling is linear, so
    the palm centre stays the origin as the model defines it.
    """
    arrays = shape.to_arrays()
    lengths = arrays["bone_lengths"] * (1.0 + _truncated_normal(rng, arrays["bone_lengths"].shape, rel_std))
    palm = np.array([1.0, 1.0, 1.0])
    palm[:2] += _truncated_normal(rng, (2,), rel_std)
    fan = np.zeros(5)
    fan[1:] = _truncated_normal(rng, (4,), np.deg2rad(100.0 * rel_std))
    rest = matrix_to_rotvec(rot_z(fan) @ rotvec_to_matrix(arrays["rest_rotvecs"]))
    return HandShape(
        wrist=arrays["wrist"] * palm,
        bases=arrays["bases"] * palm,
        rest_rotvecs=rest,
        bone_lengths=lengths,
        joint_tilts=arrays["joint_tilts"],
    )

