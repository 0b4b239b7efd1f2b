"""Keypoint likelihood and a batched fit of the hand model to one frame's 2D keypoints.

``log_likelihood`` is the robust, confidence-weighted observation model every tracker shares:

    log p(z | x) = -sum_j c_j rho(|u_j(x) - z_j|^2 / s^2),   rho(e) = log(1 + e)   (Cauchy)

over the visible keypoints j (confidence c_j > 0), u_j(x) the projection of the model's
joint j at pose x and s the pixel scale (``sigma_px``). The Cauchy rho grows only
logarithmically, so a detector's outlier (a keypoint on the wrong finger) costs a bounded
amount instead of dragging the fit.

``fit_keypoints`` minimises the same robust cost (by iteratively reweighted, damped
Gauss-Newton on the 26-DoF local increment of ``hand_model.apply_increment``, batched over
starts, angles kept within the joint limits) plus a weak Gaussian pull of the angles to
given values, which keeps hidden fingers where they were. ``initial_pose`` starts a tracker
from the first observation alone: several palm orientations at the depth the hand's pixel
size implies, each fitted, the best kept.
"""

from __future__ import annotations

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    N_INCREMENT,
    POSE_LOWER,
    POSE_UPPER,
    HandShape,
    apply_increment,
    forward_kinematics,
    neutral_pose,
    project_keypoints,
    projected_jacobian_local,
)
from handreplay.tracking.rotations import quat_multiply, rotvec_to_quat
from handreplay.tracking.tracker import Observation

DEFAULT_SIGMA_PX = 4.0
"""Pixel scale s of the robust likelihood: about twice a good detector's keypoint noise."""
MIN_START_KEYPOINTS = 4
"""Visible keypoints a tracker needs to start (``initial_pose``): fewer leave the pose undetermined."""
MIN_DEPTH = 0.05
"""Nearest palm depth (m) a fit may reach: the mirror image through the camera centre,
(x, y, z) -> (-x, -y, -z), projects to the same pixels, and a long step can land on it."""
_PALM = np.array([0, 5, 9, 13, 17])


def log_likelihood(keypoints: np.ndarray, observation: Observation, sigma_px: float = DEFAULT_SIGMA_PX) -> np.ndarray:
    """Robust log-likelihood (..., ) of predicted keypoints (..., 21, 2) given ``observation``."""
    d = keypoints - observation.keypoints
    e = np.einsum("...jk,...jk->...j", d, d) / (sigma_px * sigma_px)
    return -np.log1p(e) @ observation.confidence


