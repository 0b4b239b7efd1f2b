"""The trackers' settings, each declared once: ``LMSettings`` and ``PFSettings`` (frozen dataclasses).

A setting is a field here, with its default, its docstring line and its check; ``LMTracker`` and
``ParticleFilter`` take one of these (or keyword overrides of it) and read the fields as attributes.
A tracker's ``settings()``, recorded in its run's lineage, is ``tracker_settings`` of these fields:
the run id hashes it (``replay.run_lineage.run_id``), so a setting declared here reaches the id by
construction and two runs that differ in any one of them never share an id (a resumed sweep would
otherwise take one's file for the other's).

Two kinds of settings have no effect on some trackers and are left out of their ``settings()``, as
they always were, so that those runs keep their ids: ``needs="actions"`` (``prior``) does nothing
without action models (``lm-free``, ``pf-free``), and ``needs="filter"`` (the learnt prior's
filter: ``global_motion``, ``regime``, ...) does nothing unless there are action models and
``prior="filter"``.

Adding a setting: a field in the class, with its default and a docstring line (``setting(...)``
where it has choices or ``needs``), its range check in ``__post_init__`` where the type says too
little, and the tracker reads it as ``self.NAME``. Nothing else: ``settings()`` and the run id
follow, and tests/test_registry.py checks that it changes the run id.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from dataclasses import Field, asdict, dataclass, field, fields, replace
from typing import Any, TypeVar

import numpy as np

from handreplay.tracking.catalogue import DEFAULT_PARTICLES
from handreplay.tracking.keypoint_fit import DEFAULT_SIGMA_PX
from handreplay.tracking.pose_prior import MOTIONS
from handreplay.tracking.prior_fusion import REGIMES
from handreplay.tracking.switching import SwitchingSettings

_S = TypeVar("_S", "LMSettings", "PFSettings")
"""A tracker family's settings class."""

PRIORS = ("filter", "thesis")
"""``prior``: the learnt pose prior's filter on every frame, or the thesis's fusion while an action is decided."""
SUPERVISE = ("estimate", "fit")
"""``supervise``: what the supervisor's outlier gate and lost-track recovery judge of an ``lm`` with priors: its
estimate (the free fit under the prior), or its free fit, which its track continues from."""
NEEDS = ("actions", "filter")
"""Where a setting has an effect (``setting(needs=...)``): with action models, or under the learnt prior's filter."""
PF_SWITCHING = SwitchingSettings(temperature=1.0, enter_threshold=0.6, min_frames=1)
"""The particle filter's switching settings unless given: its Laplace evidence is steadier than a particle
average, so it needs less tempering and hysteresis (tuned on recordings/train; see bench_pf.py)."""


def setting(default: Any, *, choices: Sequence[str] = (), needs: str | None = None, quiet: bool = False) -> Any:
    """A settings field: its default, the strings it may take (``choices``), where it has an effect
    (``needs``: one of ``NEEDS``; None: on every tracker of its family) and whether ``settings()`` leaves it out
    at its default (``quiet``: a setting added after runs were recorded whose default is what those runs did,
    so that they keep their run ids)."""
    if needs is not None and needs not in NEEDS:
        raise ValueError(f"needs must be one of {', '.join(NEEDS)}, got {needs!r}")
    return field(default=default, metadata={"choices": tuple(choices), "needs": needs, "quiet": quiet})


def _normalise(config: Any) -> None:
    """Give every field of ``config`` its declared type (so ``sigma_px=2`` records 2.0, as before);
    ``ValueError`` for a value of the wrong kind or a string outside the field's choices."""
    for f in fields(config):
        value = getattr(config, f.name)
        if f.type == "float":
            if not isinstance(value, numbers.Real):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            value = float(value)
        elif f.type == "int":
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                raise ValueError(f"{f.name} must be an integer, got {value!r}")
            value = int(value)
        elif f.type == "bool":
            value = bool(value)
        elif f.type == "str":
            choices = f.metadata.get("choices", ())
            if choices and value not in choices:
                raise ValueError(f"{f.name} must be one of {', '.join(choices)}, got {value!r}")
            value = str(value)
        elif f.type == "SwitchingSettings" and not isinstance(value, SwitchingSettings):
            raise ValueError(f"{f.name} must be SwitchingSettings, got {value!r}")
        object.__setattr__(config, f.name, value)


