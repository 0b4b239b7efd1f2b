"""An outlier process per keypoint: gating a detector's keypoints against the tracker's prediction.

A detector's keypoint is either an inlier, near where the hand's motion takes the joint, or an
outlier (a confident keypoint on the wrong finger, the other hand, the background) that may lie
anywhere in the image. Per visible keypoint j, with the innovation r_j against the prediction,

    r_j = (z_j - u_j) - m,        m = median over the visible keypoints of (z_k - u_k),

(m the hand's common image motion, which a robust translation absorbs: whole-hand jitter and fast
hand motion move every keypoint alike; u_j the reference: the keypoint's own observation on the
last frame where that was judged an inlier, else the last estimate's keypoint. Against the estimate
alone a tracker whose prior pulls a finger off its keypoints would see those keypoints as outliers,
gate them, and so keep the prior's pull: with 10 % outliers lm lost up to 2.3x its accuracy that way),

    p(r_j) = w N(r_j; 0, s_j^2 tau^2 I) + (1 - w) / A,                        (mixture)

A the image area, w the inlier share and tau the innovation's scale. s_j widens it for a keypoint
judged against the estimate after k_j frames without a trusted observation (hidden, or judged an
outlier), s_j = min(sqrt(1 + g k_j), tau_max / tau), 1 for a trusted reference: the estimate of a
joint that nobody saw drifts from where the joint is, more the longer it was unseen, and a fixed
scale rejects the keypoint when it reappears, which keeps the estimate where it was (before the
widening, lm's error on the keypoints a spec hid rose 11-14 % on the synthetic training subjects
with the gate against without it). The posterior probability that keypoint j is an inlier (its
responsibility, the E-step of EM on the mixture) is

    gamma_j = w N(r_j; 0, s_j^2 tau^2 I) / (w N(r_j; 0, s_j^2 tau^2 I) + (1 - w) / A),

and the tracker sees each keypoint with its confidence times gamma_j, so that a confident outlier
counts as a keypoint the detector barely saw, and as hidden once gamma_j < ``MIN_RESPONSIBILITY``.
A keypoint is a 50/50 case at the gate radius

    r* = tau sqrt(2 log(w A / ((1 - w) 2 pi tau^2))),

about 4.6 tau for w = 0.95 in a 640 x 480 image. Both parameters are estimated online (the M-step,
as a running average over frames so that one frame cannot move them far):

    w     <- (1 - lambda) w     + lambda mean_j gamma_j                       (clipped to [w_min, w_max])
    tau^2 <- (1 - lambda) tau^2 + lambda sum_j gamma_j |r_j / s_j|^2 / (2 sum_j gamma_j)   (within [tau_min, tau_max]^2)

The gate judges a keypoint by its distance from where the last estimate puts it, not by its
confidence: a detector's confidence says little about its large errors (a swapped fingertip is
reported as confidently as a right one). Gating cannot tell a lost track (the prediction is wrong,
the keypoints right) from outliers; that is the lost-track recovery's job, which sees the raw
keypoints (``track_recovery``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from handreplay.tracking.tracker import Observation

MIN_GATED_KEYPOINTS = 3
"""Fewer visible keypoints cannot outvote one of them: with two, either may be the outlier. No gating."""


MIN_RESPONSIBILITY = 1e-3
"""A keypoint less likely an inlier than this is hidden from the tracker rather than down-weighted."""


@dataclass(frozen=True)
class GateSettings:
    """Settings of ``KeypointGate`` (module docstring): the mixture's starting values and how fast they adapt."""

    inlier_share: float = 0.95
    """w at the start of a track."""
    min_inlier_share: float = 0.6
    """w_min: however many keypoints look wrong, at least this share is taken for inliers."""
    max_inlier_share: float = 0.995
    """w_max: an outlier stays possible after a run of clean frames."""
    scale_px: float = 6.0
    """tau at the start of a track (pixels)."""
    min_scale_px: float = 4.0
    """tau_min: the innovation's scale never falls below this (pixels)."""
    max_scale_px: float = 25.0
    """tau_max: nor grows beyond this (pixels), so that a burst of wrong keypoints cannot open the gate."""
    forgetting: float = 0.1
    """lambda: the weight of the newest frame in the running estimates of w and tau."""
    unseen_growth: float = 1.0
    """g: a keypoint judged against the estimate after k frames without a trusted observation has the scale
    tau sqrt(1 + g k) (module docstring). Chosen on training subjects among 0, 1, 4 and 16 (docs/TRACKERS.md)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.min_inlier_share <= self.inlier_share <= self.max_inlier_share < 1.0:
            raise ValueError("gate inlier shares must satisfy 0 < min <= start <= max < 1")
        if not (0.0 < self.min_scale_px <= self.scale_px <= self.max_scale_px and np.isfinite(self.max_scale_px)):
            raise ValueError("gate scales must satisfy 0 < min_scale_px <= scale_px <= max_scale_px, finite")
        if not 0.0 < self.forgetting <= 1.0:
            raise ValueError("gate forgetting must be in (0, 1]")
        if not (0.0 <= self.unseen_growth and np.isfinite(self.unseen_growth)):
            raise ValueError("gate unseen_growth must be finite and >= 0")


def _median(d: np.ndarray) -> np.ndarray:
    """Coordinate-wise median (2,) of d (n, 2): np.median's generality costs ten times a sort of 21 rows."""
    s = np.sort(d, axis=0)
    n = s.shape[0]
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def responsibilities(r: np.ndarray, w: float, tau: float, area: float, widen: np.ndarray | None = None) -> np.ndarray:
    """gamma (n,) of innovations r (n, 2) under the mixture ``w N(0, (s_j tau)^2 I) + (1 - w) / area``,
    s_j = ``widen`` (n,) (default 1)."""
    e = (r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1]) / (tau * tau)
    # gamma = 1 / (1 + exp(log outlier - log inlier)), in logs: exp(-e/2) underflows beyond ~38 tau
    odds = math.log((1.0 - w) * 2.0 * math.pi * tau * tau / (w * area))
    if widen is not None:
        e = e / (widen * widen)
        odds = odds + 2.0 * np.log(widen)
    return 1.0 / (1.0 + np.exp(np.minimum(odds + 0.5 * e, 700.0)))


