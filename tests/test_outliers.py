"""The per-keypoint outlier process: the mixture's responsibilities, the gate radius, EM's online
updates checked by hand, invariance to the hand's common motion, and what it buys a tracker."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.tracking.outliers import GateSettings, KeypointGate, gate_radius, responsibilities
from handreplay.tracking.track_recovery import keypoint_errors, persistent_residual
from handreplay.tracking.tracker import Observation

AREA = 640.0 * 480.0


def test_responsibility_is_the_mixture_posterior_by_hand() -> None:
    r = np.array([[3.0, 4.0]])  # |r| = 5
    w, tau = 0.9, 4.0
    inlier = w * np.exp(-0.5 * 25.0 / 16.0) / (2 * np.pi * 16.0)
    outlier = (1 - w) / AREA
    assert responsibilities(r, w, tau, AREA)[0] == pytest.approx(inlier / (inlier + outlier), rel=1e-12)


def test_far_keypoints_get_zero_weight_without_nan() -> None:
    gamma = responsibilities(np.array([[0.0, 0.0], [1e4, 0.0], [1e200, 1e200]]), 0.95, 5.0, AREA)
    assert np.all(np.isfinite(gamma))
    assert gamma[0] > 0.999 and gamma[1] < 1e-300 and gamma[2] < 1e-300


@pytest.mark.parametrize(("w", "tau"), [(0.95, 6.0), (0.6, 4.0), (0.995, 10.0)])
def test_gate_radius_is_where_inlier_and_outlier_are_equally_likely(w: float, tau: float) -> None:
    r_star = gate_radius(w, tau, AREA)
    assert responsibilities(np.array([[r_star, 0.0]]), w, tau, AREA)[0] == pytest.approx(0.5, abs=1e-9)
    # about 4.6 tau at w = 0.95 in a VGA image (the module docstring's figure)
    if (w, tau) == (0.95, 6.0):
        assert 4.3 * tau < r_star < 4.7 * tau


def _hand(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(200.0, 400.0, size=(21, 2))


def test_one_outlier_is_gated_and_inliers_kept() -> None:
    rng = np.random.default_rng(0)
    predicted = _hand(rng)
    z = predicted + rng.normal(0.0, 1.0, size=(21, 2))
    z[8] += [40.0, -30.0]  # a confident fingertip 50 px off
    gate = KeypointGate(AREA)
    seen = gate.gate(Observation(z, np.ones(21)), predicted)
    assert gate.gamma_[8] < 1e-3 and seen.confidence[8] == 0.0  # gated out: hidden
    assert np.all(np.delete(gate.gamma_, 8) > 0.99)
    assert np.allclose(np.delete(seen.confidence, 8), np.delete(gate.gamma_, 8))
    assert np.array_equal(seen.keypoints, z)


def test_common_motion_of_the_whole_hand_is_no_outlier() -> None:
    rng = np.random.default_rng(1)
    predicted = _hand(rng)
    noise = rng.normal(0.0, 1.0, size=(21, 2))
    still, moved = KeypointGate(AREA), KeypointGate(AREA)
    still.gate(Observation(predicted + noise, np.ones(21)), predicted)
    moved.gate(Observation(predicted + noise + [60.0, -45.0], np.ones(21)), predicted)
    assert np.allclose(still.gamma_, moved.gamma_, atol=1e-12)
    assert np.all(moved.gamma_ > 0.99)


def test_online_updates_are_the_em_step_by_hand() -> None:
    rng = np.random.default_rng(2)
    predicted = _hand(rng)
    z = predicted + rng.normal(0.0, 2.0, size=(21, 2))
    z[3] += 80.0
    conf = np.ones(21)
    conf[[0, 1]] = 0.0  # hidden: not gated, not counted
    settings = GateSettings(inlier_share=0.9, scale_px=6.0, min_scale_px=1.0, forgetting=0.25)
    gate = KeypointGate(AREA, settings)
    gate.gate(Observation(z, conf), predicted)
    vis = conf > 0
    d = z[vis] - predicted[vis]
    r = d - np.median(d, axis=0)
    gamma = responsibilities(r, 0.9, 6.0, AREA)
    w = 0.75 * 0.9 + 0.25 * gamma.mean()
    tau2 = 0.75 * 36.0 + 0.25 * float(gamma @ (r * r).sum(axis=1)) / (2 * gamma.sum())
    assert gate.w_ == pytest.approx(w, rel=1e-12)
    assert gate.tau_ == pytest.approx(np.sqrt(tau2), rel=1e-12)
    assert np.array_equal(gate.gamma_[~vis], [1.0, 1.0])


def test_the_inlier_share_stays_within_its_bounds() -> None:
    rng = np.random.default_rng(3)
    predicted = _hand(rng)
    gate = KeypointGate(AREA, GateSettings(min_inlier_share=0.6, max_scale_px=10.0))
    for _ in range(50):  # every keypoint somewhere else: the prediction, not the detector, is wrong
        gate.gate(Observation(_hand(rng), np.ones(21)), predicted)
    assert gate.w_ == pytest.approx(0.6) and gate.tau_ == 10.0
    gate.reset()
    assert gate.w_ == GateSettings().inlier_share and np.all(gate.gamma_ == 1.0)


def test_too_few_keypoints_are_not_gated() -> None:
    rng = np.random.default_rng(4)
    predicted = _hand(rng)
    conf = np.zeros(21)
    conf[:2] = 1.0
    obs = Observation(predicted + 100.0 * np.eye(21, 2), conf)
    assert KeypointGate(AREA).gate(obs, predicted) is obs


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError):
        GateSettings(min_inlier_share=0.99, inlier_share=0.9)
    with pytest.raises(ValueError):
        GateSettings(min_scale_px=0.0)
    with pytest.raises(ValueError):
        GateSettings(scale_px=30.0, max_scale_px=25.0)
    with pytest.raises(ValueError):
        KeypointGate(0.0)


def test_persistent_residual_keeps_the_smaller_error_of_two_frames() -> None:
    now = np.array([1.0, 50.0, 2.0, np.nan] + [1.0] * 17)
    before = np.array([1.5, 1.0, 30.0, 4.0] + [np.nan] * 17)
    # keypoint 1: an outlier this frame only; 2: off on the last frame only; 4..20: not seen before
    expected = np.mean([1.0, 1.0, 2.0] + [1.0] * 17)
    assert persistent_residual(now, before) == pytest.approx(expected)
    assert np.isnan(persistent_residual(np.full(21, np.nan), before))


def test_keypoint_errors_are_nan_where_hidden() -> None:
    z = np.zeros((21, 2))
    conf = np.ones(21)
    conf[5] = 0.0
    e = keypoint_errors(np.full((21, 2), [3.0, 4.0]), Observation(z, conf))
    assert np.isnan(e[5]) and np.allclose(np.delete(e, 5), 5.0)


def test_widened_responsibility_is_the_mixture_at_the_wider_scale() -> None:
    r = np.array([[3.0, 4.0], [20.0, -15.0], [0.0, 0.0]])
    widen = np.array([1.0, 2.5, 4.0])
    expected = [responsibilities(r[j:j + 1], 0.9, 5.0 * widen[j], AREA)[0] for j in range(3)]
    assert np.allclose(responsibilities(r, 0.9, 5.0, AREA, widen), expected, rtol=1e-12, atol=0.0)


def test_a_keypoint_back_after_k_unseen_frames_is_judged_at_tau_sqrt_1_plus_gk() -> None:
    """A fingertip hidden for 15 frames reappears 30 px from where the estimate left it: against the estimate at
    the plain scale it is an outlier; at the scale widened by sqrt(1 + g k) (module docstring) it is kept."""
    rng = np.random.default_rng(5)
    predicted = _hand(rng)
    noise = rng.normal(0.0, 0.5, size=(17, 21, 2))
    hidden = np.ones(21)
    hidden[8] = 0.0
    far = predicted + noise[16]
    far[8] += [18.0, 24.0]  # 30 px
    gammas = {}
    for g in (0.0, 1.0):
        gate = KeypointGate(AREA, GateSettings(unseen_growth=g))
        gate.gate(Observation(predicted + noise[0], np.ones(21)), predicted)
        for t in range(1, 16):
            gate.gate(Observation(predicted + noise[t], hidden), predicted)
        w, tau = gate.w_, gate.tau_
        gate.gate(Observation(far, np.ones(21)), predicted)
        # by hand: keypoints 0-20 were trusted last frame (their reference is that frame's observation), 8 was
        # unseen for k = 15 frames (its reference is the estimate), s_8 = min(sqrt(1 + 15 g), tau_max / tau)
        reference = predicted + noise[15]
        reference[8] = predicted[8]
        d = far - reference
        r = d - np.median(d, axis=0)
        s = min(np.sqrt(1.0 + 15.0 * g), 25.0 / tau)
        e = float(r[8] @ r[8]) / (s * tau) ** 2
        inlier = w * np.exp(-0.5 * e) / (2.0 * np.pi * (s * tau) ** 2)
        assert gate.gamma_[8] == pytest.approx(inlier / (inlier + (1.0 - w) / AREA), rel=1e-9)
        gammas[g] = gate.gamma_[8]
    assert gammas[0.0] < 0.5 < gammas[1.0]
