"""The trackers by name: ``pf``, ``lm`` (with the learnt priors) and ``pf-free``, ``lm-free`` (without), and variants.

``pf`` and ``lm`` filter their estimate under the learnt pose prior on every frame
(``tracking.prior_fusion``: the angles' Gauss-Markov prior with full covariances, the
global pose's random walk, the angles' regime refined by the switching posterior). The
variants keep the thesis's trackers and the ablation reachable by name (``VARIANTS``):
``pf-thesis`` / ``lm-thesis`` are the thesis's method as this project first built it (the
decided action's prior fused only while an action is decided, or particles on the model
surface); ``lm-angles`` filters the angles alone (pooled prior, the fit's global pose),
``lm-angles+pose`` adds the global pose's random walk, ``lm-angles+action`` the regime
refined by the switching posterior; ``lm`` has all three.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape
from handreplay.tracking.motion_model import MotionModel
from handreplay.tracking.pose_prior import PosePrior
from handreplay.tracking.switching import SwitchingSettings
from handreplay.tracking.tracker import Tracker

VARIANTS: dict[str, tuple[str, dict[str, object]]] = {
    "pf-thesis": ("pf", {"prior": "thesis"}),
    "lm-thesis": ("lm", {"prior": "thesis"}),
    "lm-angles": ("lm", {"global_motion": "fit", "regime": "pooled"}),
    "lm-angles+pose": ("lm", {"regime": "pooled"}),
    "lm-angles+action": ("lm", {"global_motion": "fit"}),
}
"""Variant name -> (base tracker, settings that differ from its defaults)."""
MAIN_TRACKERS = ("pf", "lm", "pf-free", "lm-free")
"""The four trackers a sweep runs unless told otherwise."""
TRACKERS = (*MAIN_TRACKERS, *VARIANTS)
"""Tracker names, as ``replay run --tracker`` takes them."""
DEFAULT_PARTICLES = 1000


def uses_priors(name: str) -> bool:
    """Whether tracker ``name`` needs action priors."""
    _check_name(name)
    return not name.endswith("-free")


def _check_name(name: str) -> None:
    if name not in TRACKERS:
        raise ValueError(f"unknown tracker {name!r} (one of {', '.join(TRACKERS)})")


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
) -> Tracker:
    """A tracker ready to ``start``.

    Parameters
    ----------
    name : str
        One of ``TRACKERS``: ``pf`` / ``lm`` (particle filter / Levenberg-Marquardt with action
        priors) or ``pf-free`` / ``lm-free`` (free motion only); docs/TRACKERS.md.
    camera : Camera
        The recording's pinhole camera.
    shape : HandShape
        The hand's bone lengths.
    models : mapping of str to MotionModel, optional
        The action priors' motion models (``Priors.models()``); required exactly when
        ``uses_priors(name)``.
    rng : numpy.random.Generator
        The tracker's random stream (``replay.runner.rngs(seed)[0]`` in a run).
    n_particles : int
        Particles of the pf trackers.
    switching : SwitchingSettings, optional
        The model-switching criterion's settings (default: its defaults).
    pose_prior : PosePrior, optional
        The learnt pose prior (``Priors.pose_prior()``) that ``pf`` and ``lm`` filter their
        estimate under; required by the trackers with priors except ``pf-thesis`` and ``lm-thesis``.

    Returns
    -------
    Tracker
        Call ``start(observation)`` on the first frame, then ``step(observation)``; each returns
        an ``Estimate``.

    Raises
    ------
    ValueError
        For an unknown name, or priors missing for a tracker that needs them.
    """
    _check_name(name)
    if uses_priors(name) and not models:
        raise ValueError(f"tracker {name!r} needs action priors")
    if not uses_priors(name):
        models = None
        pose_prior = None
    base, options = VARIANTS.get(name, (name, {}))
    if base.startswith("pf"):
        from handreplay.tracking.particle_filter import ParticleFilter

        return ParticleFilter(camera, shape, models, rng, name=name, n_particles=n_particles, switching=switching,
                              pose_prior=pose_prior, **options)  # type: ignore[arg-type]
    from handreplay.tracking.lm_tracker import LMTracker

    return LMTracker(camera, shape, models, name=name, switching=switching, pose_prior=pose_prior,
                     **options)  # type: ignore[arg-type]
