"""Rauch-Tung-Striebel smoothing of the pose filter (``tracking.pose_prior.PoseFilter``): replay sees the future.

The forward filter gives, per frame t, the prediction (p-_t, P-_t), made from the posterior
(p_{t-1}, P_{t-1}) with the transition Jacobian F_t (``FilterStep.transition``), and the
posterior (p_t, P_t). Poses are nominal states on R^3 x SO(3) x R^20 with covariances over
the error (increment) about them, as in the filter (``pose_prior`` docstring; x (+) d is
``apply_increment``, y (-) x is ``pose_difference``; under constant velocity the state also
carries the velocity v, additively). The backward pass (Rauch, Tung & Striebel 1965;
Saerkkae 2013, "Bayesian Filtering and Smoothing", eqs. 8.2-8.3, in error-state form):

    G_t   = P_t F_{t+1}^T (P-_{t+1})^-1
    d_t   = G_t (x^s_{t+1} (-) p-_{t+1})
    x^s_t = p_t (+) d_t,                      x^s_T = p_T
    P^s_t = P_t + G_t (P^s_{t+1} - P-_{t+1}) G_t^T

Under ``motion="fit"`` the state holds the angles only: the global pose of x^s_t is the
filter's (the fit's), the angles are smoothed. Angles are clipped to the joint limits after
each step, as the filter clips its posterior.

Where the filter restarted (``FilterStep.restart``: a track relocated after a loss or a new
hand shape), the recursion starts over: the frames before are smoothed up to that point only.

Fixed-interval smoothing runs the recursion from the last frame to the first
(``rts_step`` over the stored steps, in reverse; ``replay`` keeps the steps on disk so that
memory stays flat in the sequence's length). Fixed-lag smoothing (``FixedLagSmoother``)
estimates frame t from frames up to t + N: at each new frame it runs the recursion over the
last N + 1 steps, held in a ring buffer, and emits frame t - N; at the end it emits the last
N frames from one pass over the buffer. With N = 0 it returns the filter's posteriors, and
for any N the estimate of t equals the fixed-interval smoother of frames 0..t + N at t.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from handreplay.tracking.hand_model import N_INCREMENT, POSE_LOWER, POSE_UPPER, apply_increment
from handreplay.tracking.pose_prior import N_GLOBAL, FilterStep, pose_difference

_LOWER = POSE_LOWER[7:]
_UPPER = POSE_UPPER[7:]


@dataclass(frozen=True)
class Smoothed:
    """A smoothed state: pose (27,), error covariance, velocity (6,; zeros without one)."""

    pose: np.ndarray
    cov: np.ndarray
    velocity: np.ndarray


def terminal(step: FilterStep) -> Smoothed:
    """x^s_T: the last frame's smoothed state is its filtered one."""
    return Smoothed(step.pose.copy(), step.cov.copy(), step.velocity.copy())


def _error(pose: np.ndarray, velocity: np.ndarray, ref_pose: np.ndarray, ref_velocity: np.ndarray, n: int) -> np.ndarray:
    """The error-state difference (n,) of (pose, velocity) from (ref_pose, ref_velocity) in the filter's coordinates."""
    d = pose_difference(pose, ref_pose)
    if n == N_INCREMENT - N_GLOBAL:  # motion="fit": the angles alone
        return d[N_GLOBAL:]
    if n == N_INCREMENT:
        return d
    return np.concatenate([d, velocity - ref_velocity])


def rts_step(step: FilterStep, following: FilterStep, smoothed_following: Smoothed) -> Smoothed:
    """x^s_t from frame t's filter step, frame t + 1's (its prediction and transition) and x^s_{t+1}."""
    n = step.cov.shape[0]
    Pp = following.predicted_cov
    # G = P_t F^T Pp^-1, from the symmetric solve Pp G^T = F P_t
    G = np.linalg.solve(Pp, following.transition @ step.cov).T
    e = _error(smoothed_following.pose, smoothed_following.velocity, following.predicted_pose,
               following.predicted_velocity, n)
    d = G @ e
    if n == N_INCREMENT - N_GLOBAL:
        pose = step.pose.copy()
        pose[7:] = step.pose[7:] + d
        velocity = step.velocity.copy()
    else:
        pose = apply_increment(step.pose, d[:N_INCREMENT])
        velocity = step.velocity + d[N_INCREMENT:] if n > N_INCREMENT else step.velocity.copy()
    pose[7:] = np.clip(pose[7:], _LOWER, _UPPER)
    cov = step.cov + G @ (smoothed_following.cov - Pp) @ G.T
    return Smoothed(pose, 0.5 * (cov + cov.T), velocity)


def smooth_backward(steps_reversed: Iterable[FilterStep]) -> Iterator[Smoothed]:
    """Fixed-interval smoothing: the filter steps from the last frame to the first in, x^s_t out in that order."""
    following: FilterStep | None = None
    smoothed: Smoothed | None = None
    for step in steps_reversed:
        # a following step that restarted the filter was not predicted from this one: start over here
        fresh = following is None or following.restart
        smoothed = terminal(step) if fresh else rts_step(step, following, smoothed)  # type: ignore[arg-type]
        following = step
        yield smoothed


def smooth_interval(steps: list[FilterStep]) -> list[Smoothed]:
    """Fixed-interval smoothing of steps held in memory, in frame order (tests, short runs)."""
    return list(smooth_backward(reversed(steps)))[::-1]


class FixedLagSmoother:
    """Fixed-lag smoothing with lag N (module docstring): ``push`` a filter step, get frame t - N's estimate.

    Memory: N + 1 filter steps, whatever the sequence's length. Cost: N backward steps a frame.
    """

    def __init__(self, lag: int) -> None:
        if not isinstance(lag, (int, np.integer)) or lag < 0:
            raise ValueError(f"lag must be an integer >= 0, got {lag!r}")
        self.lag = int(lag)
        self._buffer: deque[FilterStep] = deque(maxlen=self.lag + 1)

    def push(self, step: FilterStep) -> Smoothed | None:
        """Add frame t's step; returns frame t - N's smoothed state (None for the first N frames)."""
        self._buffer.append(step)
        if len(self._buffer) <= self.lag:
            return None
        # The backward pass ends at the oldest buffered frame: keep only its result.
        (oldest,) = deque(smooth_backward(reversed(self._buffer)), maxlen=1)
        return oldest

    def flush(self) -> list[Smoothed]:
        """The frames still owed at the end (the last min(N, frames) ones), in frame order."""
        out = list(smooth_backward(reversed(self._buffer)))[::-1]
        owed = out[1:] if len(self._buffer) == self.lag + 1 else out
        self._buffer.clear()
        return owed


__all__ = ["FixedLagSmoother", "Smoothed", "rts_step", "smooth_backward", "smooth_interval", "terminal"]
