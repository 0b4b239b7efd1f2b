"""Rauch-Tung-Striebel smoothing of the pose filter (tracking/smoothing.py)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter, rts_smoother

from handreplay.tracking.hand_model import POSE_LOWER, POSE_UPPER, apply_increment, neutral_pose
from handreplay.tracking.pose_prior import GaussMarkov, PoseFilter, PosePrior, pose_difference
from handreplay.tracking.smoothing import FixedLagSmoother, smooth_interval


def _spd(rng: np.random.Generator, d: int, scale: float) -> np.ndarray:
    B = rng.standard_normal((d, d))
    return scale * (B @ B.T / d + 0.1 * np.eye(d))


def _prior(rng: np.random.Generator, scale: float = 0.01) -> PosePrior:
    C = _spd(rng, 20, scale)
    Q = 0.05 * C + _spd(rng, 20, 1e-3 * scale)
    mean = 0.5 * (POSE_LOWER[7:] + POSE_UPPER[7:])
    return PosePrior(GaussMarkov(mean, C, Q), _spd(rng, 6, 1e-5), _spd(rng, 6, 1e-6))


def _linear_run(rng, prior, T=30):
    """Partial linear measurements of the angles: (fit poses, H, g) per frame, and filterpy's model."""
    gm = prior.angles
    m = 10
    Hm = np.zeros((m, 20))
    Hm[np.arange(m), rng.permutation(20)[:m]] = 1.0
    R = np.diag(rng.uniform(2e-4, 1e-3, m))
    Ri = np.linalg.inv(np.linalg.cholesky(R))
    x = gm.mean.copy()
    frames = []
    for t in range(T):
        x = gm.mean + gm.A @ (x - gm.mean) + rng.multivariate_normal(np.zeros(20), gm.S)
        z = Hm @ x + rng.multivariate_normal(np.zeros(m), R)
        if 12 <= t < 20:  # a gap: no data, the smoother interpolates
            z = None
        J = np.zeros((m, 26))
        J[:, 6:] = Ri @ Hm
        fit = neutral_pose()
        fit[7:] = gm.mean
        r = Ri @ (Hm @ fit[7:] - z) if z is not None else np.zeros(m)
        H = J.T @ J if z is not None else np.zeros((26, 26))
        frames.append((fit, H, J.T @ r, z))
    return frames, Hm, R


def test_fixed_interval_equals_filterpy_rts_smoother_on_a_linear_gaussian_model() -> None:
    """motion="fit" with the pooled regime is a linear-Gaussian model in x - m: filterpy's KalmanFilter
    and rts_smoother on the centred angles give the same smoothed means and covariances."""
    rng = np.random.default_rng(0)
    prior = _prior(rng)
    gm = prior.angles
    frames, Hm, R = _linear_run(rng, prior)
    f = PoseFilter(prior, motion="fit")
    steps = [f.start(*frames[0][:3])] + [f.step(*fr[:3]) for fr in frames[1:]]
    kf = KalmanFilter(dim_x=20, dim_z=Hm.shape[0])
    kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = np.zeros(20), gm.cov.copy(), gm.A, gm.S, Hm, R
    xs, Ps = [], []
    for t, (_, _, _, z) in enumerate(frames):
        if t:
            kf.predict()
        kf.update(None if z is None else z - Hm @ gm.mean)
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    xs, Ps = np.array(xs), np.array(Ps)
    np.testing.assert_allclose(np.array([s.pose[7:] for s in steps]) - gm.mean, xs, atol=1e-9)
    ref_x, ref_P, _, _ = rts_smoother(xs, Ps, np.repeat(gm.A[None], len(xs), 0), np.repeat(gm.S[None], len(xs), 0))
    ours = smooth_interval(steps)
    assert np.all([(s.pose[7:] > POSE_LOWER[7:]).all() and (s.pose[7:] < POSE_UPPER[7:]).all() for s in ours])
    np.testing.assert_allclose(np.array([s.pose[7:] for s in ours]) - gm.mean, ref_x, atol=1e-9)
    np.testing.assert_allclose(np.array([s.cov for s in ours]), ref_P, atol=1e-12)
    # in the gap the smoothed covariance is far below the filtered one (the future frames count)
    assert np.trace(ours[15].cov) < 0.95 * np.trace(steps[15].cov)


def test_fixed_lag_equals_the_interval_smoother_of_the_frames_so_far() -> None:
    rng = np.random.default_rng(1)
    prior = _prior(rng)
    frames, _, _ = _linear_run(rng, prior, T=25)
    f = PoseFilter(prior, motion="random-walk")
    steps = [f.start(*frames[0][:3])] + [f.step(*fr[:3]) for fr in frames[1:]]
    for lag in (0, 1, 4, 40):
        lagged = FixedLagSmoother(lag)
        out = []
        for t, s in enumerate(steps):
            got = lagged.push(s)
            if got is None:
                assert t < lag
                continue
            want = smooth_interval(steps[: t + 1])[t - lag]
            np.testing.assert_allclose(got.pose, want.pose, atol=1e-12)
            out.append(got)
        out += lagged.flush()
        assert len(out) == len(steps)
        if lag == 0:
            assert all(np.array_equal(o.pose, s.pose) for o, s in zip(out, steps))
        if lag >= len(steps):
            full = smooth_interval(steps)
            assert all(np.allclose(o.pose, s.pose, atol=1e-12) for o, s in zip(out, full))


def test_constant_velocity_smoother_interpolates_a_gap_in_the_global_pose() -> None:
    """The hand moves at constant velocity; frames 10-19 give no data. Filtered: extrapolated from
    frame 9 with a velocity estimated from noisy data; smoothed: pulled to the track on both sides."""
    rng = np.random.default_rng(2)
    prior = _prior(rng)
    f = PoseFilter(prior, motion="constant-velocity")
    start = neutral_pose()
    v = np.array([0.004, -0.002, 0.001, 0.02, -0.01, 0.0])
    truth = [apply_increment(start, np.concatenate([t * v, np.zeros(20)])) for t in range(30)]
    H = np.diag(np.concatenate([np.full(3, 1e6), np.full(3, 1e3), np.full(20, 1e3)]))
    steps = []
    for t, x in enumerate(truth):
        noisy = apply_increment(x, np.concatenate([rng.normal(0, 1e-3, 3), rng.normal(0, 3e-2, 3), np.zeros(20)]))
        Ht = H if not 10 <= t < 20 else np.zeros((26, 26))
        steps.append((f.start if t == 0 else f.step)(noisy, Ht, np.zeros(26)))
    smoothed = smooth_interval(steps)
    gap = range(10, 20)

    def err(poses):
        return np.mean([np.linalg.norm(pose_difference(poses[t], truth[t])[:3]) for t in gap])

    assert err([s.pose for s in smoothed]) < 0.5 * err([s.pose for s in steps])


def test_bad_lag_raises() -> None:
    with pytest.raises(ValueError):
        FixedLagSmoother(-1)
