"""The batched Levenberg-Marquardt core against closed forms and scipy."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares, lsq_linear

from handreplay.tracking.levenberg_marquardt import (
    Bounds,
    Damping,
    cauchy_weights,
    levenberg_marquardt,
    normal_equations,
)

DAMPING = Damping(initial=1e-3, maximum=1e12)


def _linear(n: int, m: int, p: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, m, p)), rng.normal(size=(n, m))


def _linear_problem(A: np.ndarray, b: np.ndarray):
    """E_i(x) = |A_i x - b_i|^2 / 2 as the core's callbacks."""

    def cost(x, rows):
        r = np.einsum("nmp,np->nm", A[rows], x) - b[rows]
        return 0.5 * np.sum(r * r, axis=1)

    def model(x, rows):
        r = np.einsum("nmp,np->nm", A[rows], x) - b[rows]
        return normal_equations(A[rows][:, :, None, :], r[:, :, None], np.ones(r.shape))

    return cost, model, lambda x, d, rows: x + d


def test_a_batch_of_linear_problems_reaches_the_least_squares_solutions() -> None:
    A, b = _linear(7, 12, 4, seed=0)
    cost, model, step = _linear_problem(A, b)
    sol = levenberg_marquardt(np.zeros((7, 4)), cost, model, step, damping=DAMPING, max_iterations=50, ftol=1e-15)
    exact = np.stack([np.linalg.lstsq(A[i], b[i], rcond=None)[0] for i in range(7)])
    np.testing.assert_allclose(sol.x, exact, atol=1e-9)
    np.testing.assert_allclose(sol.cost, cost(exact, np.arange(7)), rtol=1e-12)
    assert np.all(sol.iterations >= 1)


def test_the_active_set_finds_the_bounded_minimum() -> None:
    A, b = _linear(6, 10, 5, seed=1)
    lo, hi = np.full(5, -0.2), np.full(5, 0.3)
    cost, model, _ = _linear_problem(A, b)
    bounds = Bounds(index=np.arange(5), value=lambda x: x, lower=lo, upper=hi)
    sol = levenberg_marquardt(np.zeros((6, 5)), cost, model, lambda x, d, rows: np.clip(x + d, lo, hi), damping=DAMPING,
                              max_iterations=200, ftol=1e-15, bounds=bounds)
    for i in range(6):
        ref = lsq_linear(A[i], b[i], bounds=(lo, hi), tol=1e-14).x
        np.testing.assert_allclose(sol.x[i], ref, atol=1e-7)


def test_nonlinear_problems_match_scipy() -> None:
    # Rosenbrock's valley as residuals (10 (y - x^2), 1 - x), batched from four starts.
    starts = np.array([[-1.2, 1.0], [2.0, -1.0], [0.5, 3.0], [-2.0, -2.0]])

    def resid(x):
        return np.stack([10.0 * (x[:, 1] - x[:, 0] ** 2), 1.0 - x[:, 0]], axis=1)

    def cost(x, rows):
        r = resid(x)
        return 0.5 * np.sum(r * r, axis=1)

    def model(x, rows):
        J = np.zeros((x.shape[0], 2, 1, 2))
        J[:, 0, 0] = np.stack([-20.0 * x[:, 0], np.full(x.shape[0], 10.0)], axis=1)
        J[:, 1, 0, 0] = -1.0
        return normal_equations(J, resid(x)[:, :, None], np.ones((x.shape[0], 2)))

    sol = levenberg_marquardt(starts, cost, model, lambda x, d, rows: x + d, damping=DAMPING, max_iterations=200, ftol=1e-16)
    for i, x0 in enumerate(starts):
        ref = least_squares(lambda x: resid(x[None])[0], x0, method="lm", xtol=1e-15, ftol=1e-15).x
        np.testing.assert_allclose(sol.x[i], ref, atol=1e-8)
    np.testing.assert_allclose(sol.x, 1.0, atol=1e-8)


