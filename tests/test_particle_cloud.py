"""ParticleCloud.heaviest: what a run file keeps of a particle cloud by default."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.tracking.tracker import ParticleCloud


def _cloud(n: int = 200, seed: int = 0) -> ParticleCloud:
    rng = np.random.default_rng(seed)
    ids = rng.choice(4, size=n, p=[0.7, 0.2, 0.08, 0.02])
    w = np.exp(rng.normal(scale=3.0, size=n))
    w[ids == 3] *= 1e-9  # a model with particles but no weight to speak of
    w /= w.sum()
    phases = np.where(ids > 0, rng.uniform(size=n), np.nan)
    latents = np.where(ids[:, None] > 0, rng.normal(size=(n, 2)), np.nan)
    return ParticleCloud(poses=rng.normal(size=(n, 27)), weights=w, model_ids=ids, phases=phases, latents=latents,
                         ess=12.5, resampled=True)


def test_heaviest_keeps_the_heaviest_and_a_floor_of_every_model() -> None:
    full = _cloud()
    part = full.heaviest(40, 5, 5)
    assert len(part.weights) == 40 and part.size == 200 and part.n_particles == 200
    assert np.all(np.diff(part.indices) > 0)
    # Each row is the whole cloud's row it names.
    for name in ("poses", "weights", "model_ids", "phases", "latents"):
        np.testing.assert_array_equal(getattr(part, name), getattr(full, name)[part.indices], err_msg=name)
    counts = np.bincount(full.model_ids, minlength=5)
    kept = np.bincount(part.model_ids, minlength=5)
    assert np.all(kept[counts > 0] >= np.minimum(5, counts[counts > 0])) and kept[4] == 0
    # Every particle left out is no heavier than the lightest one kept beyond the floors.
    floors = set()
    for m in np.flatnonzero(counts):
        rows = np.flatnonzero(full.model_ids == m)
        floors |= set(rows[np.lexsort((rows, -full.weights[rows]))][:5].tolist())
    beyond = [i for i in part.indices if i not in floors]
    left_out = np.setdiff1d(np.arange(200), part.indices)
    assert full.weights[left_out].max() <= full.weights[beyond].min()
    # The whole cloud's per-model mass and counts come along; ESS and resampling flag unchanged.
    np.testing.assert_allclose(part.model_mass, np.bincount(full.model_ids, weights=full.weights, minlength=5))
    np.testing.assert_array_equal(part.model_count, counts)
    assert part.ess == full.ess and part.resampled
    assert part.weights.sum() < 1.0


def test_heaviest_of_a_small_cloud_is_the_whole_cloud() -> None:
    full = _cloud(30)
    same = full.heaviest(64, 8, 4)
    assert same.indices is None and same.n_particles is None and same.size == 30
    np.testing.assert_array_equal(same.poses, full.poses)
    assert same.model_count.sum() == 30
    with pytest.raises(ValueError):
        _cloud().heaviest(10, 2, 4).heaviest(5, 1, 4)


def test_floors_shrink_when_models_outnumber_the_kept_particles() -> None:
    part = _cloud().heaviest(6, 5, 4)
    assert len(part.weights) == 6 and set(part.model_ids.tolist()) == {0, 1, 2, 3}