def gate_radius(w: float, tau: float, area: float) -> float:
    """r* (px): the innovation at which a keypoint is as likely an outlier as an inlier."""
    return float(tau * np.sqrt(max(0.0, 2.0 * np.log(w * area / ((1.0 - w) * 2.0 * np.pi * tau * tau)))))


class KeypointGate:
    """The per-keypoint outlier process of the module docstring, for one track.

    ``reset()`` at the start of a track; per frame ``gate(observation, predicted)`` returns the
    observation with each confidence times its keypoint's inlier probability and updates the
    inlier share ``w_`` and scale ``tau_``; ``gamma_`` holds the last frame's probabilities (1 where
    not gated).
    """

    def __init__(self, area: float, settings: GateSettings | None = None) -> None:
        if not (np.isfinite(area) and area > 0):
            raise ValueError(f"image area must be positive, got {area!r}")
        self.area = float(area)
        self.config = settings or GateSettings()
        self.reset()

    def settings(self) -> dict[str, object]:
        return {"kind": "gaussian-uniform", **{k: getattr(self.config, k) for k in self.config.__dataclass_fields__}}

    def reset(self) -> None:
        self.w_ = self.config.inlier_share
        self.tau_ = self.config.scale_px
        self.gamma_ = np.ones(21)
        self._last: np.ndarray | None = None
        self._trusted = np.zeros(21, dtype=bool)
        self._unseen = np.zeros(21)
        """k per keypoint: frames since its last trusted observation (0 at a track's start, which fits it)."""

    def gate(self, observation: Observation, predicted: np.ndarray) -> Observation:
        """``observation`` with confidences c_j gamma_j, gamma_j judged against the reference (module docstring):
        the last frame's inlier keypoints, else the ``predicted`` keypoints (21, 2) of the last estimate."""
        vis = observation.visible
        self.gamma_ = np.ones(len(vis))
        reference = np.array(predicted, dtype=float)
        if self._last is not None:
            reference[self._trusted] = self._last[self._trusted]
        self._last = observation.keypoints
        if np.count_nonzero(vis) < MIN_GATED_KEYPOINTS or not np.isfinite(reference[vis]).all():
            self._trust(vis)
            return observation
        d = observation.keypoints[vis] - reference[vis]
        r = d - _median(d)
        cfg, lam = self.config, self.config.forgetting
        widen = None
        if cfg.unseen_growth > 0.0 and self._unseen[vis].any():
            widen = np.minimum(np.sqrt(1.0 + cfg.unseen_growth * self._unseen[vis]),
                               max(1.0, cfg.max_scale_px / self.tau_))
        gamma = responsibilities(r, self.w_, self.tau_, self.area, widen)
        # min/max of Python floats: np.clip of one number costs as much as the rest of this update
        self.w_ = min(max(float((1.0 - lam) * self.w_ + lam * gamma.mean()), cfg.min_inlier_share), cfg.max_inlier_share)
        total = gamma.sum()
        if total > 0.0:
            # the scale of a trusted reference's innovation: each r_j in units of its own widening
            u = r if widen is None else r / widen[:, None]
            tau2 = (1.0 - lam) * self.tau_ ** 2 + lam * float(gamma @ (u * u).sum(axis=1)) / (2.0 * total)
            self.tau_ = min(max(math.sqrt(tau2), cfg.min_scale_px), cfg.max_scale_px)
        self.gamma_[vis] = gamma
        self._trust(vis & (self.gamma_ >= 0.5))
        conf = observation.confidence.copy()
        # a keypoint almost surely an outlier is not seen at all: counted as a residual with no weight it
        # would still enter the trackers' counts of data (the learnt prior's noise estimate divides by them)
        conf[vis] = np.where(gamma < MIN_RESPONSIBILITY, 0.0, conf[vis] * gamma)
        return observation.reweighted(conf)

    def _trust(self, trusted: np.ndarray) -> None:
        self._trusted = trusted
        self._unseen = np.where(trusted, 0.0, self._unseen + 1.0)


__all__ = ["MIN_GATED_KEYPOINTS", "MIN_RESPONSIBILITY", "GateSettings", "KeypointGate", "gate_radius", "responsibilities"]
