"""The trackers by name, each described once in ``DESCRIPTIONS``: what it is built from and what it can do.

``pf`` and ``lm`` filter their estimate under the learnt pose prior on every frame
(``tracking.prior_fusion``: the angles' Gauss-Markov prior with full covariances, the
global pose's random walk, the angles' regime refined by the switching posterior); ``pf-free``
and ``lm-free`` use no priors. The variants keep the thesis's trackers and the ablation
reachable by name (``VARIANTS``): ``pf-thesis`` / ``lm-thesis`` are the thesis's method as this
project first built it (the decided action's prior fused only while an action is decided, or
particles on the model surface); ``lm-angles`` filters the angles alone (pooled prior, the
fit's global pose), ``lm-angles+pose`` adds the global pose's random walk, ``lm-angles+action``
the regime refined by the switching posterior; ``lm`` has all three.

A tracker's capabilities (particles or fits, priors, smoothing) are read from its description
(``describe(name)``), never from its name. Adding a tracker is one ``TrackerInfo`` line in
``DESCRIPTIONS`` (``tracking/catalogue.py``, which imports nothing heavy so that the command lines'
help answers at once; a family and the settings it changes; docs/TRACKERS.md); a new setting goes
into ``tracking.tracker_settings``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.catalogue import (
    DEFAULT_PARTICLES,
    DESCRIPTIONS,
    MAIN_TRACKERS,
    TRACKERS,
    TrackerInfo,
)
from handreplay.tracking.hand_model import HandShape
from handreplay.tracking.motion_model import MotionModel
from handreplay.tracking.pose_prior import PosePrior
from handreplay.tracking.switching import SwitchingSettings
from handreplay.tracking.tracker import RelocatableTracker
from handreplay.tracking.tracker_settings import LMSettings, PFSettings

FAMILIES: dict[str, type] = {"pf": PFSettings, "lm": LMSettings}
"""Family -> its settings: ``pf`` is ``tracking.particle_filter.ParticleFilter`` (an estimate carries the
particle cloud), ``lm`` is ``tracking.lm_tracker.LMTracker`` (an estimate carries each model's fit)."""

for _info in DESCRIPTIONS.values():
    _info.settings()  # a misspelt or out-of-range override fails here, at import, not on a run
VARIANTS: dict[str, tuple[str, dict[str, object]]] = {
    name: (info.family, dict(info.overrides)) for name, info in DESCRIPTIONS.items() if name not in MAIN_TRACKERS}
"""Variant name -> (base tracker, settings that differ from its defaults); read from ``DESCRIPTIONS``."""


def describe(name: str) -> TrackerInfo:
    """The description of tracker ``name``; ``ValueError`` naming the known trackers for an unknown one."""
    try:
        return DESCRIPTIONS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown tracker {name!r} (one of {', '.join(TRACKERS)})") from None


def uses_priors(name: str) -> bool:
    """Whether tracker ``name`` needs action priors (``describe(name).uses_priors``)."""
    return describe(name).uses_priors


def make_tracker(
    name: str,
    camera: Camera,
    shape: HandShape,
    models: Mapping[str, MotionModel] | None,
    rng: np.random.Generator,
    *,
    n_particles: int = DEFAULT_PARTICLES,
    switching: SwitchingSettings | None = None,
    pose_prior: PosePrior | None = None,
    **overrides: Any,
) -> RelocatableTracker:
    """A tracker ready to ``start``, built from its description (``describe(name)``).

    Parameters
    ----------
    name : str
        One of ``TRACKERS``: ``pf`` / ``lm`` (particle filter / Levenberg-Marquardt with action
        priors) or ``pf-free`` / ``lm-free`` (free motion only), or a variant; docs/TRACKERS.md.
    camera : Camera
        The recording's pinhole camera.
    shape : HandShape
        The hand's bone lengths.
    models : mapping of str to MotionModel, optional
        The action priors' motion models (``Priors.models()``); required exactly when
        ``describe(name).uses_priors``.
    rng : numpy.random.Generator
        The tracker's random stream (``replay.runner.rngs(seed)[0]`` in a run).
    n_particles : int
        Particles of the pf trackers.
    switching : SwitchingSettings, optional
        The model-switching criterion's settings (default: its family's).
    pose_prior : PosePrior, optional
        The learnt pose prior (``Priors.pose_prior()``) that ``pf`` and ``lm`` filter their
        estimate under; required where ``describe(name).needs_pose_prior``.
    **overrides
        Settings of the family (``tracker_settings.PFSettings`` / ``LMSettings``) that differ from
        what the tracker name stands for.

    Returns
    -------
    Tracker
        Call ``start(observation)`` on the first frame, then ``step(observation)``; each returns
        an ``Estimate``.

    Raises
    ------
    ValueError
        For an unknown name, or priors missing for a tracker that needs them.
    TypeError
        For an override that is no setting of the tracker's family.
    """
    info = describe(name)
    if info.uses_priors and not models:
        raise ValueError(f"tracker {name!r} needs action priors")
    if not info.uses_priors:
        models = None
        pose_prior = None
    if info.has_particles:
        from handreplay.tracking.particle_filter import ParticleFilter  # loads scipy: only when a tracker is built

        pf_settings = info.settings(**overrides)
        assert isinstance(pf_settings, PFSettings)
        return ParticleFilter(camera, shape, models, rng, name=name, pose_prior=pose_prior,
                              settings=pf_settings, n_particles=n_particles, switching=switching)
    from handreplay.tracking.lm_tracker import LMTracker

    lm_settings = info.settings(**overrides)
    assert isinstance(lm_settings, LMSettings)
    return LMTracker(camera, shape, models, name=name, pose_prior=pose_prior, settings=lm_settings,
                     switching=switching)


_SUPERVISED_KERNELS = frozenset({
    "hand.apply_increment", "hand.forward_kinematics", "hand.jacobian", "hand.project", "least_squares.damped_step",
    "least_squares.lm_update", "least_squares.normal_equations", "likelihood.keypoint_errors"})
"""What every tracker's steps reach as ``replay run`` drives them (``tracking.supervisor``): the kinematics, the
Levenberg-Marquardt core (lm's fits; pf's start, recovery and shape fits) and the keypoint likelihood."""
_FAMILY_KERNELS = {
    "pf": frozenset({"likelihood.project_log_likelihood", "particle.model_log_mass", "particle.pf_dynamics",
                     "particle.pf_shift_terms"}),
    "lm": frozenset(),
}
"""What a family's own step adds (``particle_filter``; ``lm_tracker``'s free fit is the LM core)."""
_PRIOR_KERNELS = {
    "pf": frozenset({"motion.action_pose"}),
    "lm": frozenset({"motion.action_pose", "action_fit.action_fit_terms"}),
}
"""What the action priors add: the motion models' poses, and lm's action fits."""
_POSE_PRIOR_KERNELS = {
    "pf": frozenset({"particle.pf_refine", "particle.pf_refine_terms"}),
    "lm": frozenset(),
}
"""What filtering under the learnt pose prior adds to a family: pf's refinement of the particles under it."""
_POSE_FILTER_KERNELS = frozenset({
    "pose_filter.effective_parameters", "pose_filter.filter_gate", "pose_filter.filter_predict",
    "pose_filter.filter_update", "pose_filter.gauss_markov_transition", "pose_filter.mixture_regime"})
"""The pose prior's filter and its regimes (``pose_prior``, ``prior_fusion``)."""
_VIEWS_KERNELS = frozenset({"particle.views_refine", "particle.views_refine_terms", "hand.pose_difference"})
"""What fusing further cameras adds (``tracking.views``)."""


def reached_kernels(name: str, *, views: int = 1) -> frozenset[str]:
    """The compiled kernels (``kernels.jit.kernel_name``: ``"particle.pf_refine"``) that tracker ``name``'s steps
    call, fusing ``views`` cameras, as ``replay run`` drives it; their callees compile inside them
    (``kernels.jit.with_callees``). What a first run's announcement counts (``replay.runner.warm_up``): lm-free
    reaches 8 of the 33 kernels, not pf's refinement or the pose prior's filter. Read from the family and
    ``describe(name)``, never the name; ``tests/test_registry.py`` checks every tracker's warm-up stays inside."""
    info = describe(name)
    reached = _SUPERVISED_KERNELS | _FAMILY_KERNELS[info.family]
    if info.uses_priors:
        reached |= _PRIOR_KERNELS[info.family]
    if info.needs_pose_prior:
        reached |= _POSE_PRIOR_KERNELS[info.family] | _POSE_FILTER_KERNELS
    if views > 1:
        reached |= _VIEWS_KERNELS
    return reached
