"""The interface every tracker implements, and what one tracking step returns (pure numerics).

A tracker is built from the camera, the subject's hand shape, the action models (none for
the prior-free trackers), its settings and a ``numpy.random.Generator`` (all of its
randomness; never numpy's global state). ``start(observation)`` initialises it from the first
observation and ``step(observation)`` consumes each later frame; both return an ``Estimate``
with the tracker's internal state of that frame (the particle cloud, or the per-model fits),
so a replay can log everything without reaching into the tracker.

Model names: ``MODEL_FREE`` ("free") and then the action names in the order of the models
mapping; ``model_id`` 0 is free and ``k >= 1`` is the k-th action.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import N_FINGER_ANGLES, N_KEYPOINTS, N_POSE, HandShape
from handreplay.tracking.motion_model import MotionModel
from handreplay.tracking.pose_prior import FilterStep
from handreplay.tracking.rig import RigCamera

MODEL_FREE = "free"


@dataclass(frozen=True)
class Observation:
    """One frame's 2D keypoints: pixels (21, 2) and confidences (21,); confidence 0 = not visible.

    A frame of a rig of cameras is camera 0's observation with the further cameras' in ``views``,
    each with its ``camera`` (intrinsics and pose in the rig frame): the trackers fuse them all
    (``tracking.views``). ``keypoints``, ``confidence``, ``visible`` are camera 0's.
    """

    keypoints: np.ndarray
    confidence: np.ndarray
    camera: RigCamera | None = None
    """The camera this view comes from (cameras 1, 2, ... of a rig); None for camera 0, the tracker's own."""
    views: tuple[Observation, ...] = ()
    """The same frame as cameras 1, 2, ... saw it, each with its ``camera``; empty for one camera."""

    def __post_init__(self) -> None:
        kp = np.asarray(self.keypoints, dtype=float)
        conf = np.asarray(self.confidence, dtype=float)
        if kp.shape != (N_KEYPOINTS, 2) or conf.shape != (N_KEYPOINTS,):
            raise ValueError(f"observation must be (21, 2) keypoints and (21,) confidences, got {kp.shape}, {conf.shape}")
        if not np.all(np.isfinite(conf)) or np.any((conf < 0) | (conf > 1)):
            raise ValueError("confidences must be finite and in [0, 1]")
        visible = conf > 0
        if not np.all(np.isfinite(kp[visible])):
            raise ValueError("visible keypoints must be finite")
        # Hidden keypoints' x, y are ignored: zero them so no NaN reaches the numerics.
        object.__setattr__(self, "keypoints", np.where(visible[:, None], kp, 0.0))
        object.__setattr__(self, "confidence", conf)

    @classmethod
    def from_array(cls, keypoints: np.ndarray, hidden: np.ndarray | None = None) -> Observation:
        """From a recording's (21, 3) [x, y, confidence] array; ``hidden`` (21,) bool forces confidence 0."""
        kp = np.asarray(keypoints, dtype=float)
        conf = kp[:, 2].copy()
        if hidden is not None:
            conf[np.asarray(hidden, dtype=bool)] = 0.0
        return cls(kp[:, :2], conf)

    def reweighted(self, confidence: np.ndarray) -> Observation:
        """The same keypoints with ``confidence`` (21,), which the caller guarantees is in [0, 1] and
        positive exactly where this observation's is (no checks: a per-frame step of the trackers)."""
        out = object.__new__(Observation)
        object.__setattr__(out, "keypoints", self.keypoints)
        object.__setattr__(out, "confidence", confidence)
        object.__setattr__(out, "camera", self.camera)
        object.__setattr__(out, "views", self.views)
        return out

    def with_views(self, views: tuple[Observation, ...]) -> Observation:
        """This observation (camera 0's) with the further cameras' ``views`` (each with its ``camera``)."""
        if any(view.camera is None or view.views for view in views):
            raise ValueError("each further view needs its camera and no views of its own")
        out = self.reweighted(self.confidence)
        object.__setattr__(out, "views", tuple(views))
        return out

    @property
    def all_views(self) -> tuple[Observation, ...]:
        """Every camera's observation, camera 0's (this one) first."""
        return (self, *self.views)

    @property
    def any_visible(self) -> bool:
        """Whether any camera sees a keypoint."""
        return any(bool(view.visible.any()) for view in self.all_views)

    @property
    def visible(self) -> np.ndarray:
        """(21,) bool: keypoints the tracker may use."""
        return self.confidence > 0

    @property
    def n_visible(self) -> int:
        return int(np.count_nonzero(self.confidence > 0))


