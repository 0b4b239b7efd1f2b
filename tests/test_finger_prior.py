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
