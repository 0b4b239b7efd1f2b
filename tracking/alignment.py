"""Key-posture time alignment of action executions (thesis 4.1.3).

Each execution of an action (T_i frames of D finger angles, spanning its start to its
end key posture) is time-warped piecewise linearly so that its key postures (start,
middle, end by default) land on fixed phases, then resampled to ``n_frames`` frames at
phases mu_n = n / (n_frames - 1) (eq. 3.11). Executions without key-posture frames get
them from dynamic time warping against the mean of the aligned executions (rule in
``align_executions``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

DEFAULT_N_FRAMES = 12
"""Frames an aligned execution has (the thesis uses 12)."""
DEFAULT_KEY_PHASES = (0.0, 0.5, 1.0)
"""Phases of the key postures start, middle, end."""
DTW_STEPS_PER_FRAME = 4
"""Template phases per aligned-frame interval that DTW matches against."""


def resample_phases(n_frames: int) -> np.ndarray:
    """Phases of the aligned frames, mu_n = n / (n_frames - 1) (eq. 3.11, 0-based n)."""
    if n_frames < 2:
        raise ValueError(f"n_frames must be at least 2, got {n_frames}")
    return np.linspace(0.0, 1.0, n_frames)


def phase_to_time(
    phases: np.ndarray, key_frames: ArrayLike, key_phases: ArrayLike = DEFAULT_KEY_PHASES
) -> np.ndarray:
    """Frame time (fractional index) of each phase under the piecewise-linear warp."""
    kf, kp = _check_keys(key_frames, key_phases)
    return np.interp(np.asarray(phases, dtype=float), kp, kf)


def frame_phases(
    n_frames: int, key_frames: ArrayLike, key_phases: ArrayLike = DEFAULT_KEY_PHASES
) -> np.ndarray:
    """Phase of each integer frame 0..n_frames-1 under the warp, the inverse of ``phase_to_time``.

    Each key segment is interpolated on its own: with i the last key frame at or before a
    frame t, and t < kf[i + 1], the frame gets
    ``kp[i] + (kp[i + 1] - kp[i]) * (t - kf[i]) / (kf[i + 1] - kf[i])`` (kf = key_frames,
    kp = key_phases).
    Rule for coincident key frames: ``phase_to_time`` maps every phase between the first and
    the last of their key phases to that one frame (``warp`` samples that phase range there),
    so the frame gets the *last* (latest) of them and the phase jumps there; e.g. with the
    middle on the start frame the phase runs key_phases[1] -> key_phases[2], as in training.
    Frames before the first key frame get key_phases[0], after the last key_phases[-1].
    Hence ``phase_to_time(frame_phases(n, kf, kp), kf, kp)[t] == t`` (to rounding) for every
    frame kf[0] <= t <= kf[-1].
    """
    kf, kp = _check_keys(key_frames, key_phases)
    t = np.arange(n_frames, dtype=float)
    i = np.searchsorted(kf, t, side="right") - 1  # last key frame <= t; -1 before the first
    phases = np.where(i < 0, kp[0], kp[-1])
    inner = (i >= 0) & (i < len(kf) - 1)  # hence kf[i] <= t < kf[i + 1]: a segment of positive length
    lo = i[inner]
    # in this order of operations the (0, 0.5, 1) labels are exact multiples like 0.5 * t / middle
    phases[inner] = kp[lo] + (kp[lo + 1] - kp[lo]) * (t[inner] - kf[lo]) / (kf[lo + 1] - kf[lo])
    return phases


def warp(
    angles: np.ndarray,
    key_frames: ArrayLike,
    n_frames: int = DEFAULT_N_FRAMES,
    key_phases: ArrayLike = DEFAULT_KEY_PHASES,
) -> np.ndarray:
    """Time-warp one execution (T, D) so its key postures sit at ``key_phases``; (n_frames, D).

    Output frame n shows the execution at time phase_to_time(mu_n), linearly interpolated
    between the neighbouring input frames. Key frames may be fractional.
    """
    angles = _check_angles(angles)
    T = angles.shape[0]
    kf, _ = _check_keys(key_frames, key_phases)
    if kf[0] < 0 or kf[-1] > T - 1:
        raise ValueError(f"key frames {kf.tolist()} outside the execution's frames 0..{T - 1}")
    times = phase_to_time(resample_phases(n_frames), key_frames, key_phases)
    return interpolate_frames(angles, times)


def interpolate_frames(angles: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Linear interpolation of (T, D) frames at fractional times (clipped to 0..T-1)."""
    T = angles.shape[0]
    times = np.clip(np.asarray(times, dtype=float), 0.0, T - 1)
    k = np.minimum(np.floor(times).astype(int), max(T - 2, 0))
    t = (times - k)[:, None]
    if T == 1:
        return np.repeat(angles, len(times), axis=0)
    return (1.0 - t) * angles[k] + t * angles[k + 1]


