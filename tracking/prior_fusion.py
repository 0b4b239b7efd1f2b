"""The learnt pose prior as the trackers use it: one ``PoseFilter`` step per frame, whatever the decision.

Both trackers (``lm`` and ``pf``) end a frame with a keypoint fit x* of their own (lm: its
free fit; pf: the decided model's mean-shift optimum) and hand it here with the fit's data
term in Gauss-Newton form (``H = J^T J``, ``g = J^T r*`` over the visible keypoints, in the
local increment of ``hand_model.apply_increment``). ``PriorFusion.step`` then

1. updates the variance factor s^2 of the data term (``pose_prior.VarianceFactor``);
2. picks the angles' regime (``regime``): ``"pooled"``, the prior learnt from every
   training frame; ``"decided"``, the decided action's marginal at its phase while an
   action is decided; ``"mixture"`` (default), the moment-matched mixture of the pooled
   prior (weight: the free model's posterior) and every action's marginal at its phase
   (weight: its posterior), so the switching posterior refines the prior instead of gating
   it. An action's marginal at phase mu is its PPCA's N(m(mu), B(mu) B(mu)^T + sigma2 I)
   (thesis eq. 3.12 with the latent prior N(0, I): the per-phase rows of C = W W^T + sigma2 I);
3. runs one filter step (``pose_prior.PoseFilter``: predict, update with the fit's
   quadratic, then up to ``iterations`` re-linearisations at the posterior through
   ``linearize``, each only where the posterior lies more than one data standard deviation
   from the linearisation point, d^T H d / s^2 > 1), whose posterior pose is the tracker's
   estimate. (Skipping it while d^T H d / s^2 < p_eff, the chi-square of a data optimum's own
   noise, halved the filter's cost and cost 8 % accuracy without occlusion on synthetic
   subject s01: measured, not kept.)

4. steps aside where the prior does not explain the posture (``step_aside``, tau): the fit's angles
   theta* have squared Mahalanobis distance m2 = (theta* - m)^T C^-1 (theta* - m) under the regime's
   marginal N(m, C) (the mixture's: neither the pooled prior nor any action at its phase explains them
   when it is large). Beyond tau the marginal widens to kappa C, kappa = m2 / tau (``PoseFilter.step``'s
   ``inflation``): the scale of a Gaussian scale mixture (a Student-t marginal) set from the posture, so
   the prior stops pulling a posture it never saw towards the grasps it learnt, while its smoothness
   (the learnt change covariance) stays. Measured on lm's fits (20 angles), m2 has its median at 21 on
   DexYCB training subject 07 (priors of subjects 01-07), 103 on synthetic training subject s00 (the
   bundled priors) and 391 on STB counting (frames 0-299, DexYCB 01-07 priors): free motion is where
   it falls far outside.

The filter never feeds back into the trackers' own fits: lm's free fit stays lm-free's,
and the switching evidence is the trackers' own, so the prior changes the estimate only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numpy as np

from handreplay.tracking import kernels
from handreplay.tracking.hand_model import N_FINGER_ANGLES, kernel_array
from handreplay.tracking.motion_model import MotionModel
from handreplay.tracking.pose_prior import FilterStep, PoseFilter, PosePrior, Regime, VarianceFactor
from handreplay.tracking.tracker import MODEL_FREE

REGIMES = ("pooled", "decided", "mixture")
MIN_WEIGHT = 1e-4
"""Mixture components below this share of the posterior are left out: they would move its mean and
covariance by less than this fraction of a component's, and the pooled prior alone has its transition
precomputed (most free frames)."""


def action_regime(model: MotionModel, phase: float) -> Regime:
    """N(m(mu), B(mu) B(mu)^T + sigma2 I) of one action at phase ``phase`` (clipped to [0, 1])."""
    mean, B = model.basis(np.array([min(max(float(phase), 0.0), 1.0)]))
    return Regime(mean[0], B[0] @ B[0].T + model.sigma2 * np.eye(N_FINGER_ANGLES))


class _ActionTables:
    """Every action's mean and eigenposes stacked, (K, F, 20) and (K, F, 20, q_max), for one compiled
    evaluation of all their marginals per frame (``kernels.pose_filter.mixture_regime``: the same
    interpolation as ``MotionModel.basis``)."""

    def __init__(self, models: Mapping[str, MotionModel]) -> None:
        ms = list(models.values())
        F = max(m.n_frames for m in ms)
        q = max(m.n_components for m in ms)
        self.mean = np.zeros((len(ms), F, N_FINGER_ANGLES))
        self.E = np.zeros((len(ms), F, N_FINGER_ANGLES, q))
        for k, m in enumerate(ms):
            self.mean[k, : m.n_frames] = m.mean
            self.E[k, : m.n_frames, :, : m.n_components] = np.moveaxis(m.eigenposes, 0, -1)
        self.n_frames = np.array([m.n_frames for m in ms], dtype=np.int64)
        self.sigma2 = np.array([m.sigma2 for m in ms], dtype=float)


class PriorFusion:
    """Per-frame prior step of a tracker (module docstring).

    ``prior_precision`` (26,): the fit's own prior precision on its increment (its
    ``VarianceFactor`` counts the parameters the data determine next to it).
    """

    def __init__(self, prior: PosePrior, models: Mapping[str, MotionModel], *, motion: str = "random-walk",
                 regime: str = "mixture", iterations: int = 1, prior_precision: np.ndarray,
                 step_aside: float = math.inf) -> None:
        if regime not in REGIMES:
            raise ValueError(f"regime must be one of {', '.join(REGIMES)}, got {regime!r}")
        if int(iterations) < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations!r}")
        self.prior = prior
        self.models = dict(models)
        self.regime = regime
        self.iterations = int(iterations)
        if not float(step_aside) > 0.0:
            raise ValueError(f"step_aside must be positive (inf: never), got {step_aside!r}")
        self.step_aside = float(step_aside)
        self.filter = PoseFilter(prior, motion)
        self._tables = _ActionTables(self.models) if self.models else None
        self._names = list(self.models)
        pooled = prior.angles.regime()
        self._pooled = tuple(kernel_array(a) for a in (pooled.mean, pooled.cov))
        self._precision = np.asarray(prior_precision, dtype=float)
        self.reset()

    def reset(self) -> None:
        self.variance = VarianceFactor(self._precision)
        self._started = False

    @property
    def started(self) -> bool:
        return self._started

    def relocate(self, pose: np.ndarray) -> None:
        """The tracker continues from ``pose`` (``relocate`` of the trackers): so does the filter."""
        if self._started:
            self.filter.relocate(pose)

    def regime_of(self, decided: str, posterior: Mapping[str, float] | None,
                  phases: Mapping[str, float]) -> Regime | None:
        """The angles' regime this frame (None: the pooled prior)."""
        if self.regime == "pooled" or not self.models:
            return None
        if self.regime == "decided":
            if decided == MODEL_FREE or decided not in phases or not np.isfinite(phases[decided]):
                return None
            return action_regime(self.models[decided], phases[decided])
        if posterior is None:
            return None
        # In Python floats: a handful of numbers, where numpy's per-call overhead would cost more.
        phase = [float(phases.get(name, math.nan)) for name in self._names]
        w = [float(posterior.get(MODEL_FREE, 0.0))] + [float(posterior.get(n, 0.0)) for n in self._names]
        floor = MIN_WEIGHT * sum(w)
        for k, p in enumerate(phase, start=1):
            if not (math.isfinite(p) and w[k] >= floor):
                w[k] = 0.0
        if sum(w) <= 0.0:
            return None
        if not any(w[1:]):
            return None  # the pooled prior itself (its transition is computed once)
        # (non-finite phases carry weight 0: their components are never evaluated)
        return self._mixture(np.array([p if math.isfinite(p) else 0.0 for p in phase]), np.array(w))

    def _mixture(self, phase: np.ndarray, w: np.ndarray) -> Regime:
        """The mixture of the pooled prior (weight w[0]) and the actions' marginals at ``phase`` (weights w[1:]),
        compiled (``kernels.pose_filter.mixture_regime``); ``tests/reference/prior_fusion.mixture`` is the reference."""
        assert self._tables is not None
        t = self._tables
        mean, cov = np.empty(N_FINGER_ANGLES), np.empty((N_FINGER_ANGLES, N_FINGER_ANGLES))
        kernels.pose_filter.mixture_regime(t.mean, t.E, t.n_frames, t.sigma2, kernel_array(phase),
                                           kernel_array(w), *self._pooled, mean, cov)
        return Regime(mean, cov)

    def step(self, fit_pose: np.ndarray, H: np.ndarray, g: np.ndarray, rr: float, n_residuals: int, *,
             decided: str = MODEL_FREE, posterior: Mapping[str, float] | None = None,
             phases: Mapping[str, float] | None = None,
             linearize: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None) -> FilterStep:
        """One frame: the fit's pose (27,), data Hessian (26, 26), gradient (26,), |r*|^2 and residual count."""
        s2 = self.variance.update(H, rr, n_residuals)
        regime = self.regime_of(decided, posterior, phases or {})
        if not self._started:
            self._started = True
            return self.filter.start(fit_pose, H, g, s2, regime)
        iterations = self.iterations if linearize is not None else 0
        return self.filter.step(fit_pose, H, g, s2, regime, linearize=linearize, iterations=iterations,
                                inflation=self.inflation(fit_pose, regime))

    def inflation(self, fit_pose: np.ndarray, regime: Regime | None) -> float:
        """kappa >= 1 (module docstring, 4.): the fit's squared Mahalanobis distance under the regime's
        marginal over ``step_aside``, where it exceeds it."""
        if not math.isfinite(self.step_aside):
            return 1.0
        r = regime or self.prior.angles.regime()
        d = np.asarray(fit_pose, dtype=float)[7:] - r.mean
        return max(1.0, float(d @ np.linalg.solve(r.cov, d)) / self.step_aside)


__all__ = ["REGIMES", "PriorFusion", "action_regime"]
