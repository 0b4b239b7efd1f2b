"""numpy references of ``tracking.kernels.particle.views_refine`` (the particle filter's refinement over every camera of a rig)."""

from __future__ import annotations

import numpy as np

from handreplay.tracking.hand_model import N_INCREMENT, HandShape, apply_increment, projected_jacobian_local
from handreplay.tracking.particle_filter import _ANGLE_HI, _ANGLE_LO, _GAUSS_NEWTON
from handreplay.tracking.pose_prior import pose_difference
from handreplay.tracking.rig import RigCamera
from handreplay.tracking.views import pose_in_camera, rig_increment_jacobian


def refine_terms(x: np.ndarray, start: np.ndarray, shape: HandShape, cameras: list[RigCamera], vis: list[np.ndarray],
                 scale: list[np.ndarray], z: list[np.ndarray], P0: np.ndarray
                 ) -> tuple[float, np.ndarray, np.ndarray, float]:
    """(cost, g, H, |r|^2) of 1/2 sum_v |r_v|^2 + 1/2 d^T P0 d at pose x (27,), r_v = scale_v (u_v(x) - z_v) each
    view's weighted visible keypoints, d = x (-) start; g, H its gradient and Gauss-Newton Hessian (rig increment)."""
    rows, J = [], []
    for rc, v, s, zv in zip(cameras, vis, scale, z):
        uv, Jv = projected_jacobian_local(pose_in_camera(x, rc)[None], rc.camera, shape)
        rows.append(s * (uv[0][v].ravel() - zv))
        J.append(s[:, None] * rig_increment_jacobian(Jv[0][v].reshape(-1, N_INCREMENT), rc))
    r, Jall = np.concatenate(rows), np.concatenate(J)
    d = pose_difference(x[None], start[None])[0]
    rr = float(r @ r)
    return 0.5 * rr + 0.5 * float(P0 @ (d * d)), Jall.T @ r + P0 * d, Jall.T @ Jall + np.diag(P0), rr


def refine(start: np.ndarray, iterations: int, shape: HandShape, cameras: list[RigCamera], vis: list[np.ndarray],
           scale: list[np.ndarray], z: list[np.ndarray], P0: np.ndarray) -> tuple[float, np.ndarray, np.ndarray,
                                                                                   np.ndarray, float]:
    """``kernels.particle.views_refine`` of one start: (cost, pose, H, g, |r|^2), H and g the data terms at the best."""
    x, best = start.copy(), start.copy()
    f = best_f = refine_terms(x, start, shape, cameras, vis, scale, z, P0)[0]
    for _ in range(iterations):
        _, g, H, _ = refine_terms(x, start, shape, cameras, vis, scale, z, P0)
        A = H + _GAUSS_NEWTON.initial * np.diag(np.diag(H) + _GAUSS_NEWTON.shift)
        trial = apply_increment(x, np.linalg.solve(A, -g))
        trial[7:] = np.clip(trial[7:], _ANGLE_LO, _ANGLE_HI)
        ft = refine_terms(trial, start, shape, cameras, vis, scale, z, P0)[0]
        gain, x, f = f - ft, trial, ft
        if ft < best_f:
            best, best_f = trial.copy(), ft
        if gain == 0.0:
            break
    _, g, H, rr = refine_terms(best, best, shape, cameras, vis, scale, z, np.zeros(N_INCREMENT))
    return best_f, best, H, g, rr