def _check_positive(config: Any, names: Sequence[str]) -> None:
    for name in names:
        value = getattr(config, name)
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive and finite, got {value!r}")


def _check_within(config: Any, names: Sequence[str], lo: float, hi: float) -> None:
    for name in names:
        value = getattr(config, name)
        if not lo <= value <= hi:
            raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {value!r}")


def _check_at_least(config: Any, names: Sequence[str], lo: float, *, finite: bool = True) -> None:
    for name in names:
        value = getattr(config, name)
        if not (value >= lo and (np.isfinite(value) or not finite)):
            raise ValueError(f"{name} must be >= {lo:g}{' and finite' if finite else ''}, got {value!r}")


def _check_step_aside(config: Any) -> None:
    if not config.step_aside > 0.0:  # inf allowed: never step aside
        raise ValueError(f"step_aside must be positive (inf: never), got {config.step_aside!r}")


@dataclass(frozen=True)
class LMSettings:
    """Settings of ``tracking.lm_tracker.LMTracker`` (``lm``, ``lm-free`` and the ``lm-`` variants; its
    module docstring has the objectives these enter)."""

    switching: SwitchingSettings = SwitchingSettings()
    """The model-switching criterion's settings (``tracking.switching``)."""
    sigma_px: float = 2.0
    """Pixel scale s of the keypoint residuals."""
    confidence_power: float = 3.0
    """A keypoint's weight is its confidence to this power (unreliable detections count little)."""
    sigma_translation: float = 0.03
    """Step prior of the global translation between frames (metres)."""
    sigma_rotation: float = 0.2
    """Step prior of the global rotation vector between frames (radians)."""
    sigma_angle: float = 0.3
    """Step prior of each finger angle between frames (radians)."""
    phase_rate: float = 0.03
    """An action's expected phase advance a frame."""
    sigma_phase: float = 0.03
    """Spread of the phase advance about ``phase_rate``."""
    candidate_reset_margin: float = 20.0
    """A candidate action starts afresh when its log-evidence falls this far below free's."""
    latent_forgetting: float = 0.9
    """lambda: the decay a frame of the latent's information from earlier frames."""
    deviation_decay: float = 0.95
    """rho: the decay a frame of an angle's last deviation from the action model."""
    sigma_deviation: float = 0.1
    """Scale of the action fit's prior on the angles' deviation from the model (radians)."""
    free_log_evidence_offset: float = 5.0
    """Added to free motion's log-evidence: calibrates it against the actions'."""
    prior_inflation: float = 100.0
    """The fused prior's variance grows at most to this times the action's sigma2."""
    max_nfev_free: int = 8
    """Evaluation budget of the free fit (MINPACK)."""
    max_nfev_action: int = 5
    """Evaluation budget of the action fits."""
    restart_px: float = 8.0
    """A finger that misses a keypoint by more than this (pixels) is refitted from mid range."""
    tolerance: float = 1e-6
    """The fits' convergence tolerance."""
    action_data: str = setting("linearised", choices=("linearised", "keypoints"))
    """The action fits' keypoint residuals: linearised at the free fit's optimum, or the hand model's."""
    prior: str = setting("filter", choices=PRIORS, needs="actions")
    """``PRIORS``: the learnt pose prior's filter on every frame, or the thesis's fusion."""
    global_motion: str = setting("random-walk", choices=MOTIONS, needs="filter")
    """The filter's model of the global pose (``tracking.pose_prior.MOTIONS``)."""
    regime: str = setting("mixture", choices=REGIMES, needs="filter")
    """The filter's angle regime (``tracking.prior_fusion.REGIMES``)."""
    filter_iterations: int = setting(1, needs="filter")
    """Iterations of the filter's update."""
    step_aside: float = setting(300.0, needs="filter")
    """tau: the filter's marginal widens by m2 / tau where the fit's posture has squared Mahalanobis distance
    m2 > tau under it (``tracking.prior_fusion``; inf: never). Chosen on training subjects (m2 exceeds 300 on
    under 5 % of synthetic and 1 % of DexYCB training frames) and STB frames 0-299 (docs/TRACKERS.md)."""
    supervise: str = setting("estimate", choices=SUPERVISE, needs="actions", quiet=True)
    """``SUPERVISE``: what ``tracking.supervisor``'s outlier gate and lost-track recovery judge: the estimate, or the
    free fit, from which the track continues (as lm-free's own; the free fit then stays lm-free's with the gate
    too). "fit" is what leave-one-subject-out DexYCB folds chose (5 % outliers 5.72 -> 5.43 mm, lm-free 5.50), but
    on the held-out subjects it raised the hidden-finger error (7.03 -> 7.88 mm, lm-free 10.08) while lowering
    the outliers' (4.95 -> 4.78, lm-free 4.60): not the default until that is understood (docs/TRACKERS.md)."""

    def __post_init__(self) -> None:
        _normalise(self)
        _check_step_aside(self)
        _check_positive(self, ("sigma_px", "sigma_translation", "sigma_rotation", "sigma_angle", "sigma_phase",
                               "sigma_deviation", "tolerance", "restart_px", "prior_inflation"))
        _check_at_least(self, ("confidence_power", "filter_iterations"), 0.0)
        _check_at_least(self, ("candidate_reset_margin",), 0.0, finite=False)  # inf: a candidate never resets
        _check_at_least(self, ("max_nfev_free", "max_nfev_action"), 1)
        _check_within(self, ("latent_forgetting", "deviation_decay"), 0.0, 1.0)
        if not 0.0 <= self.phase_rate < 1.0:
            raise ValueError(f"phase_rate must be in [0, 1), got {self.phase_rate}")
        if not np.isfinite(self.free_log_evidence_offset):
            raise ValueError("free_log_evidence_offset must be finite")


