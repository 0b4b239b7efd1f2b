"""Key-posture alignment (thesis 4.1.3) and DTW key-posture estimation."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.tracking.alignment import (
    align_executions,
    dtw_key_frames,
    dtw_phases,
    frame_phases,
    interpolate_frames,
    phase_to_time,
    resample_phases,
    warp,
)

D = 20


def _motion(phase: np.ndarray, seed: int = 0) -> np.ndarray:
    """A distinctive smooth motion: angles rise to a peak at phase 0.5 and fall, plus a drift."""
    rng = np.random.default_rng(seed)
    amp, drift = rng.uniform(0.5, 1.5, D), rng.uniform(-0.5, 0.5, D)
    phase = np.asarray(phase, dtype=float)[:, None]
    return amp * np.sin(np.pi * phase) + drift * phase


def _execution(T: int, middle: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An execution of ``_motion`` with its middle key posture at frame ``middle``; and its true phases."""
    phases = frame_phases(T, (0, middle, T - 1))
    return _motion(phases, seed), phases


def test_warp_puts_key_postures_on_their_phases() -> None:
    rng = np.random.default_rng(1)
    X = rng.normal(size=(31, D))
    out = warp(X, (0, 9, 30), n_frames=13)  # phase 0.5 is output frame 6
    assert out.shape == (13, D)
    assert np.array_equal(out[0], X[0]) and np.array_equal(out[-1], X[30])
    assert np.allclose(out[6], X[9])


def test_warp_known_answer_for_motion_linear_in_phase() -> None:
    # angles linear in phase, phase piecewise linear in time: resampling is exact
    A, B = np.random.default_rng(2).normal(size=(2, D))
    T, middle = 40, 11
    phases = frame_phases(T, (0, middle, T - 1))
    X = A + np.outer(phases, B)
    out = warp(X, (0, middle, T - 1), n_frames=12)
    assert np.allclose(out, A + np.outer(resample_phases(12), B), atol=1e-12)


def test_frame_phases_inverts_phase_to_time() -> None:
    kf = (2.0, 7.0, 20.0, 30.0)
    kp = (0.0, 0.3, 0.8, 1.0)
    mu = np.linspace(0, 1, 57)
    t = phase_to_time(mu, kf, kp)
    assert np.allclose(np.interp(t, np.arange(40), frame_phases(40, kf, kp)), mu)
    ph = frame_phases(40, kf, kp)
    assert ph[0] == 0.0 and ph[-1] == 1.0 and np.all(np.diff(ph) >= 0)


