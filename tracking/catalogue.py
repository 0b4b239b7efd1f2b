"""The trackers by name (``TrackerInfo``, ``DESCRIPTIONS``), the hand-shape sources and the default particle
count: what a run can be asked for, as plain data.

This module imports nothing of numpy's world, so that the command lines' ``--help`` and their argument
checks (a mistyped tracker name) answer at once (issue 26); ``tracking.registry`` builds the trackers from
these descriptions and checks every description's settings when it is imported.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from handreplay.tracking.tracker_settings import LMSettings, PFSettings

FAMILY_NAMES = ("pf", "lm")
"""The tracker families (``tracking.registry.FAMILIES`` maps each to its settings)."""
DEFAULT_PARTICLES = 1000
"""Particles of pf and pf-free unless told otherwise (``PFSettings.n_particles``)."""
SHAPE_SOURCES = ("recording", "default", "estimate")
"""What ``--shape`` takes: the recording's own shape, the default adult hand, or estimated from the keypoints."""


@dataclass(frozen=True)
class TrackerInfo:
    """What a tracker name stands for: the family that runs it, with or without action priors, the settings
    it changes from the family's defaults, and a line for ``--help``. The capabilities follow from these."""

    name: str
    family: str
    """A key of ``FAMILIES``."""
    uses_priors: bool
    """Whether it runs with the action priors (a priors file: its motion models and pose prior)."""
    description: str
    """One line for ``replay run --help``."""
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """Its settings that differ from the family's defaults (``settings()``)."""

    def __post_init__(self) -> None:
        if self.family not in FAMILY_NAMES:
            raise ValueError(f"tracker {self.name!r}: family must be one of {', '.join(FAMILY_NAMES)}, "
                             f"got {self.family!r}")
        object.__setattr__(self, "overrides", MappingProxyType(dict(self.overrides)))
        if not _TABLE_CHECKED_BY_REGISTRY:
            self.settings()  # a misspelt or out-of-range override fails here, when the tracker is declared

    def settings(self, **overrides: Any) -> PFSettings | LMSettings:
        """The settings it runs with: the family's defaults, its ``overrides``, then the ones given here."""
        from handreplay.tracking.registry import FAMILIES  # the settings load numpy: not for --help

        settings_type = FAMILIES[self.family]
        return settings_type(**{**self.overrides, **overrides})

    @property
    def has_particles(self) -> bool:
        """Whether each estimate carries the particle cloud (``Estimate.particles``)."""
        return self.family == "pf"

    @property
    def has_fits(self) -> bool:
        """Whether each estimate carries each model's fit (``Estimate.fits``)."""
        return self.family == "lm"

    @property
    def needs_pose_prior(self) -> bool:
        """Whether it filters its estimate under the learnt pose prior (``prior="filter"``), which it then needs."""
        return self.uses_priors and self.settings().prior == "filter"

    @property
    def can_smooth(self) -> bool:
        """Whether ``--smooth`` applies: the smoother runs backward over the learnt prior's filter steps."""
        return self.needs_pose_prior


# The table below is checked when tracking.registry is imported (its settings load numpy); any other
# TrackerInfo is checked as it is made.
NEVER_ASIDE = 1e12
"""``step_aside`` of the ablation variants: a Mahalanobis distance no posture reaches, so the prior is never
inflated (finite, so that a run's lineage stays plain JSON)."""
_TABLE_CHECKED_BY_REGISTRY = True
DESCRIPTIONS: dict[str, TrackerInfo] = {info.name: info for info in (
    TrackerInfo("pf", "pf", True, "particle filter with the action priors, filtered under the learnt pose prior"),
    TrackerInfo("lm", "lm", True, "Levenberg-Marquardt fits with the action priors, filtered under the learnt pose "
                                  "prior"),
    TrackerInfo("pf-free", "pf", False, "particle filter without priors: free motion only"),
    TrackerInfo("lm-free", "lm", False, "Levenberg-Marquardt free fit without priors (the baseline)"),
    TrackerInfo("pf-thesis", "pf", True, "the thesis's particle filter: action particles on the model surface",
                {"prior": "thesis"}),
    TrackerInfo("lm-thesis", "lm", True, "the thesis's lm: the decided action's prior, fused only while an action is "
                                         "decided", {"prior": "thesis"}),
    TrackerInfo("lm-angles", "lm", True, "lm filtering the angles alone (pooled prior, the fit's global pose)",
                {"global_motion": "fit", "regime": "pooled"}),
    TrackerInfo("lm-angles+pose", "lm", True, "lm-angles and the global pose's random walk", {"regime": "pooled"}),
    TrackerInfo("lm-angles+action", "lm", True, "lm-angles and the regime refined by the switching posterior",
                {"global_motion": "fit"}),
    TrackerInfo("lm-no-aside", "lm", True, "lm whose prior never steps aside for a posture it does not explain",
                {"step_aside": NEVER_ASIDE}),
    TrackerInfo("pf-no-aside", "pf", True, "pf whose prior never steps aside for a posture it does not explain",
                {"step_aside": NEVER_ASIDE}),
)}
"""Tracker name -> its description: every tracker ``replay run --tracker`` takes, one line each."""
_TABLE_CHECKED_BY_REGISTRY = False
MAIN_TRACKERS = ("pf", "lm", "pf-free", "lm-free")
"""The four trackers a sweep runs unless told otherwise."""
TRACKERS = tuple(DESCRIPTIONS)
"""Tracker names, as ``replay run --tracker`` takes them."""
