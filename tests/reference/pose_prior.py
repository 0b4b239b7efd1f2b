"""numpy references of the pose filter's kernels (``tracking.kernels.pose_filter`` through ``pose_prior``).

Functions of a ``PoseFilter`` (its state and constants as the compiled methods read them), named
after the method they are the reference of. The references that production runs too (the
update, the transition, the effective parameters) stay in ``pose_prior`` (``reference``'s
package docstring).
"""

from __future__ import annotations

import numpy as np

from handreplay.tracking.hand_model import N_INCREMENT, apply_increment
from handreplay.tracking.pose_prior import N_GLOBAL, PoseFilter, Regime, _sym, pose_difference


def predict(f: PoseFilter, regime: Regime | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``f.predict(regime)`` in numpy (the reference of ``kernels.pose_filter.filter_predict``)."""
    if f._pose is None:
        raise RuntimeError("call start() before step()")
    regime = regime or f.prior.angles.regime()
    A, S = f.prior.angles.transition_numpy(regime.cov)
    theta = f._pose[7:]
    delta = np.zeros(N_INCREMENT)
    delta[N_GLOBAL:] = regime.mean + A @ (theta - f._regime.mean) - theta
    F = np.eye(f.n)
    W = np.zeros((f.n, f.n))
    ia = f._angles
    F[ia, ia] = A
    W[ia, ia] = S
    if f.motion == "random-walk":
        W[:N_GLOBAL, :N_GLOBAL] = f.prior.global_change_cov
    elif f.motion == "constant-velocity":
        delta[:N_GLOBAL] = f._velocity
        F[:N_GLOBAL, N_INCREMENT:] = np.eye(N_GLOBAL)
        W[N_INCREMENT:, N_INCREMENT:] = f.prior.global_accel_cov
    pose = apply_increment(f._pose, delta)
    return pose, _sym(F @ f._cov @ F.T + W), F, f._velocity.copy()


def gate(f: PoseFilter, pose: np.ndarray, at: np.ndarray, H: np.ndarray) -> float:
    """d^T H d of d = pose (-) at (global part 0 under "fit"): the re-linearisation test of ``f.step``
    (the reference of ``kernels.pose_filter.filter_gate``)."""
    d = pose_difference(pose, at)
    if f.motion == "fit":
        d[:N_GLOBAL] = 0.0
    return float(d @ np.asarray(H, dtype=float) @ d)