def _robust(d: np.ndarray, conf: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Cost sum_j c_j log(1 + e_j) (N,) and IRLS weights c_j / (1 + e_j) (N, 21) of residuals (N, 21, 2)."""
    e = np.einsum("njk,njk->nj", d, d) / (sigma_px * sigma_px)
    return np.log1p(e) @ conf, conf / (1.0 + e)


def fit_keypoints(
    poses: np.ndarray,
    observation: Observation,
    camera: Camera,
    shape: HandShape,
    *,
    sigma_px: float = DEFAULT_SIGMA_PX,
    angle_prior: np.ndarray | None = None,
    angle_sigma: float = 0.5,
    fixed_angles: bool = False,
    n_iter: int = 20,
) -> tuple[np.ndarray, np.ndarray]:
    """Fit poses (N, 27) to one observation; returns (poses (N, 27), robust cost (N,)).

    Objective per start: ``sum_j c_j log(1 + |u_j - z_j|^2 / s^2) + |theta - prior|^2 / (2 angle_sigma^2)``
    with ``prior`` the starting angles unless ``angle_prior`` (20,) is given; the returned cost is
    the keypoint part. ``fixed_angles`` fits the global pose only (6 DoF).
    """
    x = np.array(np.atleast_2d(poses), dtype=float)
    n = x.shape[0]
    prior = x[:, 7:].copy() if angle_prior is None else np.broadcast_to(angle_prior, (n, 20)).copy()
    conf = observation.confidence
    z = observation.keypoints
    n_dof = 6 if fixed_angles else N_INCREMENT
    w_prior = 1.0 / (angle_sigma * angle_sigma)

    def total(xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        data, _ = _robust(project_keypoints(xs, camera, shape) - z, conf, sigma_px)
        da = xs[:, 7:] - prior
        return data, data + (0.0 if fixed_angles else 0.5 * w_prior * np.sum(da * da, axis=1))

    data_cost, cost = total(x)
    lam = np.full(n, 1e-2)
    eye = np.eye(n_dof)
    for _ in range(n_iter):
        uv, J = projected_jacobian_local(x, camera, shape)
        J = J.reshape(n, 42, N_INCREMENT)[:, :, :n_dof]
        d = uv - z
        _, w = _robust(d, conf, sigma_px)
        # IRLS: d/dr of c log(1 + |r|^2 / s^2) is 2 c r / (s^2 (1 + e)), so the Cauchy cost's
        # Gauss-Newton model weighs each residual by 2 c_j / (s^2 (1 + e_j)).
        ww = 2.0 * np.repeat(w, 2, axis=1) / (sigma_px * sigma_px)
        r = d.reshape(n, 42)
        H = np.einsum("nri,nr,nrj->nij", J, ww, J)
        g = np.einsum("nri,nr,nr->ni", J, ww, r)
        if not fixed_angles:
            H[:, 6:, 6:] += w_prior * np.eye(20)
            g[:, 6:] += w_prior * (x[:, 7:] - prior)
        diag = np.einsum("nii->ni", H)
        A = H + lam[:, None, None] * (eye * (diag[:, :, None] + 1e-9))
        step = -np.linalg.solve(A, g[..., None])[..., 0]
        delta = np.zeros((n, N_INCREMENT))
        delta[:, :n_dof] = step
        trial = np.clip(apply_increment(x, delta), POSE_LOWER, POSE_UPPER)
        trial_data, trial_cost = total(trial)
        better = (trial_cost < cost) & (trial[:, 2] > MIN_DEPTH)
        x[better] = trial[better]
        cost = np.where(better, trial_cost, cost)
        data_cost = np.where(better, trial_data, data_cost)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        if np.all(lam > 1e6):
            break
    return x, data_cost


def _orientation_starts() -> np.ndarray:
    """Unit quaternions (16, 4): palm towards and away from the camera, 8 in-plane rotations each."""
    out = []
    for flip in (0.0, np.pi):
        base = rotvec_to_quat(np.array([0.0, flip, 0.0]))
        for roll in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
            out.append(quat_multiply(rotvec_to_quat(np.array([0.0, 0.0, roll])), base))
    return np.array(out)


_STARTS = _orientation_starts()


def initial_pose(observation: Observation, camera: Camera, shape: HandShape, *,
                 sigma_px: float = DEFAULT_SIGMA_PX, n_iter: int = 30) -> tuple[np.ndarray, float]:
    """A pose (27,) explaining the first observation without any earlier frame; and its robust cost.

    Depth from the hand's pixel size: the median pixel distance of the visible palm keypoints
    to their centroid against the model palm's size at 1 m. Needs at least 4 visible keypoints.
    """
    vis = observation.visible
    if vis.sum() < MIN_START_KEYPOINTS:
        raise ValueError(f"the first observation shows {int(vis.sum())} keypoints; at least "
                         f"{MIN_START_KEYPOINTS} are needed to start")
    rest = forward_kinematics(neutral_pose((0.0, 0.0, 1.0)), shape)
    use = _PALM[vis[_PALM]] if vis[_PALM].sum() >= 3 else np.flatnonzero(vis)
    obs_pts = observation.keypoints[use]
    spread_px = np.median(np.linalg.norm(obs_pts - obs_pts.mean(axis=0), axis=1))
    spread_m = np.median(np.linalg.norm(rest[use, :2] - rest[use, :2].mean(axis=0), axis=1))
    depth = float(np.clip(camera.fx * spread_m / max(spread_px, 1e-6), 0.1, 5.0))
    centre = observation.keypoints[vis].mean(axis=0)
    t = np.array([(centre[0] - camera.cx) * depth / camera.fx, (centre[1] - camera.cy) * depth / camera.fy, depth])
    starts = np.tile(neutral_pose(t), (len(_STARTS), 1))
    starts[:, 3:7] = _STARTS
    starts[:, 7:] = 0.5 * (POSE_LOWER[7:] + POSE_UPPER[7:]).clip(-0.3, 0.3)
    rigid, _ = fit_keypoints(starts, observation, camera, shape, sigma_px=sigma_px, fixed_angles=True, n_iter=n_iter)
    full, cost = fit_keypoints(rigid, observation, camera, shape, sigma_px=sigma_px, n_iter=n_iter)
    best = int(np.argmin(cost))
    return full[best].copy(), float(cost[best])


__all__ = ["DEFAULT_SIGMA_PX", "MIN_DEPTH", "MIN_START_KEYPOINTS", "fit_keypoints", "initial_pose", "log_likelihood"]