@dataclass(frozen=True)
class Decision:
    """The switching criterion's verdict on one frame, with the evidence behind it.

    ``log_evidence`` is each model's log-likelihood of this frame's observation (the
    frame-local evidence the tracker measured); ``posterior`` the model probabilities after
    the criterion's recursion over frames; ``reason`` says why ``model`` was chosen.
    """

    model: str
    previous: str
    reason: str
    log_evidence: dict[str, float]
    posterior: dict[str, float]

    @property
    def switched(self) -> bool:
        return self.model != self.previous


@dataclass(frozen=True)
class ParticleCloud:
    """A particle filter's state after one step, or the heaviest particles of it (``heaviest``).

    All arrays have one row per particle held here: ``poses`` (n, 27) are full poses (action
    particles' angles are their model's pose at their phase and latent), ``weights`` (n,)
    the normalised weights in the whole cloud (they sum to one when all are here),
    ``model_ids`` (n,) int (0 free, k the k-th action), ``phases`` (n,) (NaN on free
    particles), ``latents`` (n, q_max) (NaN-padded; NaN on free particles); ``ess`` the
    effective sample size before resampling and ``resampled`` whether this step resampled.
    A selection says what it is part of: ``n_particles`` the size of the whole cloud and
    ``indices`` (n,) the rows it keeps (ascending), both ``None`` when every particle is here;
    ``model_mass`` and ``model_count`` (one per model, ``heaviest`` fills them) each model's total
    weight and number of particles in the whole cloud.
    """

    poses: np.ndarray
    weights: np.ndarray
    model_ids: np.ndarray
    phases: np.ndarray
    latents: np.ndarray
    ess: float
    resampled: bool
    n_particles: int | None = None
    indices: np.ndarray | None = None
    model_mass: np.ndarray | None = None
    model_count: np.ndarray | None = None

    @property
    def size(self) -> int:
        """Particles in the whole cloud (``n_particles`` for a selection)."""
        return len(self.weights) if self.n_particles is None else int(self.n_particles)

    def heaviest(self, k: int, per_model: int, n_models: int) -> ParticleCloud:
        """The ``k`` heaviest particles, at least ``per_model`` of each model that has particles
        (all of a model that has fewer; fewer per model where ``per_model`` times the models present
        exceeds ``k``), in their order in the cloud; ties go to the lower row. The whole cloud's
        per-model mass and counts (``n_models`` models) come with it. ``k >= `` the cloud's size keeps
        every particle."""
        if self.indices is not None:
            raise ValueError("heaviest() takes a whole cloud, not a selection")
        n = len(self.weights)
        ids = np.asarray(self.model_ids, dtype=np.int64)
        w = np.asarray(self.weights, dtype=float)
        mass = np.bincount(ids, weights=w, minlength=n_models)
        count = np.bincount(ids, minlength=n_models)
        if k >= n:
            return replace(self, model_mass=mass, model_count=count)
        else:
            order = np.lexsort((np.arange(n), -w))  # heaviest first, ties by row
            present = np.flatnonzero(count)
            floor = min(per_model, k // max(present.size, 1))
            rank = np.empty(n, dtype=np.int64)
            # rank of each particle within its model, in weight order
            ranked_ids = ids[order]
            for m in present:
                rank[order[ranked_ids == m]] = np.arange(count[m])
            chosen = np.zeros(n, dtype=bool)
            chosen[rank < floor] = True
            rest = order[~chosen[order]][: k - int(chosen.sum())]
            chosen[rest] = True
            keep = np.flatnonzero(chosen)
        return ParticleCloud(poses=self.poses[keep], weights=w[keep], model_ids=ids[keep], phases=self.phases[keep],
                             latents=self.latents[keep], ess=self.ess, resampled=self.resampled, n_particles=n,
                             indices=keep, model_mass=mass, model_count=count)


@dataclass(frozen=True)
class ModelFit:
    """One model's best explanation of a frame (a Levenberg-Marquardt tracker's per-model fit)."""

    pose: np.ndarray
    """(27,) fitted pose."""
    cost: float
    """Final value of the model's objective (data, prior and temporal terms)."""
    data_cost: float
    """The keypoint (data) part of ``cost``."""
    phase: float = float("nan")
    latent: np.ndarray = field(default_factory=lambda: np.zeros(0))
    iterations: int = 0


@dataclass(frozen=True)
class ShapeChange:
    """The hand shape a tracker uses from this frame on (``tracking.supervisor``).

    ``source``: ``recording`` (the recording's ``/hand/shape``), ``default`` (the default adult
    hand) or ``estimate`` (from the keypoints, ``tracking.shape_fit``); ``coordinates`` the shape
    model's [log hand length, proportions] where it comes from the model. The remaining fields
    describe the bundle adjustment behind an estimated update (NaN / empty on the first frame).
    """

    shape: HandShape
    source: str
    coordinates: np.ndarray | None = None
    frames: int = 0
    """Frames all bundle adjustments so far used."""
    pixel_error: float = float("nan")
    """Mean pixel error of the last window's visible keypoints after the adjustment."""
    start_pixel_error: float = float("nan")
    """The same with the previous shape and the tracker's poses."""
    posterior_std_ratio: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Per proportion: posterior std / prior std (1: the keypoints have not told it apart)."""


@dataclass(frozen=True)
class Recovery:
    """A lost track detected on this frame and what replaced it (``tracking.track_recovery``).

    ``reason`` names the check that fired (``residual``, ``coverage``, ``implausible``, ``periodic``);
    ``pose`` is the pose the track continues from (the frame's estimate); the costs are this frame's
    robust keypoint cost (``keypoint_fit.log_likelihood``, negated) of the tracker's estimate and of
    the hypothesis kept; ``hypotheses`` how many poses were compared.
    """

    reason: str
    pose: np.ndarray
    previous_pose: np.ndarray
    cost_before: float
    cost_after: float
    pixel_error_before: float
    pixel_error_after: float
    hypotheses: int
    detail: str = ""


@dataclass(frozen=True)
class Estimate:
    """What a tracker reports for one frame.

    ``pose`` (27,), ``joints`` (21, 3) metres in the camera frame and ``keypoints`` (21, 2)
    pixels are the estimate; ``model`` the model it comes from, with its ``phase`` (NaN when
    free) and ``latent`` (q,) (empty when free). ``particles`` is set by particle filters,
    ``fits`` (model name -> ModelFit) by least-squares trackers; ``prior_step`` by trackers that
    filter under the learnt pose prior; ``shape_change`` and ``recovery`` by ``tracking.supervisor``.
    """

    pose: np.ndarray
    joints: np.ndarray
    keypoints: np.ndarray
    model: str
    phase: float
    latent: np.ndarray
    decision: Decision
    particles: ParticleCloud | None = None
    fits: Mapping[str, ModelFit] | None = None
    prior_step: FilterStep | None = None
    """The learnt prior's filter step of this frame (trackers with ``prior="filter"``): what smoothing needs."""
    shape_change: ShapeChange | None = None
    """Set on the frames where the tracker's hand shape changes (the first and each update)."""
    recovery: Recovery | None = None
    """Set on the frames where a lost track was detected and recovered."""

    def __post_init__(self) -> None:
        if np.shape(self.pose) != (N_POSE,) or np.shape(self.joints) != (N_KEYPOINTS, 3):
            raise ValueError(f"estimate must be a (27,) pose and (21, 3) joints, got {np.shape(self.pose)}, "
                             f"{np.shape(self.joints)}")


def check_action_models(models: Mapping[str, MotionModel] | None) -> dict[str, MotionModel]:
    """The action models as a dict; ``ValueError`` when one is called "free" or does not model the 20 finger angles."""
    checked = dict(models or {})
    for name, model in checked.items():
        if name == MODEL_FREE:
            raise ValueError(f"an action may not be called {MODEL_FREE!r}")
        if model.dim != N_FINGER_ANGLES:
            raise ValueError(f"model {name!r} has dimension {model.dim}, expected {N_FINGER_ANGLES} finger angles")
    return checked


class Tracker(Protocol):
    """What ``replay run`` drives. Implementations store their settings in the constructor."""

    name: str
    model_names: tuple[str, ...]
    """("free", action names...) in model-id order."""

    def start(self, observation: Observation) -> Estimate:
        """Initialise from the first frame (no ground truth) and return its estimate."""
        ...

    def step(self, observation: Observation) -> Estimate:
        """Consume the next frame and return its estimate."""
        ...

    def settings(self) -> dict[str, object]:
        """Every setting that changes the output, JSON-serialisable (recorded in the run)."""
        ...


class RelocatableTracker(Tracker, Protocol):
    """A tracker that ``tracking.supervisor`` can drive: its camera and shape, and a way to move its track."""

    camera: Camera
    shape: HandShape
    """The hand shape it uses; read afresh on every step."""

    def relocate(self, pose: np.ndarray, shape: HandShape | None = None) -> None:
        """Continue the track from ``pose`` (27,) (under ``shape`` when given) on the next step."""
        ...
