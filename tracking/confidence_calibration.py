"""A detector's confidence calibrated against the error it predicts: confidence -> probability of an inlier.

A detector's score is a heatmap peak, not a probability: a tracker that weights keypoints by it
trusts whatever the detector is sure of, outliers included (docs/DETECTORS.md). Given pairs
(c_i, d_i) on labelled frames, c_i a visible keypoint's confidence and d_i its pixel distance from
the ground-truth joint projected through the camera, ``ConfidenceCalibration`` learns

    p(c) = P(d < d* | c),                                                      (calibration)

the probability that a keypoint reported with confidence c is an inlier, as a non-decreasing
function of c (a higher score never means a worse keypoint), and ``transform`` gives p(c) in place
of c: the weight the robust likelihood and the outlier gate then see.

**The inlier threshold d*** comes from the data's own core, not from a fixed number of pixels: the
errors of the inliers are taken as 2D isotropic Gaussian of scale sigma, whose distance follows a
Rayleigh law with median sigma sqrt(2 ln 2). With the (weighted) median of the errors, robust to
any outlier share below one half,

    sigma = median_i(d_i) / sqrt(2 ln 2),      d* = sigma sqrt(-2 ln(1 - q)),

d* the distance within which an inlier falls with probability q (``coverage``, default 0.99:
d* = 2.58 median(d)). ``threshold_px`` fixes d* instead.

**The fit** is weighted isotonic regression: over the pairs sorted by confidence, the
non-decreasing f minimising

    sum_i w_i (y_i - f(c_i))^2,      y_i = 1[d_i < d*],

solved exactly by pool-adjacent-violators (``pool_adjacent_violators``: adjacent blocks whose
means decrease are merged into their weighted mean until none do; Ayer et al. 1955, Barlow et al.
1972). Pairs of equal confidence are pooled first, so that f is a function of c. Every group of
pairs (a training subject) weighs the same: w_i = 1 / (pairs of i's group), so a subject with many
frames does not speak for the others; the median above uses the same weights.

**transform** interpolates linearly between the fit's knots (the ends of its constant blocks),
constant beyond the first and last, clipped to [``min_confidence``, 1]: a visible keypoint keeps a
positive confidence (0 means not detected), and a confidence of 0 stays 0.

What it cannot do: learn from unlabelled frames, or tell the outliers of one keypoint from another's
(one curve for all 21 keypoints); where confidence carries no information about the error the curve
is flat at the inlier share, and every keypoint weighs the same.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_COVERAGE = 0.99
"""q: the probability that an inlier's error lies within the threshold d*."""
MIN_CONFIDENCE = 1e-3
"""Floor of a calibrated confidence: a visible keypoint stays visible, however unlikely an inlier."""
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))
"""The median of a 2D isotropic Gaussian's distance from its centre, in units of its scale."""


def pool_adjacent_violators(y: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """The non-decreasing f (n,) minimising ``sum_i w_i (y_i - f_i)^2``, in the order given (module docstring).

    One pass with a stack of blocks (mean, weight, length): each new value starts a block, merged with the
    block before it while that one's mean is larger; O(n).
    """
    y = np.asarray(y, dtype=float)
    w = np.ones_like(y) if w is None else np.asarray(w, dtype=float)
    if y.ndim != 1 or w.shape != y.shape:
        raise ValueError(f"pool_adjacent_violators needs y and w of one shape (n,), got {y.shape} and {w.shape}")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(w)) and np.all(w > 0)):
        raise ValueError("pool_adjacent_violators needs finite values and positive finite weights")
    means: list[float] = []
    weights: list[float] = []
    lengths: list[int] = []
    for value, weight in zip(y.tolist(), w.tolist()):
        mean, total, length = value, weight, 1
        while means and means[-1] > mean:
            before, before_w = means.pop(), weights.pop()
            mean = (before * before_w + mean * total) / (before_w + total)
            total += before_w
            length += lengths.pop()
        means.append(mean)
        weights.append(total)
        lengths.append(length)
    return np.repeat(np.array(means), np.array(lengths, dtype=np.int64))


def weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    """The smallest x_k with at least half the total weight at or below it."""
    order = np.argsort(x, kind="stable")
    cum = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cum, 0.5 * cum[-1])])


