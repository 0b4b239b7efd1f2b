"""One batched Levenberg-Marquardt / Gauss-Newton solver for many small independent problems.

Every fit in the trackers and the recording tools (inverse kinematics of 3D joints, the
robust fit of 2D keypoints, the generator's contact correction) minimises, per problem i
of a batch, a cost E_i(x_i) over a handful of variables, with analytic Jacobians, robust
weights and box bounds. This module is the one solver they share. Each iteration, on the
problems still running (Levenberg 1944, Marquardt 1963; Nocedal & Wright 2006, ch. 10):

    (H + mu D) delta = -g,          D = diag(H) + shift  (Marquardt)   or  I  (Levenberg)

with g and H the gradient and Gauss-Newton Hessian of E at x (``model``), then
x' = step(x, delta) (the problem's retraction: e.g. ``hand_model.apply_increment`` with the
angles clipped to their limits). With ``monotone`` (Levenberg-Marquardt) the trial is kept
only if it lowers E (and passes ``accept``), and the damping mu shrinks by ``decrease``
after a success and grows by ``increase`` after a failure; without it (Gauss-Newton with
fixed damping) every step is taken and the best iterate is returned.

A problem stops when an accepted step lowers E by at most ``ftol`` E (relative), when
E < ``min_cost`` (before it linearises again), or when mu exceeds ``Damping.maximum``
(no step helps any more).

Bounds (``Bounds``): with an active set, variables at a bound whose gradient points out
of the box are frozen for the iteration (their rows and columns of H are dropped), so that
the damped step of the others is not wasted against the bound; the retraction clips. This
reaches a bounded local minimum as ``scipy.optimize.least_squares(method="trf")`` does
(``tests/test_ik.py``).

The Gauss-Newton model of a sum of (robust) squared residuals: for residual blocks r_j
(a keypoint's 2 or a joint's 3 coordinates) with weight c_j and loss rho of the squared
norm, E = sum_j c_j rho(|r_j|^2), the block weights omega_j = 2 c_j rho'(|r_j|^2) make
g = J^T Omega r the exact gradient and H = J^T Omega J the iteratively reweighted
least-squares Hessian (``normal_equations``). Plain least squares, rho(e) = e / 2, has
omega = c; the Cauchy loss rho = log(1 + |r|^2 / s^2) of the keypoint likelihood has
omega = 2 c / (s^2 (1 + |r|^2 / s^2)) (``cauchy_weights``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from handreplay.tracking import kernels


@dataclass(frozen=True)
class Damping:
    """The damping schedule: start ``initial``, times ``decrease`` after an accepted step (not
    below ``minimum``), times ``increase`` after a rejected one; a problem whose damping exceeds
    ``maximum`` has converged. ``marquardt``: scale by diag(H) + ``shift`` (invariant to the
    variables' units), else by the identity (Levenberg; with a tiny fixed damping the step of an
    under-determined problem is its minimum-norm Gauss-Newton step)."""

    initial: float
    decrease: float = 1.0 / 3.0
    increase: float = 8.0
    minimum: float = 0.0
    maximum: float = np.inf
    marquardt: bool = True
    shift: float = 1e-9


@dataclass(frozen=True)
class Bounds:
    """Box bounds on step coordinates ``index`` (k,) of value ``value(x)`` (n, k) within
    ``[lower, upper]`` (k,), kept by an active set (module docstring); ``tol`` decides "at a bound"."""

    index: np.ndarray
    value: Callable[[np.ndarray], np.ndarray]
    lower: np.ndarray
    upper: np.ndarray
    tol: float = 1e-12


@dataclass
class Solution:
    """x (n, ...) the solutions, cost (n,) their objective, iterations (n,) linearisations per problem."""

    x: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray


Model = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, ...]]
"""(g, H) or (g, H, D): gradient, Gauss-Newton Hessian and, optionally, the damping diagonal."""
Cost = Callable[[np.ndarray, np.ndarray], np.ndarray]
Step = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def levenberg_marquardt(
    x: np.ndarray,
    cost: Cost,
    model: Model,
    step: Step,
    *,
    damping: Damping,
    max_iterations: int,
    ftol: float = 0.0,
    min_cost: float = 0.0,
    bounds: Bounds | None = None,
    max_step: float | None = None,
    accept: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    monotone: bool = True,
    keep_best: bool = True,
    freeze: bool = True,
    fixed: np.ndarray | None = None,
) -> Solution:
    """Minimise a batch of independent problems from x (n, ...) (module docstring).

    ``cost(x, rows)`` (m,) is the objective of problems ``rows`` (m,) at their points x (m, ...);
    ``model(x, rows)`` gives its gradient (m, p) and Gauss-Newton Hessian (m, p, p), and may add
    the diagonal D (m, p) that the damping scales (default diag(H) + ``Damping.shift``, or 1);
    ``step(x, delta, rows)`` the points moved by increments delta (m, p) (within any bounds).
    ``max_step`` scales each step so that its largest component is at most that. ``accept``
    (x, rows) -> (m,) bool adds a condition for keeping a trial (monotone only). Without
    ``monotone``, ``keep_best`` returns each problem's best iterate (the start counts), else its
    last. ``fixed`` (n, p) bool holds variables of a problem where they are (e.g. the unused
    coordinates of a smaller problem padded to the batch's size). ``freeze``:
    a problem that has converged stops iterating (else all run until every one has converged
    or ``max_iterations``, and a converged one keeps trying ever more damped steps).
    Returns the solutions, their costs and how many linearisations each took.
    """
    x = np.array(x, dtype=float)
    shape = x.shape
    n = shape[0]
    x = x.reshape(n, -1)
    all_rows = np.arange(n)
    f = np.array(cost(x.reshape(shape), all_rows), dtype=float)
    mu = np.full(n, float(damping.initial))
    running = np.ones(n, dtype=bool)
    iterations = np.zeros(n, dtype=np.int64)
    track_best = not monotone and keep_best
    best_x, best_f = (x.copy(), f.copy()) if track_best else (x, f)
    least_squares = kernels.least_squares
    for _ in range(max_iterations):
        if min_cost > 0.0:
            running &= ~(f < min_cost)
        rows = all_rows if (not freeze or running.all()) else np.flatnonzero(running)
        if rows.size == 0:
            break
        xr = x[rows].reshape((rows.size,) + shape[1:])
        linearised = model(xr, rows)
        g, H = np.ascontiguousarray(linearised[0], dtype=float), np.ascontiguousarray(linearised[1], dtype=float)
        iterations[rows] += 1
        p = g.shape[1]
        free = np.ones((rows.size, p), dtype=bool) if fixed is None else ~fixed[rows]
        if bounds is not None:
            v = bounds.value(xr)
            gb = g[:, bounds.index]
            free[:, bounds.index] &= ~(((v <= bounds.lower + bounds.tol) & (gb > 0.0))
                                      | ((v >= bounds.upper - bounds.tol) & (gb < 0.0)))
        if len(linearised) > 2:
            scale = np.ascontiguousarray(linearised[2], dtype=float)
        elif damping.marquardt:
            scale = np.einsum("nii->ni", H) + damping.shift
        else:
            scale = np.ones((rows.size, p))
        delta = np.empty((rows.size, p))
        least_squares.damped_step(H, g, mu[rows], free, scale, delta)
        if max_step is not None:
            delta *= np.minimum(1.0, max_step / np.maximum(np.abs(delta).max(axis=1), 1e-300))[:, None]
        trial = step(xr, delta, rows)
        ft = np.ascontiguousarray(cost(trial, rows), dtype=float)
        accepted = (np.ascontiguousarray(accept(trial, rows), dtype=bool) if monotone and accept is not None
                    else np.ones(rows.size, dtype=bool))
        all_over = least_squares.lm_update(rows, f, ft, x, np.ascontiguousarray(trial, dtype=float).reshape(rows.size, -1),
                                           mu, float(damping.decrease), float(damping.increase), float(damping.minimum),
                                           float(damping.maximum), monotone, accepted, track_best, best_x, best_f,
                                           float(ftol), freeze, running)
        if not freeze and all_over:
            break
    if track_best:
        return Solution(best_x.reshape(shape), best_f, iterations)
    return Solution(x.reshape(shape), f, iterations)


def laplace_log_evidence(objective: np.ndarray | float, hessian: np.ndarray, prior_logdet: np.ndarray | float
                         ) -> np.ndarray:
    """Laplace approximation of a fit's log evidence (MacKay 2003, ch. 27), per problem (n,):

        log Z ~ -E(x*) - 1/2 log det H + 1/2 log det P

    E(x*) the objective at the optimum (data term plus the Gaussian prior's -log density up to
    its normaliser), H (n, p, p) its Gauss-Newton Hessian there (data plus prior precision) and
    P the prior precision (``prior_logdet``: log det P). The constant (2 pi)^(p / 2) of the
    Gaussian integral cancels against the prior's normaliser, so models with different numbers
    of unknowns compare fairly: log det H - log det P = log det(I + P^-1 H_data) is the Occam
    factor, which charges each unknown the data pin down for its freedom.
    """
    _, logdet = np.linalg.slogdet(np.asarray(hessian, dtype=float))
    return -np.asarray(objective, dtype=float) - 0.5 * logdet + 0.5 * np.asarray(prior_logdet, dtype=float)


def cauchy_weights(e: np.ndarray, c: np.ndarray, scale: float) -> np.ndarray:
    """IRLS block weights omega = 2 c / (s^2 (1 + e)) of the Cauchy cost sum_j c_j log(1 + e_j),
    e_j = |r_j|^2 / s^2 the scaled squared residual norms (..., K) and s = ``scale``."""
    return 2.0 * c / ((scale * scale) * (1.0 + e))


def normal_equations(J: np.ndarray, r: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """g = J^T Omega r (n, p) and H = J^T Omega J (n, p, p) for residual blocks r (n, K, d),
    their Jacobians J (n, K, d, p) and block weights omega (n, K) (one compiled pass; blocks of
    weight 0, such as hidden keypoints, cost nothing)."""
    n, K, d, p = J.shape
    g = np.empty((n, p))
    H = np.empty((n, p, p))
    as_kernel = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    kernels.least_squares.normal_equations(as_kernel(J), as_kernel(np.broadcast_to(r, (n, K, d))),
                                           as_kernel(np.broadcast_to(omega, (n, K))), g, H)
    return g, H


__all__ = ["Bounds", "Damping", "Solution", "cauchy_weights", "laplace_log_evidence", "levenberg_marquardt",
           "normal_equations"]
