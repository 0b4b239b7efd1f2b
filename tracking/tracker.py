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
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from handreplay.tracking.angle_prior import FilterStep
from handreplay.tracking.hand_model import N_FINGER_ANGLES, N_KEYPOINTS, N_POSE
from handreplay.tracking.motion_model import MotionModel

MODEL_FREE = "free"


@dataclass(frozen=True)
class Observation:
    """One frame's 2D keypoints: pixels (21, 2) and confidences (21,); confidence 0 = not visible."""

    keypoints: np.ndarray
    confidence: np.ndarray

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
    """A particle filter's state after one step (all arrays have N rows).

    ``poses`` (N, 27) are full poses (action particles' angles are their model's pose at
    their phase and latent), ``weights`` (N,) sum to one, ``model_ids`` (N,) int (0 free,
    k the k-th action), ``phases`` (N,) (NaN on free particles), ``latents`` (N, q_max)
    (NaN-padded; NaN on free particles); ``ess`` the effective sample size before
    resampling and ``resampled`` whether this step resampled.
    """

    poses: np.ndarray
    weights: np.ndarray
    model_ids: np.ndarray
    phases: np.ndarray
    latents: np.ndarray
    ess: float
    resampled: bool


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
class Estimate:
    """What a tracker reports for one frame.

    ``pose`` (27,), ``joints`` (21, 3) metres in the camera frame and ``keypoints`` (21, 2)
    pixels are the estimate; ``model`` the model it comes from, with its ``phase`` (NaN when
    free) and ``latent`` (q,) (empty when free). ``particles`` is set by particle filters,
    ``fits`` (model name -> ModelFit) by least-squares trackers, ``prior_step`` by trackers that
    filter under the learnt pose prior.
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