def _random_keys(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """2-5 key phases in [0, 1] and non-decreasing key frames (quarter frames), often coinciding."""
    K = int(rng.integers(2, 6))
    kp = np.sort(rng.choice(np.linspace(0.0, 1.0, 21), K, replace=False))
    if rng.random() < 0.5:
        kp[0], kp[-1] = 0.0, 1.0
    steps = rng.choice([0.0, 0.0, 0.25, 1.0, 3.0, 5.5], K - 1)
    kf = rng.choice([0.0, 1.0, 2.5]) + np.concatenate([[0.0], np.cumsum(steps)])
    return kf, kp


def test_frame_phases_round_trips_phase_to_time_with_coincident_key_frames() -> None:
    rng = np.random.default_rng(11)
    n_coincident = 0
    for _ in range(400):
        kf, kp = _random_keys(rng)
        n = int(np.ceil(kf[-1])) + int(rng.integers(1, 4))
        t = np.arange(n, dtype=float)
        ph = frame_phases(n, kf, kp)
        inside = (t >= kf[0]) & (t <= kf[-1])
        assert np.allclose(phase_to_time(ph[inside], kf, kp), t[inside], rtol=0, atol=1e-9)
        assert np.all(ph[t < kf[0]] == kp[0]) and np.all(ph[t > kf[-1]] == kp[-1])
        assert np.all(np.diff(ph) >= 0)
        # Rule: a frame gets the latest phase phase_to_time maps to it, so on coincident key
        # frames the last of their key phases, and any later phase lies after the frame.
        for f in np.unique(kf[kf == np.round(kf)]):
            assert ph[int(f)] == kp[kf == f].max()
            n_coincident += int(np.sum(kf == f) > 1)
        later = inside & (ph < kp[-1])
        assert np.all(phase_to_time(ph[later] + 1e-6, kf, kp) > t[later])
    assert n_coincident > 100


def test_frame_phases_known_answers_with_coincident_key_frames() -> None:
    # middle == end: segment 0..4 runs 0 -> 0.5, frame 4 takes the later phase 1 (warp puts
    # phases 0.5..1 on frame 4, and phase 0.25 on frame 2)
    assert np.array_equal(frame_phases(7, [0, 4, 4]), [0, 0.125, 0.25, 0.375, 1, 1, 1])
    assert phase_to_time([0.25], [0, 4, 4])[0] == 2.0
    # middle == start: warp puts phases 0..0.5 on frame 0, so the phase runs 0.5 -> 1
    assert np.array_equal(frame_phases(5, [0, 0, 4]), [0.5, 0.625, 0.75, 0.875, 1])
    X = np.arange(5.0)[:, None]
    assert np.allclose(warp(X, [0, 0, 4], n_frames=5)[:, 0], phase_to_time(resample_phases(5), [0, 0, 4]))
    assert np.array_equal(frame_phases(4, [1, 1, 1]), [0, 1, 1, 1])


def test_general_key_postures_and_fractional_frames() -> None:
    A, B = np.random.default_rng(3).normal(size=(2, D))
    kf, kp = (0.0, 4.25, 13.5, 19.0), (0.0, 0.25, 0.75, 1.0)
    phases = frame_phases(20, kf, kp)
    X = A + np.outer(phases, B)
    # linear in time within each key interval except at fractional key frames: compare
    # at the output phases whose times are integer-bracketed inside one interval
    out = warp(X, kf, n_frames=5, key_phases=kp)
    assert np.allclose(out[[0, 4]], X[[0, 19]])
    assert np.allclose(out[2], A + 0.5 * B, atol=0.05)


def test_interpolate_frames_clips_and_interpolates() -> None:
    X = np.arange(10.0).reshape(5, 2)
    out = interpolate_frames(X, np.array([-1.0, 0.5, 4.0, 7.0]))
    assert np.allclose(out, [[0, 1], [1, 2], [8, 9], [8, 9]])


def test_dtw_phases_recover_known_warp() -> None:
    X, true = _execution(50, 14)
    template = _motion(np.linspace(0, 1, 45))
    est = dtw_phases(X, template)
    assert est[0] == 0.0 and est[-1] == 1.0 and np.all(np.diff(est) >= 0)
    assert np.max(np.abs(est - true)) < 0.04


def test_dtw_open_ends_finds_a_partial_execution() -> None:
    X, true = _execution(50, 30)
    template = _motion(np.linspace(0, 1, 89))
    part = X[10:35]
    est = dtw_phases(part, template, open_ends=True)
    assert np.max(np.abs(est - true[10:35])) < 0.03
    closed = dtw_phases(part, template)  # forced to span phases 0..1: wrong for a part
    assert np.max(np.abs(closed - true[10:35])) > 0.15


def test_dtw_key_frames_find_the_middle() -> None:
    X, _ = _execution(60, 20)
    kf = dtw_key_frames(X, _motion(np.linspace(0, 1, 45)))
    assert kf[0] == 0.0 and kf[2] == 59.0
    assert abs(kf[1] - 20) < 1.0


def test_align_executions_estimates_missing_key_frames() -> None:
    rng = np.random.default_rng(4)
    execs, keys, true_mid = [], [], []
    for i in range(12):
        T = int(rng.integers(25, 70))
        mid = int(rng.integers(int(0.3 * T), int(0.7 * T)))
        X, _ = _execution(T, mid)
        execs.append(X + 0.01 * rng.normal(size=X.shape))
        keys.append((0, mid, T - 1) if i < 4 else None)
        true_mid.append(mid)
    res = align_executions(execs, keys, n_frames=12)
    assert res.aligned.shape == (12, 12, D)
    assert np.array_equal(res.estimated, [False] * 4 + [True] * 8)
    assert np.array_equal(res.key_frames[:4, 1], true_mid[:4])
    assert np.max(np.abs(res.key_frames[4:, 1] - np.array(true_mid[4:]))) < 1.5
    # aligned executions agree with the motion at the resampled phases
    assert np.max(np.abs(res.aligned - _motion(resample_phases(12)))) < 0.06
    # without any key frames the phase convention is the data's own (the first template
    # is the mean of uniform warps), but the executions still end up mutually aligned
    res2 = align_executions(execs, None, n_frames=12)
    assert res2.estimated.all() and res2.n_iter >= 2
    uniform = align_executions(execs, [(0, (len(e) - 1) / 2, len(e) - 1) for e in execs])
    assert res2.aligned.std(axis=0).mean() < 0.25 * uniform.aligned.std(axis=0).mean()


def test_uniform_execution_without_key_frames_stays_uniform() -> None:
    X, _ = _execution(41, 20)
    res = align_executions([X, X], [None, None], n_frames=12)
    assert np.allclose(res.key_frames, [[0, 20, 40], [0, 20, 40]], atol=0.6)


@pytest.mark.parametrize(
    "call",
    [
        lambda: warp(np.zeros((10, D)), (0, 5, 12)),  # outside the execution
        lambda: warp(np.zeros((10, D)), (0, 6, 5)),  # decreasing
        lambda: warp(np.zeros((10, D)), (0, 9)),  # wrong count
        lambda: warp(np.zeros((10, D)), (0, 5, 9), key_phases=(0, 0.5, 0.5)),
        lambda: warp(np.full((10, D), np.nan), (0, 5, 9)),
        lambda: warp(np.zeros((10, D)), (0, 5, 9), n_frames=1),
        lambda: align_executions([]),
        lambda: align_executions([np.zeros((10, D)), np.zeros((10, 3))]),
    ],
)
def test_invalid_input_raises(call) -> None:
    with pytest.raises(ValueError):
        call()
