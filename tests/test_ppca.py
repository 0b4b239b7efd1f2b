"""PPCA by EM against the closed-form ML solution (Tipping & Bishop 1999)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from handreplay.tracking.ppca import (
    PPCA,
    components_for_variance,
    gaussian_loglik,
    mean_loglik,
    ppca_ml,
    sample_eigenvalues,
)


def _ppca_data(N: int, d: int, q: int, noise: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(d, q)) * np.linspace(2.0, 1.0, q)
    mean = rng.normal(size=d)
    X = rng.normal(size=(N, q)) @ W.T + noise * rng.normal(size=(N, d)) + mean
    return X, W, mean


def _cov(W: np.ndarray, sigma2: float) -> np.ndarray:
    return W @ W.T + sigma2 * np.eye(W.shape[0])


def _assert_reaches_ml(model: PPCA, X: np.ndarray, q: int, rtol: float) -> None:
    ml = ppca_ml(X, q)
    C_ml = _cov(ml.W, ml.sigma2)
    assert np.max(np.abs(model.covariance_ - C_ml)) <= rtol * np.max(np.abs(C_ml))
    assert model.sigma2_ == pytest.approx(ml.sigma2, rel=rtol)
    assert model.loglik_[-1] == pytest.approx(mean_loglik(X, ml.W, ml.sigma2), rel=1e-10)


def test_closed_form_is_a_stationary_point_of_em_and_maximises_likelihood() -> None:
    X, _, _ = _ppca_data(40, 240, 4, 0.5, seed=0)
    ml = ppca_ml(X, 4)
    L_ml = mean_loglik(X, ml.W, ml.sigma2)
    one_step = PPCA(4, init="pca", algorithm="em", max_iter=1, tol=0).fit(X)
    assert np.allclose(one_step.covariance_, _cov(ml.W, ml.sigma2), rtol=0, atol=1e-9 * np.abs(ml.W).max() ** 2)
    # any other (W, sigma2) of the same rank has a lower likelihood
    rng = np.random.default_rng(1)
    for _ in range(5):
        W = ml.W + 0.05 * rng.normal(size=ml.W.shape) * np.abs(ml.W).max()
        assert mean_loglik(X, W, ml.sigma2 * rng.uniform(0.5, 2.0)) < L_ml


@pytest.mark.parametrize("init", ["thesis", "random"])
def test_px_em_reaches_closed_form_ml_when_dim_exceeds_samples(init: str) -> None:
    # the design's configuration: 40 executions of 12 x 20 angles, q = 4, small noise,
    # where plain EM from the thesis start needs ~20,000 iterations
    X, _, _ = _ppca_data(40, 240, 4, 0.3, seed=2)
    model = PPCA(4, init=init, algorithm="px-em", max_iter=500, tol=1e-12, random_state=3).fit(X)
    assert model.converged_
    _assert_reaches_ml(model, X, 4, rtol=1e-9)


def test_thesis_em_from_thesis_init_reaches_closed_form_ml() -> None:
    # plain EM (eqs. 3.6-3.8) with W uniform in [0, 1] and sigma2 = 0.6, dim > N; noise
    # large enough that plain EM converges in ~1,500 iterations
    X, _, _ = _ppca_data(40, 240, 4, 3.0, seed=4)
    model = PPCA(4, init="thesis", algorithm="em", max_iter=20000, tol=1e-12, random_state=5).fit(X)
    assert model.converged_ and model.n_iter_ < 20000
    _assert_reaches_ml(model, X, 4, rtol=1e-8)


@pytest.mark.parametrize("algorithm", ["em", "px-em"])
def test_log_likelihood_never_decreases(algorithm: str) -> None:
    X, _, _ = _ppca_data(30, 240, 3, 0.3, seed=6)
    model = PPCA(3, init="thesis", algorithm=algorithm, max_iter=300, tol=0, random_state=7).fit(X)
    L = model.loglik_
    assert len(L) == 301 and model.n_iter_ == 300
    assert np.all(np.diff(L) >= -1e-11 * np.abs(L[1:]))
    assert L[-1] > L[0] + 1.0


def test_loose_loglik_tolerance_stops_early_and_W_tolerance_converges() -> None:
    X, _, _ = _ppca_data(40, 240, 4, 0.3, seed=8)
    loose = PPCA(4, init="thesis", algorithm="em", tol=1e-3, tol_kind="loglik", max_iter=20000).fit(X)
    assert loose.converged_ and loose.n_iter_ < 50
    ml = ppca_ml(X, 4)
    # the log-likelihood is close but the covariance is far from ML: the design's warning
    assert np.max(np.abs(loose.covariance_ - _cov(ml.W, ml.sigma2))) > 1e-3 * np.abs(ml.W).max() ** 2


def test_known_answer_recovers_generating_model() -> None:
    q, d, noise = 3, 20, 0.2
    X, W_true, mean_true = _ppca_data(20000, d, q, noise, seed=9)
    model = PPCA(q, random_state=0).fit(X)
    assert model.sigma2_ == pytest.approx(noise**2, rel=0.03)
    assert np.allclose(model.mean_, mean_true, atol=0.05)
    C_true = _cov(W_true, noise**2)
    assert np.max(np.abs(model.covariance_ - C_true)) < 0.05 * np.max(np.abs(C_true))
    # principal subspace: cosines of the principal angles all close to 1
    Q_true, _ = np.linalg.qr(W_true)
    Q_fit, _ = np.linalg.qr(model.W_)
    assert np.min(np.linalg.svd(Q_true.T @ Q_fit, compute_uv=False)) > 0.999


def test_density_matches_dense_multivariate_normal() -> None:
    X, _, _ = _ppca_data(25, 240, 4, 0.5, seed=10)
    model = PPCA(4).fit(X)
    dense = multivariate_normal(model.mean_, model.covariance_).logpdf(X[:5])
    assert np.allclose(model.score_samples(X[:5]), dense, rtol=1e-9)
    assert model.score(X) == pytest.approx(model.loglik_[-1], rel=1e-9)


def test_transform_is_posterior_mean_and_eq_3_9_projects_orthogonally() -> None:
    X, _, _ = _ppca_data(30, 50, 3, 0.5, seed=11)
    model = PPCA(3).fit(X)
    W, s2 = model.W_, model.sigma2_
    Z = model.transform(X)
    expected = np.linalg.solve(W.T @ W + s2 * np.eye(3), W.T @ (X - model.mean_).T).T
    assert np.allclose(Z, expected)
    # eq. 3.9 reconstructs the orthogonal projection onto span(W)
    P = W @ np.linalg.solve(W.T @ W, W.T)
    assert np.allclose(model.inverse_transform(Z, thesis_eq_3_9=True), (X - model.mean_) @ P + model.mean_)
    # the posterior-mean reconstruction is shrunk toward the mean
    shrunk = model.inverse_transform(Z) - model.mean_
    assert np.all(np.linalg.norm(shrunk, axis=1) < np.linalg.norm((X - model.mean_) @ P, axis=1))


def test_canonical_W_and_explained_variance() -> None:
    X, _, _ = _ppca_data(40, 240, 4, 0.3, seed=12)
    model = PPCA(4).fit(X)
    G = model.W_.T @ model.W_
    assert np.allclose(G, np.diag(np.diag(G)), atol=1e-8 * G.max())
    assert np.all(np.diff(np.diag(G)) < 0)
    ev = sample_eigenvalues(X)
    assert np.allclose(model.explained_variance_, ev[:4], rtol=1e-8)
    assert np.allclose(model.explained_variance_ratio_, ev[:4] / ev.sum(), rtol=1e-8)


def test_components_chosen_by_variance() -> None:
    X, _, _ = _ppca_data(40, 240, 4, 0.3, seed=13)
    ev = sample_eigenvalues(X)
    cum = np.cumsum(ev) / ev.sum()
    for frac in (0.5, 0.9, 0.99):
        q = components_for_variance(X, frac)
        assert cum[q - 1] >= frac - 1e-12 and (q == 1 or cum[q - 2] < frac)
        assert PPCA(variance=frac).fit(X).n_components_ == q
    assert components_for_variance(X, 1.0) == 38  # capped at q < N - 1


def test_seeded_fit_is_deterministic() -> None:
    X, _, _ = _ppca_data(20, 60, 2, 0.5, seed=14)
    a = PPCA(2, init="thesis", algorithm="em", max_iter=50, tol=0, random_state=5).fit(X)
    b = PPCA(2, init="thesis", algorithm="em", max_iter=50, tol=0, random_state=5).fit(X)
    c = PPCA(2, init="thesis", algorithm="em", max_iter=50, tol=0, random_state=6).fit(X)
    assert np.array_equal(a.W_, b.W_) and np.array_equal(a.loglik_, b.loglik_)
    assert not np.array_equal(a.W_, c.W_)


def test_gaussian_loglik_low_dimension_known_value() -> None:
    W = np.array([[1.0], [0.0]])
    x = np.array([[1.0, 2.0]])
    # C = diag(1 + 0.5, 0.5)
    expected = multivariate_normal([0, 0], np.diag([1.5, 0.5])).logpdf(x[0])
    assert gaussian_loglik(x, np.zeros(2), W, 0.5)[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(
    "kwargs, X",
    [
        ({"n_components": 0}, np.ones((5, 3))),
        ({"n_components": 4}, np.random.default_rng(0).normal(size=(5, 10))),  # q >= N - 1
        ({"n_components": 1, "tol_kind": "x"}, np.random.default_rng(0).normal(size=(5, 3))),
        ({"n_components": 1, "init": "zeros"}, np.random.default_rng(0).normal(size=(5, 3))),
        ({"n_components": 1}, np.full((5, 3), np.nan)),
        ({"n_components": 1}, np.ones((5, 3))),
        ({}, np.random.default_rng(0).normal(size=(5, 3))),
    ],
)
def test_invalid_settings_raise(kwargs: dict, X: np.ndarray) -> None:
    with pytest.raises(ValueError):
        PPCA(**kwargs).fit(X)
