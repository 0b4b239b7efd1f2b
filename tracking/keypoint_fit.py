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

from handreplay.tracking import kernels
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    N_INCREMENT,
    POSE_LOWER,
    POSE_UPPER,
    HandShape,
    apply_increment,
    camera_array,
    forward_kinematics,
    kernel_array,
    neutral_pose,
    project_keypoints,
    projected_jacobian_local,
)
from handreplay.tracking.levenberg_marquardt import Damping, cauchy_weights, levenberg_marquardt, normal_equations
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
    uv = np.asarray(keypoints, dtype=float)
    flat = kernel_array(uv.reshape(-1, 21, 2))
    e = np.empty(flat.shape[:2])
    cost = kernels.likelihood.keypoint_errors(flat, observation.keypoints, observation.confidence, 1.0 / (sigma_px * sigma_px), e)
    return -cost.reshape(uv.shape[:-2])


def pose_log_likelihood(poses: np.ndarray, observation: Observation, camera: Camera, shape: HandShape,
                        sigma_px: float = DEFAULT_SIGMA_PX) -> np.ndarray:
    """``log_likelihood(project_keypoints(poses, camera, shape), observation)`` (N,) of poses (N, 27) in one
    compiled pass (no (N, 21, 2) array of pixels)."""
    kin = shape._kin
    flat = kernel_array(np.asarray(poses, dtype=float).reshape(-1, 27))
    return kernels.likelihood.project_log_likelihood(flat, kin.E, kin.L, kin.T, kin.has_tilt, camera_array(camera),
                                                     observation.keypoints, observation.confidence, 1.0 / (sigma_px * sigma_px))


def _robust(uv: np.ndarray, observation: Observation, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Cost sum_j c_j log(1 + e_j) (N,) and scaled squared errors e_j = |uv_j - z_j|^2 / s^2 (N, 21) of pixels (N, 21, 2)."""
    e = np.empty(uv.shape[:2])
    cost = kernels.likelihood.keypoint_errors(uv, observation.keypoints, observation.confidence, 1.0 / (sigma_px * sigma_px), e)
    return cost, e


#: Damping of the keypoint fit (x 0.3 after a success, x 10 after a failure): all starts run until
#: every one's damping exceeds 1e6, i.e. no step of any helps.
_DAMPING = Damping(initial=1e-2, decrease=0.3, increase=10.0, maximum=1e6)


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
    the keypoint part. ``fixed_angles`` fits the global pose only (6 DoF). Solved by
    ``levenberg_marquardt`` with the Cauchy loss's IRLS weights; a step may not bring the palm
    nearer than ``MIN_DEPTH``.
    """
    x = np.array(np.atleast_2d(poses), dtype=float)
    n = x.shape[0]
    prior = x[:, 7:].copy() if angle_prior is None else np.broadcast_to(angle_prior, (n, 20)).copy()
    conf = observation.confidence
    z = observation.keypoints
    n_dof = 6 if fixed_angles else N_INCREMENT
    w_prior = 0.0 if fixed_angles else 1.0 / (angle_sigma * angle_sigma)

    def cost(xs: np.ndarray, rows: np.ndarray) -> np.ndarray:
        data, _ = _robust(project_keypoints(xs, camera, shape), observation, sigma_px)
        da = xs[:, 7:] - prior[rows]
        return data + 0.5 * w_prior * np.sum(da * da, axis=1)

    def model(xs: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv, J = projected_jacobian_local(xs, camera, shape)
        _, e = _robust(uv, observation, sigma_px)
        # IRLS: d/dr of c log(1 + |r|^2 / s^2) is 2 c r / (s^2 (1 + e)).
        g, H = normal_equations(J[..., :n_dof], uv - z, cauchy_weights(e, conf, sigma_px))
        if not fixed_angles:
            H[:, 6:, 6:] += w_prior * np.eye(20)
            g[:, 6:] += w_prior * (xs[:, 7:] - prior[rows])
        return g, H

    def step(xs: np.ndarray, delta: np.ndarray, rows: np.ndarray) -> np.ndarray:
        full = np.zeros((xs.shape[0], N_INCREMENT))
        full[:, :n_dof] = delta
        return np.clip(apply_increment(xs, full), POSE_LOWER, POSE_UPPER)

    def in_front(xs: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return xs[:, 2] > MIN_DEPTH

    fitted = levenberg_marquardt(x, cost, model, step, damping=_DAMPING, max_iterations=n_iter, accept=in_front,
                                 freeze=False).x
    data, _ = _robust(project_keypoints(fitted, camera, shape), observation, sigma_px)
    return fitted, data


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


__all__ = ["DEFAULT_SIGMA_PX", "MIN_DEPTH", "MIN_START_KEYPOINTS", "fit_keypoints", "initial_pose", "log_likelihood",
           "pose_log_likelihood"]