@dataclass(frozen=True)
class PFSettings:
    """Settings of ``tracking.particle_filter.ParticleFilter`` (``pf``, ``pf-free``, ``pf-thesis``; its
    module docstring has the steps these enter)."""

    n_particles: int = DEFAULT_PARTICLES
    """Particles of the cloud."""
    switching: SwitchingSettings = PF_SWITCHING
    """The model-switching criterion's settings (``tracking.switching``)."""
    sigma_px: float = DEFAULT_SIGMA_PX
    """Pixel scale of the robust keypoint likelihood."""
    ess_threshold: float = 0.5
    """Resample when the effective sample size falls below this fraction of the particles."""
    sigma_translation: float = 0.003
    """Random walk of the global translation a frame (metres)."""
    sigma_rotation: float = 0.03
    """Random walk of the global rotation vector a frame (radians)."""
    sigma_angle: float = 0.04
    """Random walk of each free finger angle a frame (radians)."""
    phase_rate: float = 1.0 / 27.0
    """Median phase rate of an action particle when it enters."""
    phase_rate_spread: float = 0.35
    """Log-spread of the entry phase rate."""
    rate_jitter: float = 0.05
    """Log-normal walk of an action particle's phase rate a frame."""
    sigma_latent: float = 0.1
    """The latent's AR(1) innovation (stationary law N(0, I))."""
    p_enter: float = 0.02
    """Probability a frame that a free particle enters a given action."""
    entry_phase: float = 0.5
    """An entrant's phase is looked for in [0, entry_phase]."""
    entry_spread: float = 0.1
    """An entrant's phase is drawn uniformly within this about the likeliest one."""
    shift_iterations: int = 1
    """Gauss-Newton steps of the mean shift."""
    shift_cost: bool = False
    """Charge each shifted particle the mean shift's expected importance correction."""
    shift_regularisation: float = 0.01
    """The mean shift's hold to the prediction, times the dynamics precision."""
    model_floor: float = 0.05
    """Resampling keeps at least this fraction of the particles for every model that has any."""
    init_spread: float = 1.0
    """The first cloud's spread about the first frame's fit, in dynamics standard deviations."""
    evidence: str = setting("laplace", choices=("laplace", "particles"))
    """The switching evidence: the Laplace approximation at the model's optimum, or the particles' mean."""
    estimate: str = setting("optimum", choices=("optimum", "mean"))
    """The estimate: the decided model's mean-shift optimum, or its particles' weighted mean."""
    refine_estimate: int = 1
    """Gauss-Newton refinements of the estimate."""
    prior: str = setting("filter", choices=PRIORS, needs="actions")
    """``PRIORS``: the learnt pose prior's filter on every frame, or the thesis's method."""
    global_motion: str = setting("random-walk", choices=MOTIONS, needs="filter")
    """The filter's model of the global pose (``tracking.pose_prior.MOTIONS``)."""
    regime: str = setting("mixture", choices=REGIMES, needs="filter")
    """The filter's angle regime (``tracking.prior_fusion.REGIMES``)."""
    filter_iterations: int = setting(1, needs="filter")
    """Iterations of the filter's update."""
    filter_refine: int = setting(3, needs="filter")
    """Gauss-Newton steps of the keypoint fit that is the filter's data point."""
    restart_px: float = setting(8.0, needs="filter")
    """A finger of that fit that misses a keypoint by more than this (pixels) is refitted from mid range."""
    step_aside: float = setting(300.0, needs="filter")
    """As ``LMSettings.step_aside`` (the same tau, measured for pf on the same subjects and frames)."""

    def __post_init__(self) -> None:
        _normalise(self)
        _check_step_aside(self)
        if self.n_particles < 2:
            raise ValueError(f"n_particles must be an integer >= 2, got {self.n_particles!r}")
        _check_positive(self, ("sigma_px", "sigma_translation", "sigma_rotation", "sigma_angle", "phase_rate",
                               "init_spread"))
        _check_at_least(self, ("shift_regularisation", "phase_rate_spread", "rate_jitter", "refine_estimate",
                               "shift_iterations", "filter_iterations", "filter_refine"), 0.0)
        _check_within(self, ("ess_threshold", "entry_spread"), 0.0, 1.0)
        if not 0.0 < self.sigma_latent < 1.0:
            raise ValueError(f"sigma_latent must be in (0, 1), got {self.sigma_latent!r}")
        if not 0.0 <= self.entry_phase < 1.0:
            raise ValueError(f"entry_phase must be in [0, 1), got {self.entry_phase!r}")


