"""The learnt pose prior and its Kalman filter (tracking/pose_prior.py)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from handreplay.tracking.hand_model import POSE_LOWER, POSE_UPPER, apply_increment, neutral_pose
from handreplay.tracking.pose_prior import (
    GaussMarkov,
    PoseFilter,
    PosePrior,
    Regime,
    VarianceFactor,
    learn_pose_prior,
    mahalanobis_per_dim,
    mixture,
    pose_difference,
    second_moment,
)


def _spd(rng: np.random.Generator, d: int, scale: float) -> np.ndarray:
    B = rng.standard_normal((d, d))
    return scale * (B @ B.T / d + 0.1 * np.eye(d))


def _prior(rng: np.random.Generator) -> PosePrior:
    C = _spd(rng, 20, 0.05)
    Q = 0.01 * C + _spd(rng, 20, 1e-4)
    mean = 0.5 * (POSE_LOWER[7:] + POSE_UPPER[7:])
    return PosePrior(GaussMarkov(mean, C, Q), _spd(rng, 6, 1e-5), _spd(rng, 6, 1e-6))


def test_transition_keeps_the_marginal_and_the_change_covariance() -> None:
    rng = np.random.default_rng(0)
    gm = _prior(rng).angles
    A, S, C, Q = gm.A, gm.S, gm.cov, gm.change_cov
    np.testing.assert_allclose(A @ C @ A.T + S, C, atol=1e-12)
    np.testing.assert_allclose((A - np.eye(20)) @ C @ (A - np.eye(20)).T + S, Q, atol=1e-12)
    assert np.linalg.eigvalsh(S).min() >= -1e-15


def test_simulated_process_has_the_learnt_covariances() -> None:
    """x_t from the recursion, started in the marginal: sample covariances of x and of its changes."""
    rng = np.random.default_rng(1)
    gm = GaussMarkov(np.zeros(3), np.diag([1.0, 2.0, 0.5]) + 0.3, 0.05 * np.eye(3) + 0.01)
    n, T = 4000, 60
    x = rng.multivariate_normal(np.zeros(3), gm.cov, size=n)
    changes = []
    for _ in range(T):
        new = x @ gm.A.T + rng.multivariate_normal(np.zeros(3), gm.S, size=n)
        changes.append(new - x)
        x = new
    np.testing.assert_allclose(np.cov(x.T), gm.cov, rtol=0.08, atol=0.03)
    np.testing.assert_allclose(second_moment(np.concatenate(changes)), gm.change_cov, rtol=0.05, atol=0.003)


def test_filter_equals_filterpy_kalman_filter_on_a_linear_gaussian_model() -> None:
    """motion="fit": the angles under a fixed regime with linear measurements z = Hm x + v of some angles."""
    rng = np.random.default_rng(2)
    prior = _prior(rng)
    gm = prior.angles
    m, idx = 12, np.r_[0:8, 12:16]
    Hm = np.zeros((m, 20))
    Hm[np.arange(m), idx] = 1.0
    Hm[:, :] += 0.2 * rng.standard_normal((m, 20)) * (rng.random((m, 20)) < 0.2)
    R = np.diag(rng.uniform(1e-3, 4e-3, m))
    Ri = np.linalg.inv(np.linalg.cholesky(R))  # R^-1/2 (lower-triangular inverse)
    kf = KalmanFilter(dim_x=20, dim_z=m)
    kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = gm.mean.copy(), gm.cov.copy(), gm.A, gm.S, Hm, R
    kf.B = np.eye(20)
    ours = PoseFilter(prior, motion="fit")
    base = neutral_pose()
    truth = gm.mean.copy()
    compared = 0
    for t in range(25):
        truth = gm.mean + gm.A @ (truth - gm.mean) + rng.multivariate_normal(np.zeros(20), gm.S)
        z = Hm @ truth + rng.multivariate_normal(np.zeros(m), R)
        theta = truth + 0.05 * rng.standard_normal(20)  # any linearisation point: the data term is exact
        J = np.zeros((m, 26))
        J[:, 6:] = Ri @ Hm
        r = Ri @ (Hm @ theta - z)
        fit = base.copy()
        fit[7:] = theta
        if t == 0:
            step = ours.start(fit, J.T @ J, J.T @ r)
        else:
            kf.predict(u=gm.mean - gm.A @ gm.mean)
            step = ours.step(fit, J.T @ J, J.T @ r)
        kf.update(z)
        unclipped = np.all((kf.x > POSE_LOWER[7:]) & (kf.x < POSE_UPPER[7:]))
        if unclipped:
            np.testing.assert_allclose(step.pose[7:], kf.x, atol=1e-9)
            compared += 1
        np.testing.assert_allclose(step.cov, kf.P, atol=1e-10)
        np.testing.assert_allclose(step.pose[:7], base[:7])  # motion="fit": the fit's global pose
        if not unclipped:  # the state carries the clipped mean: keep the reference on it
            kf.x = step.pose[7:].copy()
    assert compared >= 20


def test_data_without_information_leaves_the_prediction_and_pinning_data_win() -> None:
    rng = np.random.default_rng(3)
    prior = _prior(rng)
    f = PoseFilter(prior, motion="random-walk")
    pose = neutral_pose()
    f.start(pose, 1e8 * np.eye(26), np.zeros(26))
    predicted, P, _, _ = f.predict()
    step = f.step(apply_increment(pose, 0.01 * np.ones(26)), np.zeros((26, 26)), np.zeros(26))
    np.testing.assert_allclose(step.pose, predicted, atol=1e-12)
    np.testing.assert_allclose(step.cov, P, atol=1e-15)
    target = apply_increment(step.pose, 0.02 * rng.standard_normal(26))
    pinned = f.step(target, 1e12 * np.eye(26), np.zeros(26))
    np.testing.assert_allclose(pinned.pose[:3], target[:3], atol=1e-6)
    np.testing.assert_allclose(pinned.pose[7:], np.clip(target[7:], POSE_LOWER[7:], POSE_UPPER[7:]), atol=1e-6)
    assert abs(abs(pinned.pose[3:7] @ target[3:7]) - 1.0) < 1e-10


def test_constant_velocity_extrapolates_the_global_pose() -> None:
    """Without data the constant-velocity filter moves the pose by its velocity each frame."""
    rng = np.random.default_rng(4)
    prior = _prior(rng)
    f = PoseFilter(prior, motion="constant-velocity")
    pose = neutral_pose()
    v = np.array([0.002, -0.001, 0.003, 0.01, 0.0, -0.02])
    f.start(pose, 1e10 * np.eye(26), np.zeros(26))
    for k in range(1, 6):  # observed moving at v: the filter learns the velocity
        target = apply_increment(pose, np.concatenate([k * v, np.zeros(20)]))
        f.step(target, 1e10 * np.eye(26), np.zeros(26))
    last = f.step(target, np.zeros((26, 26)), np.zeros(26))
    np.testing.assert_allclose(pose_difference(last.pose, target)[:6], v, rtol=0.05, atol=1e-5)
    assert last.cov.shape == (32, 32)


def test_pose_difference_inverts_apply_increment() -> None:
    rng = np.random.default_rng(5)
    b = apply_increment(neutral_pose(), 0.3 * rng.standard_normal(26))
    d = 0.4 * rng.standard_normal((7, 26))
    a = apply_increment(np.broadcast_to(b, (7, 27)), d)
    np.testing.assert_allclose(pose_difference(a, b), d, atol=1e-12)


def test_mixture_is_moment_matched() -> None:
    rng = np.random.default_rng(6)
    regimes = [Regime(rng.standard_normal(3), _spd(rng, 3, 1.0)) for _ in range(3)]
    w = np.array([0.2, 0.5, 0.3])
    mix = mixture(regimes, w * 7.0)  # weights need not be normalised
    k = rng.choice(3, p=w, size=200_000)
    samples = np.stack([rng.multivariate_normal(r.mean, r.cov, size=200_000) for r in regimes])[k, np.arange(200_000)]
    np.testing.assert_allclose(mix.mean, samples.mean(0), atol=0.01)
    np.testing.assert_allclose(mix.cov, np.cov(samples.T), atol=0.03)


def _linear_fit_frames(rng: np.random.Generator, n: int, sd: float = 0.3):
    """(H, |r*|^2, rows) of n least-squares fits of 26 parameters to 60 unit-scaled rows with noise s.d. ``sd``."""
    frames = []
    for _ in range(n):
        J = rng.standard_normal((60, 26))
        e = sd * rng.standard_normal(60)
        x, *_ = np.linalg.lstsq(J, e, rcond=None)
        r = e - J @ x
        frames.append((J.T @ J, float(r @ r), 60))
    return frames


def test_variance_factor_recovers_the_residual_scale() -> None:
    """Residuals of a linear fit with noise s.d. 0.3 on unit-scaled rows: s^2 -> 0.09 (the windowed median's
    own spread is ~6 %, so its typical value over the last 100 frames is what is compared)."""
    vf = VarianceFactor(np.full(26, 1e-9))
    values = [vf.update(*frame) for frame in _linear_fit_frames(np.random.default_rng(7), 200)]
    assert np.median(values[100:]) == pytest.approx(0.09, rel=0.03)


def test_variance_factor_is_not_set_by_one_outlier_frame() -> None:
    """A frame whose residuals hold a confident outlier at full weight (a track's first frame, which no gate
    judges) moves s^2 no further than one more clean frame would, from the third frame on: the pooled ratio
    sum |r*|^2 / sum (n - p_eff) kept such a frame's |r*|^2 for the rest of the track."""
    frames = _linear_fit_frames(np.random.default_rng(8), 60)
    spoilt = list(frames)
    for t in (0, 30):  # 50 s.d. on one residual: |r*|^2 ~ 200 against ~3 for a clean frame
        H, rr, n = spoilt[t]
        spoilt[t] = (H, rr + 50.0**2 * 0.09, n)
    clean_vf, spoilt_vf = VarianceFactor(np.full(26, 1e-9)), VarianceFactor(np.full(26, 1e-9))
    clean = np.array([clean_vf.update(*f) for f in frames])
    robust = np.array([spoilt_vf.update(*f) for f in spoilt])
    assert robust[0] > 10 * clean[0]  # a first frame alone is all there is to go by
    np.testing.assert_allclose(robust[2:], clean[2:], rtol=0.35)
    pooled = np.cumsum([f[1] for f in spoilt]) / np.cumsum([f[2] - 26 for f in spoilt])
    assert pooled[-1] > 1.5 * clean[-1]  # what the pooled ratio did with the same frames


