"""Phase-indexed motion model (thesis eq. 3.12): poses, Jacobian, projection, likelihoods."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from handreplay.tracking.alignment import frame_phases, warp
from handreplay.tracking.motion_model import MotionModel, classify
from handreplay.tracking.ppca import PPCA

N_FRAMES, D, Q = 12, 20, 3


def _model(seed: int = 0, sigma2: float = 1e-3, name: str = "") -> MotionModel:
    rng = np.random.default_rng(seed)
    ph = np.linspace(0, 1, N_FRAMES)[:, None]
    mean = rng.uniform(0.2, 1.2, D) * np.sin(np.pi * ph) + rng.uniform(-0.5, 0.5, D) * ph
    eig = np.stack(
        [s * rng.normal(size=D) * np.sin((i + 1) * np.pi * ph) for i, s in enumerate((0.3, 0.2, 0.1))]
    )
    return MotionModel(mean, eig, sigma2, name)


def test_pose_at_samples_and_between() -> None:
    m = _model()
    a = np.array([0.5, -1.0, 2.0])
    frames = m.mean + np.einsum("qnd,q->nd", m.eigenposes, a)
    mu = np.linspace(0, 1, N_FRAMES)
    assert np.allclose(m.pose(mu, np.tile(a, (N_FRAMES, 1))), frames)
    mid = (np.arange(N_FRAMES - 1) + 0.25) / (N_FRAMES - 1)
    assert np.allclose(m.pose(mid, np.tile(a, (N_FRAMES - 1, 1))), 0.75 * frames[:-1] + 0.25 * frames[1:])
    assert m.pose(0.3, a).shape == (D,)


def test_jacobian_matches_finite_differences() -> None:
    m = _model(1)
    rng = np.random.default_rng(2)
    # stay away from the sample phases, where pose is not differentiable in mu
    k = rng.integers(0, N_FRAMES - 1, size=8)
    mu = (k + rng.uniform(0.1, 0.9, size=8)) / (N_FRAMES - 1)
    a = rng.normal(size=(8, Q))
    poses, J = m.pose_jacobian(mu, a)
    assert J.shape == (8, D, 1 + Q) and np.allclose(poses, m.pose(mu, a))
    h = 1e-6
    num_mu = (m.pose(mu + h, a) - m.pose(mu - h, a)) / (2 * h)
    assert np.allclose(J[..., 0], num_mu, atol=1e-6)
    for i in range(Q):
        e = np.zeros(Q)
        e[i] = h
        num = (m.pose(mu, a + e) - m.pose(mu, a - e)) / (2 * h)
        assert np.allclose(J[..., 1 + i], num, atol=1e-7)


def test_jacobian_at_sample_phases_is_one_sided() -> None:
    m = _model(3)
    a = np.array([1.0, 0.0, -0.5])
    h = 1e-7
    for mu in (0.0, 3 / 11, 1.0):
        _, J = m.pose_jacobian(mu, a)
        if mu < 1.0:
            one_sided = (m.pose(mu + h, a) - m.pose(mu, a)) / h
        else:
            one_sided = (m.pose(mu, a) - m.pose(mu - h, a)) / h
        assert np.allclose(J[:, 0], one_sided, atol=1e-5)


def test_latent_prior_is_standard_normal() -> None:
    m = _model()
    a = np.array([[0.3, -1.0, 2.0], [0.0, 0.0, 0.0]])
    assert np.allclose(m.latent_logpdf(a), multivariate_normal(np.zeros(Q), np.eye(Q)).logpdf(a))


def test_from_ppca_densities_agree() -> None:
    rng = np.random.default_rng(4)
    truth = _model(5, sigma2=0.01)
    a = rng.normal(size=(30, Q))
    X = truth.pose(np.tile(truth.phases, (30, 1)), np.repeat(a[:, None], N_FRAMES, axis=1))
    X = X + 0.1 * rng.normal(size=X.shape)
    ppca = PPCA(Q).fit(X.reshape(30, -1))
    m = MotionModel.from_ppca(ppca.mean_, ppca.W_, ppca.sigma2_, N_FRAMES)
    assert m.n_frames == N_FRAMES and m.dim == D and m.n_components == Q
    assert np.allclose(m.W, ppca.W_)
    assert np.allclose(m.aligned_log_likelihood(X), ppca.score_samples(X.reshape(30, -1)))
    # the stacked frames at the sample phases have exactly the PPCA density
    assert m.log_likelihood(X[0], m.phases) == pytest.approx(ppca.score_samples(X[0].ravel()[None])[0])


def test_log_likelihood_matches_dense_gaussian_at_arbitrary_phases() -> None:
    m = _model(6, sigma2=0.02)
    rng = np.random.default_rng(7)
    mu = np.sort(rng.uniform(0, 1, 4))
    y = m.pose(mu, np.tile(rng.normal(size=Q), (4, 1))) + 0.1 * rng.normal(size=(4, D))
    mean, B = m.basis(mu)
    Bs = B.reshape(-1, Q)
    dense = multivariate_normal(mean.ravel(), Bs @ Bs.T + m.sigma2 * np.eye(4 * D)).logpdf(y.ravel())
    assert m.log_likelihood(y, mu) == pytest.approx(dense, rel=1e-10)


def test_posterior_latent_minimises_regularised_cost() -> None:
    m = _model(8, sigma2=0.05)
    rng = np.random.default_rng(9)
    mu = np.linspace(0.1, 0.9, 6)
    y = m.pose(mu, np.tile(rng.normal(size=Q), (6, 1))) + 0.2 * rng.normal(size=(6, D))
    a, cov = m.posterior_latent(y, mu)

    def cost(b: np.ndarray) -> float:
        return float(np.sum((y - m.pose(mu, np.tile(b, (6, 1)))) ** 2) / m.sigma2 + b @ b)

    for _ in range(5):
        assert cost(a) < cost(a + 0.01 * rng.normal(size=Q))
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert m.project(y, mu).cost == pytest.approx(cost(a))


def test_project_pose_recovers_phase_and_latent() -> None:
    m = _model(10, sigma2=1e-6)
    for mu_true, a_true in [(0.37, np.array([0.5, -0.3, 0.8])), (0.81, np.array([-1.0, 0.4, 0.0]))]:
        p = m.project_pose(m.pose(mu_true, a_true))
        assert p.phases[0] == pytest.approx(mu_true, abs=1e-4)
        assert np.allclose(p.latent, a_true, atol=1e-2)


def test_project_window_with_unknown_phases() -> None:
    m = _model(11, sigma2=1e-4)
    rng = np.random.default_rng(12)
    a_true = np.array([0.8, -0.6, 0.5])
    mu_true = frame_phases(30, (0, 18, 29))
    y = m.pose(mu_true, np.tile(a_true, (30, 1))) + 0.01 * rng.normal(size=(30, D))
    p = m.project(y)
    assert np.max(np.abs(p.phases - mu_true)) < 0.03
    assert np.allclose(p.latent, a_true, atol=0.1)
    assert np.sqrt(np.mean((m.reconstruct(y) - y) ** 2)) < 0.03
    # a part of the execution: open-ended phases
    part = m.project(y[8:20], complete=False)
    assert np.max(np.abs(part.phases - mu_true[8:20])) < 0.03


def test_classify_complete_executions() -> None:
    models = {f"act{i}": _model(20 + i, sigma2=0.01, name=f"act{i}") for i in range(4)}
    rng = np.random.default_rng(13)
    for name, truth in models.items():
        for _ in range(3):
            T = int(rng.integers(25, 60))
            middle = int(rng.integers(int(0.35 * T), int(0.65 * T)))
            mu = frame_phases(T, (0, middle, T - 1))
            y = truth.pose(mu, np.tile(rng.normal(size=Q), (T, 1))) + 0.05 * rng.normal(size=(T, D))
            best, scores = classify(models, y)
            assert best == name and set(scores) == set(models)
            assert classify(models, y, key_frames=np.array([0, middle, T - 1]))[0] == name
            assert classify(models, y, phases=mu)[0] == name
            aligned = warp(y, (0, middle, T - 1), N_FRAMES)
            assert classify(models, y, key_frames=np.array([0, middle, T - 1]))[1][name] == pytest.approx(
                float(truth.aligned_log_likelihood(aligned)[0])
            )


@pytest.mark.parametrize(
    "call",
    [
        lambda m: MotionModel(m.mean, m.eigenposes[:, :5], m.sigma2),
        lambda m: MotionModel(m.mean, m.eigenposes, 0.0),
        lambda m: m.log_likelihood(np.zeros((3, D)), np.zeros(2)),
        lambda m: m.log_likelihood(np.zeros((3, D + 1)), np.zeros(3)),
        lambda m: m.project(np.full((3, D), np.nan)),
        lambda m: m.project_pose(np.zeros(D), phase_range=(0.5, 0.2)),
        lambda m: classify({}, np.zeros((3, D))),
    ],
)
def test_invalid_input_raises(call) -> None:
    with pytest.raises(ValueError):
        call(_model())


def test_motion_tables_stack_models_of_different_sizes() -> None:
    # Eq. 3.12 written out per model, against the stacked, padded tables the trackers evaluate.
    from handreplay.tracking.motion_model import MotionTables

    rng = np.random.default_rng(21)
    models = [MotionModel(rng.normal(size=(f, 20)), rng.normal(size=(q, f, 20)), s2)
              for f, q, s2 in ((12, 4, 0.01), (7, 2, 0.02), (9, 1, 0.005))]
    tables = MotionTables(models)
    assert tables.q == 4 and tables.F == 12 and list(tables.q_of) == [0, 4, 2, 1]
    ids = np.repeat([1, 2, 3], 40)
    mu = rng.uniform(-0.2, 1.2, ids.size)
    mu[:6] = [0.0, 1.0, 1 / 11, 0.5, 1e-12, 1 - 1e-12]
    a = rng.normal(size=(ids.size, 4))
    pose, J = tables.pose_jacobian(ids, mu, a)
    for i, k in enumerate(ids):
        m = models[k - 1]
        n1 = m.n_frames - 1
        s = min(max(mu[i], 0.0), 1.0) * n1
        j = min(int(np.floor(s)), n1 - 1)
        t = s - j
        f = m.mean + np.einsum("qfd,q->fd", m.eigenposes, a[i, : m.n_components])
        np.testing.assert_allclose(pose[i], (1 - t) * f[j] + t * f[j + 1], atol=1e-12)
        dmu = n1 * (f[j + 1] - f[j]) if 0.0 <= mu[i] <= 1.0 else 0.0
        np.testing.assert_allclose(J[i, :, 0], dmu, atol=1e-11)
        E = np.moveaxis(m.eigenposes, 0, -1)
        np.testing.assert_allclose(J[i, :, 1 : 1 + m.n_components], (1 - t) * E[j] + t * E[j + 1], atol=1e-12)
        assert np.all(J[i, :, 1 + m.n_components :] == 0.0)
    # A single model's methods are the stacked evaluation of that model.
    np.testing.assert_array_equal(models[1].pose(mu[:5], a[:5, :2]), tables.pose(np.full(5, 2), mu[:5], a[:5]))
    # The latent posterior at a phase is PPCA's (eq. 3.6), as MotionModel.posterior_latent has it for one frame.
    y = rng.normal(size=(3, 20))
    post = tables.posterior_latent(np.array([1, 2, 3]), np.array([0.3, 0.6, 0.9]), y)
    for i, (m, phase) in enumerate(zip(models, (0.3, 0.6, 0.9))):
        expected, _ = m.posterior_latent(y[i][None], np.array([phase]))
        np.testing.assert_allclose(post[i, : m.n_components], expected, atol=1e-12)
        assert np.all(post[i, m.n_components :] == 0.0)
