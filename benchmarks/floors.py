"""The arithmetic floor of a tracker step, measured: the compiled work a step cannot avoid, timed in this run.

A pf step must draw its noise, move every particle (``apply_increment``), weigh every particle
(FK + projection + likelihood) and take the mean shift (projected Jacobians of the model means
and their Gauss-Newton solves, plus the estimate's refinement); an lm step must linearise the
free fit at each of its iterations and solve it, and solve the action fits. Timing exactly those
calls here, on this machine and at this load, gives the speed no implementation of the same
method could beat without doing less arithmetic: the benchmarks print each tracker's speed as a
ratio to it. (Python overhead between the calls is what a fused step removes; the floor has none.)
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape, apply_increment, projected_jacobian_local
from handreplay.tracking.keypoint_fit import pose_log_likelihood
from handreplay.tracking.tracker import Observation


def _best_us(fn: Callable[[], object], repeats: int = 200) -> float:
    fn()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e6


def _poses(pose: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    delta = rng.normal(scale=0.02, size=(n, 26))
    return apply_increment(np.broadcast_to(pose, (n, 27)), delta)


def pf_step_floor_us(camera: Camera, shape: HandShape, pose: np.ndarray, observation: Observation, n_particles: int,
                     n_models: int, gauss_newton_steps: int = 2) -> dict[str, float]:
    """Microseconds of each part of a pf step's compiled arithmetic, and their sum (``"total"``)."""
    rng = np.random.default_rng(0)
    x = _poses(pose, n_particles, rng)
    means = x[:n_models]
    delta = rng.normal(size=(n_particles, 26))
    A = np.eye(26) + np.einsum("mij,mkj->mik", rng.normal(size=(n_models, 26, 26)), rng.normal(size=(n_models, 26, 26)))
    b = rng.normal(size=(n_models, 26, 1))
    parts = {
        "draws": _best_us(lambda: rng.standard_normal(n_particles * 26)),
        "dynamics": _best_us(lambda: apply_increment(x, delta)),
        "weights": _best_us(lambda: pose_log_likelihood(x, observation, camera, shape)),
        "mean shift": gauss_newton_steps * (_best_us(lambda: projected_jacobian_local(means, camera, shape))
                                            + _best_us(lambda: np.linalg.solve(A, b))),
    }
    parts["total"] = sum(parts.values())
    return parts


def lm_step_floor_us(camera: Camera, shape: HandShape, pose: np.ndarray, n_actions: int, free_iterations: int = 8,
                     action_iterations: int = 5, n_latent: int = 4) -> dict[str, float]:
    """Microseconds of each part of an lm step's compiled arithmetic, and their sum (``"total"``).

    Free fit: a projected Jacobian of one pose and a 26 x 26 solve per iteration. Action fits
    (linearised at the free optimum, so no kinematics): one batched solve of the actions'
    normal equations (6 global + phase + latent + 20 deviations) per iteration."""
    rng = np.random.default_rng(1)
    one = pose[None]
    A26 = np.eye(26) + (lambda m: m @ m.T)(rng.normal(size=(26, 26)))
    b26 = rng.normal(size=26)
    n = 6 + 1 + n_latent + 20
    Aa = np.eye(n) + np.einsum("mij,mkj->mik", rng.normal(size=(n_actions, n, n)), rng.normal(size=(n_actions, n, n)))
    ba = rng.normal(size=(n_actions, n, 1))
    parts = {
        "free fit": free_iterations * (_best_us(lambda: projected_jacobian_local(one, camera, shape))
                                       + _best_us(lambda: np.linalg.solve(A26, b26))),
        "action fits": action_iterations * _best_us(lambda: np.linalg.solve(Aa, ba)) if n_actions else 0.0,
    }
    parts["total"] = sum(parts.values())
    return parts