def dtw_phases(angles: np.ndarray, template: np.ndarray, *, open_ends: bool = False) -> np.ndarray:
    """Phase of each frame of ``angles`` (T, D) by dynamic time warping against ``template``.

    ``template`` (n, D) samples a motion at phases linspace(0, 1, n). Cost: squared
    Euclidean distance; steps (1, 0), (0, 1), (1, 1). With ``open_ends=False`` the first
    frame matches phase 0 and the last phase 1 (a complete execution); with ``True`` the
    path may start and end at any phase (a part of an execution). Each frame's phase is
    the mean of the template phases matched to it; the result never decreases.
    """
    angles = _check_angles(angles)
    template = np.asarray(template, dtype=float)
    if template.ndim != 2 or template.shape[1] != angles.shape[1] or template.shape[0] < 2:
        raise ValueError(f"template must be (n >= 2, {angles.shape[1]}), got {template.shape}")
    cost = np.sum((angles[:, None, :] - template[None, :, :]) ** 2, axis=2)
    T, n = cost.shape
    D = np.empty((T, n))
    first = cost[0].copy() if open_ends else np.cumsum(cost[0])
    D[0] = first
    for i in range(1, T):
        prev = D[i - 1]
        base = cost[i].copy()
        base[0] += prev[0]
        base[1:] += np.minimum(prev[1:], prev[:-1])
        # horizontal steps: D[i, j] = min_k<=j base[k] + sum_{l=k+1..j} cost[i, l]
        csum = np.cumsum(cost[i])
        D[i] = np.minimum.accumulate(base - csum) + csum
    j = int(np.argmin(D[-1])) if open_ends else n - 1
    phase_sum = np.zeros(T)
    phase_cnt = np.zeros(T)
    grid = np.linspace(0.0, 1.0, n)
    i = T - 1
    while True:
        phase_sum[i] += grid[j]
        phase_cnt[i] += 1
        if i == 0 and (open_ends or j == 0):
            break
        if i == 0:
            j -= 1
            continue
        if j == 0:
            i -= 1
            continue
        moves = (D[i - 1, j - 1], D[i - 1, j], D[i, j - 1])
        m = int(np.argmin(moves))
        if m == 0:
            i, j = i - 1, j - 1
        elif m == 1:
            i -= 1
        else:
            j -= 1
    return np.maximum.accumulate(phase_sum / phase_cnt)


def dtw_key_frames(
    angles: np.ndarray,
    template: np.ndarray,
    key_phases: ArrayLike = DEFAULT_KEY_PHASES,
) -> np.ndarray:
    """Key-posture frames (fractional) of a complete execution from DTW against ``template``.

    The first and last key postures are the execution's first and last frames; an inner
    key phase p falls at the frame time where the DTW phase (``dtw_phases``) reaches p,
    linearly interpolated between frames.
    """
    angles = _check_angles(angles)
    _, kp = _check_keys(np.linspace(0.0, 1.0, np.size(key_phases)), key_phases)
    T = angles.shape[0]
    phases = dtw_phases(angles, template)
    phases[0], phases[-1] = kp[0], kp[-1]
    # make the phase strictly increasing so it can be inverted, without moving it visibly
    phases = phases + np.arange(T) * 1e-9
    kf = np.interp(kp, phases, np.arange(T, dtype=float))
    kf[0], kf[-1] = 0.0, T - 1.0
    return np.maximum.accumulate(kf)


@dataclass(frozen=True)
class AlignmentResult:
    """Aligned executions of one action."""

    aligned: np.ndarray
    """(N, n_frames, D) resampled executions."""
    key_frames: np.ndarray
    """(N, K) key-posture frames used (given or estimated), relative to each execution's start."""
    estimated: np.ndarray
    """(N,) bool: True where the key frames were estimated by DTW."""
    n_iter: int
    """Template refinements run (0 when every execution had key frames)."""