def test_learning_chooses_the_latent_dimension_and_is_calibrated() -> None:
    """Sequences from a known 3-dimensional PPCA of the angles: q = 3 by held-out likelihood, and
    held-out frames have Mahalanobis distance ~1 per dimension."""
    rng = np.random.default_rng(8)
    W = 0.2 * rng.standard_normal((20, 3))
    mean = 0.5 * (POSE_LOWER[7:] + POSE_UPPER[7:])
    seqs, groups = [], []
    for s in range(5):
        T = 300
        z = np.cumsum(0.05 * rng.standard_normal((T, 3)), axis=0)
        z = (z - z.mean(0)) / z.std(0)
        angles = mean + z @ W.T + 0.01 * rng.standard_normal((T, 20))
        poses = np.tile(neutral_pose(), (T, 1))
        poses[:, 7:] = angles
        seqs.append(poses)
        groups.append(f"s{s}")
    learnt = learn_pose_prior(seqs, groups, candidates=(1, 2, 3, 4, 5, 6))
    assert learnt.n_components == 3
    assert set(learnt.heldout_loglik) == {1, 2, 3, 4, 5, 6}
    held = learn_pose_prior(seqs[:4], groups[:4], n_components=3)
    assert 0.7 < float(np.mean(mahalanobis_per_dim(seqs[4][:, 7:], held.mean, held.cov))) < 1.4
    np.testing.assert_allclose(learnt.change_cov, second_moment(np.concatenate([np.diff(s[:, 7:], axis=0) for s in seqs])))
    assert np.allclose(learnt.global_change_cov, 0.0) and np.allclose(learnt.global_accel_cov, 0.0)
    learnt.pose_prior()  # a valid filter prior