def configured(settings_type: type[_S], settings: _S | None, overrides: Mapping[str, Any]) -> _S:
    """``settings`` (default: ``settings_type()``) with ``overrides``; an override of None keeps the
    setting as it is (callers pass ``switching=None`` for the default). ``TypeError`` for an unknown name."""
    given = {key: value for key, value in overrides.items() if value is not None}
    base = settings_type() if settings is None else settings
    if not isinstance(base, settings_type):
        raise TypeError(f"settings must be {settings_type.__name__}, got {type(base).__name__}")
    if not given:
        return base
    unknown = sorted(set(given) - {f.name for f in fields(base)})
    if unknown:
        raise TypeError(f"unknown {settings_type.__name__} setting(s): {', '.join(unknown)}")
    return replace(base, **given)


def in_effect(config: Any, *, actions: bool) -> list[Field[Any]]:
    """The fields of ``config`` that change a tracker's output: all but those whose ``needs`` is unmet
    (``actions``: whether the tracker has action models)."""
    met = {None: True, "actions": actions, "filter": actions and getattr(config, "prior", None) == "filter"}
    return [f for f in fields(config) if met[f.metadata.get("needs")]]


def tracker_settings(name: str, models: Sequence[str], config: Any) -> dict[str, object]:
    """A tracker's ``settings()``: its name, its action models and every setting in effect, as JSON values."""
    values = asdict(config)
    out: dict[str, object] = {"name": name, "models": list(models)}
    out.update({f.name: values[f.name] for f in in_effect(config, actions=bool(models))
                if not (f.metadata.get("quiet") and values[f.name] == f.default)})
    return out


class SettingsAttributes:
    """A tracker whose settings are a frozen ``config``, read as attributes: ``self.sigma_px`` is
    ``self.config.sigma_px``, so the numerics name each setting as they always have. Assigning one
    is refused: a setting changed behind ``config`` would run without reaching ``settings()`` and the
    run id."""

    config: Any

    def __getattr__(self, name: str) -> Any:
        # Reached only for names the instance lacks; __dict__ directly, as it may not hold config yet.
        config = self.__dict__.get("config")
        if config is not None and name in config.__dataclass_fields__:
            return getattr(config, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name: str, value: Any) -> None:
        config = self.__dict__.get("config")
        if config is not None and name in config.__dataclass_fields__:
            raise AttributeError(f"{name} is a setting: build the tracker with settings={type(config).__name__}"
                                 f"(..., {name}=...) instead")
        object.__setattr__(self, name, value)
