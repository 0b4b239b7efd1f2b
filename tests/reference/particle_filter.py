"""numpy references of the particle filter's kernels (``tracking.kernels.particle`` through ``particle_filter``)."""

from __future__ import annotations

import numpy as np

from handreplay.tracking import hand_model as hm
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    N_INCREMENT,
    HandShape,
    apply_increment,
    project_keypoints,
    projected_jacobian_local,
)
from handreplay.tracking.levenberg_marquardt import levenberg_marquardt
from handreplay.tracking.particle_filter import _ANGLE_HI, _ANGLE_LO, _DIAG, _GAUSS_NEWTON
from handreplay.tracking.pose_prior import pose_difference
from reference import hand_model as ref_hm


def dynamics(x, mid, mu, mu_prev, rate, a, entered, e, shift, sd, sigma_angle, phase_rate, spread, jitter,
             sigma_latent, models, q):
    """The particle filter's dynamics as numpy code (the reference of ``kernels.particle.pf_dynamics``)."""
    n = len(mid)
    free, act = np.flatnonzero(mid == 0), np.flatnonzero(mid > 0)
    cut = n * 6 + free.size * 20
    delta = np.zeros((n, 26))
    delta[:, :6] = e[: n * 6].reshape(n, 6) * sd + shift[mid, :6]
    delta[free, 6:] = e[n * 6 : cut].reshape(free.size, 20) * sigma_angle + shift[0, 6:]
    out = ref_hm.apply_increment(x, delta)
    out[:, 7:] = np.clip(out[:, 7:], hm.POSE_LOWER[7:], hm.POSE_UPPER[7:])
    mu, rate, a = mu.copy(), rate.copy(), a.copy()
    ea = e[cut:].reshape(act.size, 1 + q)
    ent = entered[act]
    r = np.where(ent, phase_rate * np.exp(spread * ea[:, 0] - 0.5 * spread**2), rate[act] * np.exp(jitter * ea[:, 0] - 0.5 * jitter**2))
    rate[act] = r
    mu[act] = np.clip(mu[act] + np.where(ent, 0.0, r) + shift[mid[act], 6], mu_prev[act], 1.0)
    a[act] = np.sqrt(1 - sigma_latent**2) * a[act] + sigma_latent * ea[:, 1:] + shift[mid[act], 7 : 7 + q]
    for i in act:
        m = models[mid[i] - 1]
        out[i, 7:] = m.pose(mu[i], a[i, : m.n_components])
    return out, mu, rate, a


def refine(starts: np.ndarray, camera: Camera, shape: HandShape, vis: np.ndarray, scale: np.ndarray,
           z: np.ndarray, P0: np.ndarray, iterations: int) -> tuple[np.ndarray, ...]:
    """numpy reference of ``ParticleFilter._refine`` (``kernels.particle.pf_refine``): the best iterates (m, 27),
    their objectives (m,), and the data's g = J^T r (m, 26), H = J^T J (m, 26, 26) and |r|^2 (m,) there, solved
    by ``levenberg_marquardt`` in its Gauss-Newton mode."""

    def linearize_all(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        uv, J = projected_jacobian_local(x, camera, shape)
        Jk = scale[None, :, None] * J[:, vis].reshape(len(x), -1, N_INCREMENT)
        r = scale * (uv[:, vis].reshape(len(x), -1) - z)
        return np.matmul(Jk.transpose(0, 2, 1), Jk), np.einsum("mri,mr->mi", Jk, r), np.einsum("mr,mr->m", r, r)

    def squared(x: np.ndarray) -> np.ndarray:
        r = scale * (project_keypoints(x, camera, shape)[:, vis].reshape(len(x), -1) - z)
        return np.einsum("mr,mr->m", r, r)

    def prior(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return np.array([pose_difference(x[i], starts[r]) for i, r in enumerate(rows)])

    def cost(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        d = prior(x, rows)
        return 0.5 * squared(x) + 0.5 * np.sum(P0 * d * d, axis=1)

    def model(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        H, g, _ = linearize_all(x)
        H[:, _DIAG, _DIAG] += P0
        return g + P0 * prior(x, rows), H

    def step(x: np.ndarray, delta: np.ndarray, rows: np.ndarray) -> np.ndarray:
        out = apply_increment(x, delta)
        out[:, 7:] = np.clip(out[:, 7:], _ANGLE_LO, _ANGLE_HI)
        return out

    sol = levenberg_marquardt(starts, cost, model, step, damping=_GAUSS_NEWTON, max_iterations=iterations,
                              monotone=False)
    H, g, rr = linearize_all(sol.x)
    return sol.x, sol.cost, g, H, rr