def test_cauchy_weights_give_the_exact_gradient() -> None:
    # E(x) = sum_j c_j log(1 + |r_j(x)|^2 / s^2) with r_j = A_j x - b_j (2D blocks).
    rng = np.random.default_rng(2)
    A, b, c, s = rng.normal(size=(5, 2, 3)), rng.normal(size=(5, 2)) * 3.0, rng.uniform(0.1, 1.0, 5), 1.7
    x = rng.normal(size=3)

    def E(x):
        r = A @ x - b
        return np.sum(c * np.log1p(np.sum(r * r, axis=1) / s**2))

    r = A @ x - b
    e = np.sum(r * r, axis=1) / s**2
    g, H = normal_equations(A[None], r[None], cauchy_weights(e, c, s)[None])
    fd = np.array([(E(x + h) - E(x - h)) / 2e-6 for h in np.eye(3) * 1e-6])
    np.testing.assert_allclose(g[0], fd, rtol=1e-7, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(H[0]) >= -1e-12)


def test_gauss_newton_without_monotonicity_keeps_the_best_iterate_and_min_cost_stops_first() -> None:
    A, b = _linear(3, 8, 3, seed=3)
    cost, model, step = _linear_problem(A, b)
    rows = np.arange(3)
    # A step pushed far past the minimum (x 3): every trial is worse than the start.
    overshoot = lambda x, d, rows: x + 3.0 * d  # noqa: E731
    x0 = np.zeros((3, 3))
    best = levenberg_marquardt(x0, cost, model, overshoot, damping=Damping(1e-9, 1.0, 1.0), max_iterations=3, monotone=False)
    np.testing.assert_array_equal(best.x, x0)
    np.testing.assert_array_equal(best.cost, cost(x0, rows))
    last = levenberg_marquardt(x0, cost, model, overshoot, damping=Damping(1e-9, 1.0, 1.0), max_iterations=3, monotone=False,
                               keep_best=False)
    assert np.all(last.cost > cost(x0, rows))
    # Below min_cost a problem does not linearise again.
    done = levenberg_marquardt(x0, cost, model, step, damping=DAMPING, max_iterations=5, min_cost=np.inf)
    np.testing.assert_array_equal(done.iterations, 0)


def test_max_step_limits_the_largest_component_and_freeze_off_runs_all() -> None:
    A, b = _linear(4, 6, 2, seed=4)
    b *= 100.0
    cost, model, step = _linear_problem(A, b)
    one = levenberg_marquardt(np.zeros((4, 2)), cost, model, step, damping=Damping(1e-9, 1.0, 1.0), max_iterations=1,
                              max_step=0.5, monotone=False, keep_best=False)
    np.testing.assert_allclose(np.abs(one.x).max(axis=1), 0.5)
    # Without freezing every problem linearises every iteration until all have converged.
    sol = levenberg_marquardt(np.zeros((4, 2)), cost, model, step, damping=Damping(1e-2, 0.3, 10.0, maximum=1e6),
                              max_iterations=30, freeze=False)
    assert np.all(sol.iterations == sol.iterations[0])


def test_laplace_evidence_is_exact_for_a_linear_gaussian_model() -> None:
    # y = A x + noise (unit variance), prior x ~ N(0, P^-1): the evidence is N(y; 0, I + A P^-1 A^T).
    from scipy.stats import multivariate_normal

    from handreplay.tracking.levenberg_marquardt import laplace_log_evidence

    rng = np.random.default_rng(5)
    A, y = rng.normal(size=(7, 3)), rng.normal(size=7)
    P = np.diag(rng.uniform(0.5, 3.0, 3))
    H = A.T @ A + P
    x = np.linalg.solve(H, A.T @ y)
    E = 0.5 * np.sum((A @ x - y) ** 2) + 0.5 * x @ P @ x
    exact = multivariate_normal(np.zeros(7), np.eye(7) + A @ np.linalg.inv(P) @ A.T).logpdf(y)
    # log Z omits the data's normaliser (2 pi)^(-m / 2), the same for every model of the data.
    ours = laplace_log_evidence(np.array([E]), H[None], np.linalg.slogdet(P)[1])[0]
    np.testing.assert_allclose(ours - 0.5 * 7 * np.log(2 * np.pi), exact, rtol=1e-12)