class ConfidenceCalibration:
    """Confidence -> probability that the keypoint is an inlier, learnt from labelled keypoints (module docstring).

    Parameters
    ----------
    coverage : float
        q in (0, 1): the inlier threshold d* is the distance an inlier's error stays within with probability q.
    threshold_px : float, optional
        d* itself (pixels), instead of deriving it from the errors.
    min_confidence : float
        Floor of ``transform``'s output for a visible keypoint, in (0, 1].

    Attributes (after ``fit``)
    --------------------------
    knots_confidence_, knots_probability_ : (k,) arrays
        The fit's knots: confidences (increasing) and their inlier probabilities (non-decreasing).
    threshold_px_ : float
        d*; ``scale_px_`` the inlier scale sigma it came from (None where ``threshold_px`` was given).
    inlier_share_ : float
        The weighted share of pairs within d*.
    n_pairs_, n_groups_ : int
        Pairs and groups (subjects) fitted.
    """

    def __init__(self, coverage: float = DEFAULT_COVERAGE, threshold_px: float | None = None,
                 min_confidence: float = MIN_CONFIDENCE) -> None:
        if not 0.0 < coverage < 1.0:
            raise ValueError(f"coverage must be in (0, 1), got {coverage!r}")
        if threshold_px is not None and not (0.0 < threshold_px < math.inf):
            raise ValueError(f"threshold_px must be positive and finite, got {threshold_px!r}")
        if not 0.0 < min_confidence <= 1.0:
            raise ValueError(f"min_confidence must be in (0, 1], got {min_confidence!r}")
        self.coverage = float(coverage)
        self.threshold_px = None if threshold_px is None else float(threshold_px)
        self.min_confidence = float(min_confidence)

    def fit(self, conf: np.ndarray, error_px: np.ndarray, groups: np.ndarray | None = None) -> ConfidenceCalibration:
        """Learn the calibration from pairs (confidence (n,) in (0, 1], error (n,) px), each group weighing the same.

        ``groups`` (n,) labels each pair's subject (default: one group). Returns ``self``.
        """
        c = np.asarray(conf, dtype=float).ravel()
        d = np.asarray(error_px, dtype=float).ravel()
        if c.shape != d.shape or c.size == 0:
            raise ValueError(f"fit needs as many confidences as errors, at least one, got {c.size} and {d.size}")
        if not (np.all(np.isfinite(c)) and np.all((c > 0) & (c <= 1))):
            raise ValueError("fit needs the confidences of visible keypoints, in (0, 1]")
        if not (np.all(np.isfinite(d)) and np.all(d >= 0)):
            raise ValueError("fit needs finite, non-negative errors (pixels)")
        labels = np.zeros(c.size, dtype=np.int64) if groups is None else np.asarray(groups).ravel()
        if labels.shape != c.shape:
            raise ValueError(f"fit needs one group label per pair, got {labels.size} for {c.size} pairs")
        _, group_of, counts = np.unique(labels, return_inverse=True, return_counts=True)
        w = 1.0 / counts[group_of]  # every group's pairs sum to 1
        if self.threshold_px is None:
            self.scale_px_: float | None = weighted_median(d, w) / _RAYLEIGH_MEDIAN
            self.threshold_px_ = self.scale_px_ * math.sqrt(-2.0 * math.log(1.0 - self.coverage))
            if not self.threshold_px_ > 0:
                raise ValueError("fit needs errors whose median is positive (half the keypoints exact: no scale)")
        else:
            self.scale_px_, self.threshold_px_ = None, self.threshold_px
        y = (d < self.threshold_px_).astype(float)
        # Equal confidences first pooled into one point: the curve is a function of the confidence.
        x, at = np.unique(c, return_inverse=True)
        weight = np.bincount(at, weights=w)
        mean = np.bincount(at, weights=w * y) / weight
        fitted = pool_adjacent_violators(mean, weight)
        # Knots: both ends of every constant block (interpolating between them gives the same curve).
        change = np.flatnonzero(np.diff(fitted) != 0)
        keep = np.unique(np.concatenate([[0, len(x) - 1], change, change + 1]))
        self.knots_confidence_ = x[keep]
        self.knots_probability_ = fitted[keep]
        self.inlier_share_ = float(np.sum(w * y) / np.sum(w))
        self.n_pairs_ = int(c.size)
        self.n_groups_ = int(len(counts))
        return self

    @property
    def fitted(self) -> bool:
        return hasattr(self, "knots_confidence_")

    def transform(self, conf: np.ndarray) -> np.ndarray:
        """Calibrated confidences (same shape): p(c) interpolated between the knots, in [min_confidence, 1] where
        c > 0; 0 where c = 0 (not detected)."""
        if not self.fitted:
            raise ValueError("this ConfidenceCalibration is not fitted")
        c = np.asarray(conf, dtype=float)
        p = np.interp(c, self.knots_confidence_, self.knots_probability_)
        return np.where(c > 0, np.clip(p, self.min_confidence, 1.0), 0.0)

    def settings(self) -> dict[str, object]:
        return {"coverage": self.coverage, "threshold_px": self.threshold_px, "min_confidence": self.min_confidence}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The learnt curve as arrays (``from_arrays`` reads them back)."""
        return {"knots_confidence": self.knots_confidence_.copy(), "knots_probability": self.knots_probability_.copy()}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], *, threshold_px: float, inlier_share: float,
                    scale_px: float | None = None, n_pairs: int = 0, n_groups: int = 0,
                    coverage: float = DEFAULT_COVERAGE, fixed_threshold_px: float | None = None,
                    min_confidence: float = MIN_CONFIDENCE) -> ConfidenceCalibration:
        """A fitted calibration from ``to_arrays``' arrays and the fit's figures; ``ValueError`` for knots that
        are not a calibration (confidences increasing in [0, 1], probabilities non-decreasing in [0, 1]).
        ``coverage``, ``fixed_threshold_px`` (the constructor's ``threshold_px``) and ``min_confidence``: its settings."""
        out = cls(coverage, fixed_threshold_px, min_confidence)
        x = np.asarray(arrays["knots_confidence"], dtype=float)
        p = np.asarray(arrays["knots_probability"], dtype=float)
        if x.ndim != 1 or p.shape != x.shape or x.size == 0:
            raise ValueError(f"knots must be two arrays (k,) of one length k >= 1, got {x.shape} and {p.shape}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(p))):
            raise ValueError("knots must be finite")
        if not (np.all(np.diff(x) > 0) and x[0] >= 0 and x[-1] <= 1):
            raise ValueError("knots' confidences must increase within [0, 1]")
        if not (np.all(np.diff(p) >= 0) and p[0] >= 0 and p[-1] <= 1):
            raise ValueError("knots' probabilities must be non-decreasing within [0, 1]")
        out.knots_confidence_, out.knots_probability_ = x, p
        out.threshold_px_, out.scale_px_ = float(threshold_px), scale_px
        out.inlier_share_, out.n_pairs_, out.n_groups_ = float(inlier_share), int(n_pairs), int(n_groups)
        return out


__all__ = ["DEFAULT_COVERAGE", "MIN_CONFIDENCE", "ConfidenceCalibration", "pool_adjacent_violators",
           "weighted_median"]