@pytest.mark.parametrize("bad", [
    dict(cov=-np.eye(20)),
    dict(change_cov=np.ones((20, 20)) - 2 * np.eye(20)),
    dict(cov=np.eye(19)),
])
def test_bad_priors_raise(bad) -> None:
    kwargs = dict(mean=np.zeros(20), cov=np.eye(20), change_cov=0.01 * np.eye(20)) | bad
    with pytest.raises(ValueError):
        GaussMarkov(**kwargs)


def test_bad_motion_raises() -> None:
    with pytest.raises(ValueError, match="motion"):
        PoseFilter(_prior(np.random.default_rng(9)), motion="teleport")


def test_fusion_regime_is_the_posterior_mixture_of_the_pooled_prior_and_the_action_marginals() -> None:
    from pathlib import Path

    from handreplay.formats.priors_file import load_priors
    from handreplay.tracking.prior_fusion import PriorFusion, action_regime

    priors = load_priors(Path(__file__).resolve().parents[1] / "recordings" / "priors.npz")
    models = priors.models()
    fusion = PriorFusion(priors.pose_prior(), models, prior_precision=np.ones(26))
    names = list(models)
    rng = np.random.default_rng(10)
    phases = dict(zip(names, rng.random(len(names))))
    w = rng.random(len(names) + 1)
    posterior = dict(zip(["free", *names], w / w.sum()))
    got = fusion.regime_of("free", posterior, phases)
    want = mixture([priors.pose_prior().angles.regime()] + [action_regime(models[n], phases[n]) for n in names],
                   np.array([posterior["free"]] + [posterior[n] for n in names]))
    np.testing.assert_allclose(got.mean, want.mean, atol=1e-12)
    np.testing.assert_allclose(got.cov, want.cov, atol=1e-12)
    # a posterior certain of free motion: the pooled prior itself
    certain = {"free": 1.0, **{n: 1e-9 for n in names}}
    assert fusion.regime_of("free", certain, phases) is None
    decided = PriorFusion(priors.pose_prior(), models, regime="decided", prior_precision=np.ones(26))
    r = decided.regime_of(names[0], posterior, phases)
    np.testing.assert_allclose(r.cov, action_regime(models[names[0]], phases[names[0]]).cov)
    assert decided.regime_of("free", posterior, phases) is None


