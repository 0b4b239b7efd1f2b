"""tracking.finger_prior: per-finger Mahalanobis distances against a hand computation; the threshold is a quantile."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.tracking.finger_prior import FingerPrior


def _angles(n: int = 4000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.normal(0.0, 1.0, (n, 20)) * np.tile([0.1, 0.3, 0.3, 0.2], 5) + np.tile([0.0, 0.5, 0.6, 0.3], 5)
    base[:, 6] += 0.8 * (base[:, 5] - 0.5)  # index PIP follows its MCP: a correlation the prior must keep
    return base


def test_distances_are_the_per_finger_mahalanobis_of_the_sample_gaussian() -> None:
    A = _angles()
    prior = FingerPrior(ridge=0.0).fit(A)
    x = A[0] + 0.1
    for f in range(5):
        block = A[:, 4 * f:4 * f + 4]
        d = x[4 * f:4 * f + 4] - block.mean(axis=0)
        assert prior.distances(x)[f] == pytest.approx(d @ np.linalg.inv(np.cov(block.T)) @ d, rel=1e-9)
    assert prior.distances(A).shape == (len(A), 5)


def test_the_threshold_flags_the_chosen_share_of_training_frames_and_a_hyperextended_finger() -> None:
    A = _angles()
    prior = FingerPrior(quantile=0.99).fit(A)
    assert np.allclose(prior.implausible(A).mean(axis=0), 0.01, atol=0.002)
    odd = prior.mean_.copy()
    odd[5:7] = [-0.4, 1.9]  # MCP extended and PIP flexed hard: against the learnt coupling
    assert prior.implausible(odd)[1] and not prior.implausible(prior.mean_).any()


def test_arrays_round_trip_and_bad_input_is_refused() -> None:
    prior = FingerPrior().fit(_angles())
    back = FingerPrior.from_arrays(prior.to_arrays())
    assert np.array_equal(back.distances(_angles(10, 1)), prior.distances(_angles(10, 1)))
    assert back.quantile == prior.quantile and back.n_frames_ == 4000
    with pytest.raises(ValueError, match="at least 10"):
        FingerPrior().fit(np.zeros((5, 20)))
    bad = prior.to_arrays()
    bad["finger_threshold"] = np.zeros(4)
    with pytest.raises(ValueError, match="wrong shapes"):
        FingerPrior.from_arrays(bad)


def test_the_penalty_is_the_mixture_with_a_broad_component_over_the_joint_limit_box() -> None:
    from handreplay.tracking.hand_model import POSE_LOWER, POSE_UPPER

    A = _angles()
    prior = FingerPrior(broad_weight=0.3).fit(A)
    x = np.stack([prior.mean_, prior.mean_ + 0.2, np.clip(prior.mean_ + 2.0, POSE_LOWER[7:], POSE_UPPER[7:])])
    # By hand: -log((1 - w) N(x) + w / V) per finger, relative to its value at the training mean.
    gauss = np.exp(-0.5 * prior.distances(x)) / (4 * np.pi**2 / np.sqrt(np.linalg.det(prior.precision_)))
    volume = np.prod((POSE_UPPER[7:] - POSE_LOWER[7:]).reshape(5, 4), axis=1)
    nll = -np.log(0.7 * gauss + 0.3 / volume)
    assert np.allclose(prior.penalty(x), nll - nll[0], rtol=1e-9, atol=1e-9)
    # Without the broad component it is half the squared Mahalanobis distance (the Gaussian's own).
    prior.broad_weight = 0.0
    assert np.allclose(prior.penalty(x), 0.5 * prior.distances(x))


def test_a_posture_no_training_frame_is_near_costs_a_bounded_penalty() -> None:
    """What the recovery weighs against the keypoints: a valid posture outside the training set (a fist, a flat
    hand) costs at most the broad component's floor, however far it lies from the training postures."""
    prior = FingerPrior().fit(_angles())
    fist, flat = np.tile(np.radians([0.0, 90.0, 100.0, 80.0]), 5), np.zeros(20)
    far = prior.penalty(np.stack([fist, flat]))
    ceiling = prior.penalty(prior.mean_ + 50.0)  # beyond every posture: the floor itself
    assert np.all(prior.distances(np.stack([fist, flat])) > 2 * far)  # the Gaussian alone would charge far more
    assert np.all(far <= ceiling + 1e-9) and np.all(ceiling < 8.0)
    assert np.all(np.diff(prior.penalty(prior.mean_ + np.linspace(0, 3, 30)[:, None]), axis=0) >= -1e-12)  # monotone


def test_the_broad_weight_is_checked() -> None:
    with pytest.raises(ValueError, match="broad_weight"):
        FingerPrior(broad_weight=1.0).fit(_angles())
    with pytest.raises(ValueError, match="broad_weight"):
        FingerPrior.from_arrays(FingerPrior().fit(_angles()).to_arrays(), broad_weight=-0.1)
