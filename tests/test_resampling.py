"""Systematic resampling against filterpy's implementation, and its invariants; the ESS."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.monte_carlo import resampling as fp_resampling

from handreplay.tracking.resampling import (
    effective_sample_size,
    stratified_systematic_resample,
    systematic_resample,
)


def _weights(rng: np.random.Generator, n: int) -> np.ndarray:
    # Mix flat, peaked and sparse vectors: exp of a wide normal gives a few dominant particles.
    w = np.exp(rng.normal(0.0, rng.uniform(0.1, 5.0), n))
    w[rng.random(n) < rng.uniform(0.0, 0.5)] = 0.0
    if not w.any():
        w[0] = 1.0
    return w / w.sum()


def test_matches_filterpy_given_the_same_uniform_draw(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    for _ in range(300):
        n = int(rng.integers(1, 400))
        w = _weights(rng, n)
        u = float(rng.random())
        # filterpy draws its offset from numpy's global state through `random` imported into its module.
        monkeypatch.setattr(fp_resampling, "random", lambda u=u: u)
        expected = fp_resampling.systematic_resample(w)
        np.testing.assert_array_equal(systematic_resample(w, u), expected)


def test_counts_are_floor_or_ceil_of_n_w_and_zero_weights_never_drawn() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 300))
        w = _weights(rng, n)
        m = int(rng.integers(1, 2 * n + 1))
        idx = systematic_resample(w, float(rng.random()), m)
        assert idx.shape == (m,) and np.all(np.diff(idx) >= 0)
        counts = np.bincount(idx, minlength=n)
        assert np.all(counts >= np.floor(m * w - 1e-9)) and np.all(counts <= np.ceil(m * w + 1e-9))
        assert not np.any(counts[w == 0])


def test_stratified_equals_systematic_within_each_stratum() -> None:
    rng = np.random.default_rng(11)
    for _ in range(300):
        n = int(rng.integers(1, 300))
        n_strata = int(rng.integers(1, 7))
        strata = rng.integers(0, n_strata, n)
        w = np.zeros(n)
        counts = np.zeros(n_strata, dtype=np.int64)
        for s in range(n_strata):
            members = strata == s
            if members.any():
                w[members] = _weights(rng, int(members.sum()))
                counts[s] = rng.integers(1, 2 * n + 1)
        u = float(rng.random())
        expected = [np.flatnonzero(strata == s)[systematic_resample(w[strata == s], u, c)]
                    for s, c in enumerate(counts) if c]
        np.testing.assert_array_equal(stratified_systematic_resample(w, strata, counts, u), np.concatenate(expected))


def test_stratified_rejects_draws_from_an_empty_stratum() -> None:
    with pytest.raises(ValueError):
        stratified_systematic_resample(np.array([1.0]), np.array([0]), np.array([1, 2]), 0.5)


def test_extreme_offsets_and_rounding() -> None:
    w = np.full(3, 1.0 / 3.0)
    assert systematic_resample(w, 0.0).tolist() == [0, 1, 2]
    # The cumulative sum of these falls a hair short of 1; the last draw must stay in range.
    w = np.array([0.1] * 10)
    assert systematic_resample(w, np.nextafter(1.0, 0.0)).max() == 9


def test_effective_sample_size() -> None:
    assert effective_sample_size(np.full(50, 0.02)) == pytest.approx(50.0)
    assert effective_sample_size(np.eye(1, 10)[0]) == pytest.approx(1.0)
    w = np.array([0.5, 0.25, 0.25])
    assert effective_sample_size(w) == pytest.approx(1.0 / (0.25 + 0.0625 + 0.0625))


@pytest.mark.parametrize(
    "weights, u",
    [
        (np.array([0.5, 0.6]), 0.5),  # does not sum to one
        (np.array([1.5, -0.5]), 0.5),  # negative
        (np.array([np.nan, 1.0]), 0.5),
        (np.zeros(0), 0.5),
        (np.array([1.0]), 1.0),  # u outside [0, 1)
        (np.array([1.0]), -0.1),
    ],
)
def test_bad_input_raises(weights: np.ndarray, u: float) -> None:
    with pytest.raises(ValueError):
        systematic_resample(weights, u)


def test_bad_n_raises() -> None:
    with pytest.raises(ValueError):
        systematic_resample(np.array([1.0]), 0.5, 0)