def test_an_inflated_step_is_the_step_under_the_widened_marginal_and_pulls_less_to_the_mean() -> None:
    """``PoseFilter.step(inflation=k)`` predicts under N(m, k C): the same step as under that regime, and a
    hidden angle (no data) is pulled less towards the mean; the change covariance Q stays, so does its spread."""
    rng = np.random.default_rng(4)
    prior = _prior(rng)
    pose = neutral_pose()
    pose[7:] = np.clip(prior.angles.mean + 0.3, POSE_LOWER[7:], POSE_UPPER[7:])  # away from the mean
    H = np.zeros((26, 26))
    H[:6, :6] = 1e8 * np.eye(6)  # the global pose seen, the angles hidden

    def filter_at(p: np.ndarray) -> PoseFilter:
        f = PoseFilter(prior, motion="random-walk")
        f.start(p, 1e8 * np.eye(26), np.zeros(26))
        f.step(p, 1e8 * np.eye(26), np.zeros(26))
        return f

    k = 4.0
    a = filter_at(pose).step(pose, H, np.zeros(26), inflation=k)
    b = filter_at(pose).step(pose, H, np.zeros(26), 1.0, Regime(prior.angles.mean, k * prior.angles.cov))
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-12)
    np.testing.assert_allclose(a.cov, b.cov, atol=1e-14)
    plain = filter_at(pose).step(pose, H, np.zeros(26))
    to_mean = lambda s: np.abs(s.pose[7:] - prior.angles.mean)  # noqa: E731
    assert np.all(to_mean(a) >= to_mean(plain) - 1e-12) and np.any(to_mean(a) > to_mean(plain) + 1e-6)


def test_fusion_steps_aside_by_the_fit_postures_mahalanobis_distance() -> None:
    from pathlib import Path

    from handreplay.formats.priors_file import load_priors
    from handreplay.tracking.prior_fusion import PriorFusion

    priors = load_priors(Path(__file__).resolve().parents[1] / "recordings" / "priors.npz")
    pooled = priors.pose_prior().angles.regime()
    fusion = PriorFusion(priors.pose_prior(), priors.models(), prior_precision=np.ones(26), step_aside=50.0)
    pose = neutral_pose()
    pose[7:] = pooled.mean
    assert fusion.inflation(pose, None) == 1.0  # the prior explains its own mean
    d = np.linalg.cholesky(pooled.cov) @ np.full(20, 3.0)  # m2 = 9 * 20 = 180
    pose[7:] = pooled.mean + d
    assert fusion.inflation(pose, None) == pytest.approx(180.0 / 50.0)
    never = PriorFusion(priors.pose_prior(), priors.models(), prior_precision=np.ones(26))
    assert never.inflation(pose, None) == 1.0  # step_aside inf: the old filter
    with pytest.raises(ValueError, match="step_aside"):
        PriorFusion(priors.pose_prior(), priors.models(), prior_precision=np.ones(26), step_aside=0.0)
    from handreplay.tracking.tracker_settings import LMSettings, PFSettings

    assert LMSettings(step_aside=float("inf")).step_aside == float("inf") and PFSettings().step_aside == 300.0
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="step_aside"):
            LMSettings(step_aside=bad)
        with pytest.raises(ValueError, match="step_aside"):
            PFSettings(step_aside=bad)
