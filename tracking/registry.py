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