def align_executions(
    executions: Sequence[np.ndarray],
    key_frames: Sequence[ArrayLike | None] | None = None,
    *,
    n_frames: int = DEFAULT_N_FRAMES,
    key_phases: ArrayLike = DEFAULT_KEY_PHASES,
    max_iter: int = 10,
) -> AlignmentResult:
    """Align executions (each (T_i, D), from start to end key posture) to ``n_frames`` frames.

    Executions with key frames are warped by them (``warp``). The others get key frames
    by this rule. The template is the mean of the executions that have key frames,
    warped by them to a dense phase grid (``DTW_STEPS_PER_FRAME`` phases per aligned-frame
    interval); each unannotated execution gets the key frames that DTW against the
    template gives (``dtw_key_frames``), once. When no execution has key frames, the
    template is the mean of all executions warped uniformly in time (key postures at
    key_phases * (T_i - 1)) and the rule is iterated: DTW key frames, template from all
    executions warped by them, until no key frame moves by more than 1e-6 frames or
    ``max_iter`` rounds. Annotated executions alone define the template when there are
    any, because re-averaging estimated ones into it lets DTW drift (measured: the
    middle moved 2-3 frames over 10 rounds).
    """
    if len(executions) == 0:
        raise ValueError("no executions to align")
    execs = [_check_angles(e) for e in executions]
    D = execs[0].shape[1]
    if any(e.shape[1] != D for e in execs):
        raise ValueError("executions have different numbers of angles")
    keys: list[ArrayLike | None] = list(key_frames) if key_frames is not None else [None] * len(execs)
    if len(keys) != len(execs):
        raise ValueError(f"{len(keys)} key-frame entries for {len(execs)} executions")
    kp = np.asarray(key_phases, dtype=float)
    resample_phases(n_frames)
    estimated = np.array([k is None for k in keys])
    kf = np.empty((len(execs), len(kp)))
    for i, (e, k) in enumerate(zip(execs, keys)):
        kf[i] = np.asarray(k, dtype=float) if k is not None else kp * (e.shape[0] - 1)
    n_iter = 0
    if estimated.any():
        n_dense = DTW_STEPS_PER_FRAME * (n_frames - 1) + 1
        reference = ~estimated if (~estimated).any() else estimated
        rounds = 1 if (~estimated).any() else max_iter
        for n_iter in range(1, rounds + 1):  # noqa: B007 (the count is read after the loop)
            template = np.mean([warp(execs[i], kf[i], n_dense, kp) for i in np.flatnonzero(reference)], axis=0)
            moved = 0.0
            for i in np.flatnonzero(estimated).tolist():
                new = dtw_key_frames(execs[i], template, kp)
                moved = max(moved, float(np.max(np.abs(new - kf[i]))))
                kf[i] = new
            if moved <= 1e-6:
                break
    aligned = np.stack([warp(e, kf[i], n_frames, kp) for i, e in enumerate(execs)])
    return AlignmentResult(aligned=aligned, key_frames=kf, estimated=estimated, n_iter=n_iter)


def _check_keys(key_frames: ArrayLike, key_phases: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    kf = np.asarray(key_frames, dtype=float).ravel()
    kp = np.asarray(key_phases, dtype=float).ravel()
    if len(kp) < 2 or np.any(np.diff(kp) <= 0) or kp[0] < 0.0 or kp[-1] > 1.0:
        raise ValueError(f"key phases must increase strictly inside [0, 1], got {kp.tolist()}")
    if len(kf) != len(kp):
        raise ValueError(f"{len(kf)} key frames for {len(kp)} key phases")
    if not np.all(np.isfinite(kf)) or np.any(np.diff(kf) < 0):
        raise ValueError(f"key frames must be finite and non-decreasing, got {kf.tolist()}")
    return kf, kp


def _check_angles(angles: np.ndarray) -> np.ndarray:
    angles = np.asarray(angles, dtype=float)
    if angles.ndim != 2 or angles.shape[0] < 1:
        raise ValueError(f"an execution must be (T >= 1, D) angles, got shape {angles.shape}")
    if not np.all(np.isfinite(angles)):
        raise ValueError("execution contains NaN or infinite angles")
    return angles
