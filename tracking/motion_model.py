"""Phase-indexed PCA motion model of one action (thesis 3.1.3, eq. 3.12).

    pose(mu, a) = phi_0(mu) + sum_i a_i phi_i(mu)

phi_0 is the mean aligned execution and phi_i the eigen-motions (columns of the PPCA
loading matrix W, reshaped to n_frames x D), both sampled at phases
mu_n = n / (n_frames - 1) and linearly interpolated in between, so pose is continuous
and piecewise linear in mu and linear in a.

Latent prior: the PPCA prior a ~ N(0, I). The eigen-motions are W's columns (not unit
vectors), so a_i = 1 is one standard deviation of the model along eigen-motion i.
Observation model of one frame: y = pose(mu, a) + e, e ~ N(0, sigma2 I_D), sigma2 the
PPCA noise variance; the frames of one execution share a. At the aligned phases the
stacked frames have exactly the PPCA density N(mean, W W^T + sigma2 I).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from handreplay.tracking.alignment import DEFAULT_KEY_PHASES, dtw_phases, warp
from handreplay.tracking.ppca import gaussian_loglik

_LOG_2PI = float(np.log(2.0 * np.pi))
PHASE_GRID_STEPS = 8
"""Phases per aligned-frame interval searched when a phase is estimated."""


@dataclass(frozen=True)
class Projection:
    """Best model explanation of observed poses (``MotionModel.project``)."""

    phases: np.ndarray
    """(T,) phase of each observed frame."""
    latent: np.ndarray
    """(q,) latent coordinates a, shared by the frames."""
    poses: np.ndarray
    """(T, D) model poses pose(phases, latent)."""
    cost: float
    """sum ||y - pose||^2 / sigma2 + ||a||^2 at the optimum (twice the negative log posterior)."""


@dataclass(frozen=True)
class MotionModel:
    """One action's motion model; arrays are (n_frames, D) and (q, n_frames, D)."""

    mean: np.ndarray
    eigenposes: np.ndarray
    sigma2: float
    name: str = ""

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean, dtype=float)
        eig = np.asarray(self.eigenposes, dtype=float)
        if mean.ndim != 2 or mean.shape[0] < 2:
            raise ValueError(f"mean must be (n_frames >= 2, D), got {mean.shape}")
        if eig.ndim != 3 or eig.shape[1:] != mean.shape:
            raise ValueError(f"eigenposes must be (q, {mean.shape[0]}, {mean.shape[1]}), got {eig.shape}")
        if not (np.isfinite(self.sigma2) and self.sigma2 > 0):
            raise ValueError(f"sigma2 must be positive, got {self.sigma2}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "eigenposes", eig)

    @classmethod
    def from_ppca(cls, mean: np.ndarray, W: np.ndarray, sigma2: float, n_frames: int, name: str = "") -> "MotionModel":
        """From PPCA parameters of flattened (n_frames * D) aligned executions (row-major frames)."""
        mean = np.asarray(mean, dtype=float)
        W = np.asarray(W, dtype=float)
        if mean.size % n_frames:
            raise ValueError(f"dimension {mean.size} is not a multiple of n_frames={n_frames}")
        D = mean.size // n_frames
        return cls(mean.reshape(n_frames, D), W.T.reshape(W.shape[1], n_frames, D), float(sigma2), name)

    @property
    def n_frames(self) -> int:
        return int(self.mean.shape[0])

    @property
    def dim(self) -> int:
        return int(self.mean.shape[1])

    @property
    def n_components(self) -> int:
        return int(self.eigenposes.shape[0])

    @property
    def W(self) -> np.ndarray:
        """(n_frames * D, q) loading matrix."""
        return self.eigenposes.reshape(self.n_components, -1).T

    @property
    def phases(self) -> np.ndarray:
        """(n_frames,) phases of the samples."""
        return np.linspace(0.0, 1.0, self.n_frames)

    def _segment(self, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(np.asarray(mu, dtype=float), 0.0, 1.0) * (self.n_frames - 1)
        k = np.minimum(np.floor(s).astype(int), self.n_frames - 2)
        return k, s - k

    def basis(self, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean pose (..., D) and eigenposes (..., D, q) at phases ``mu`` (...,)."""
        k, t = self._segment(mu)
        t = t[..., None]
        m = (1.0 - t) * self.mean[k] + t * self.mean[k + 1]
        E = np.moveaxis(self.eigenposes, 0, -1)  # (n_frames, D, q)
        B = (1.0 - t[..., None]) * E[k] + t[..., None] * E[k + 1]
        return m, B

    def pose(self, mu: np.ndarray | float, a: np.ndarray) -> np.ndarray:
        """pose(mu, a) (eq. 3.12): mu (...,) in [0, 1] (clipped), a (..., q) -> (..., D)."""
        m, B = self.basis(np.asarray(mu, dtype=float))
        return m + np.einsum("...dq,...q->...d", B, np.asarray(a, dtype=float))

    def pose_jacobian(self, mu: np.ndarray | float, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses (..., D) and d pose / d(mu, a_1..a_q) (..., D, 1 + q).

        Piecewise linear in mu: inside a segment d/dmu = (n_frames - 1)(f_{k+1} - f_k)
        with f = mean + eigenposes . a; at a sample phase it is the right-hand derivative
        (left-hand at mu = 1). Outside [0, 1] mu is clipped and d/dmu = 0.
        """
        mu = np.asarray(mu, dtype=float)
        a = np.asarray(a, dtype=float)
        k, _ = self._segment(mu)
        E = np.moveaxis(self.eigenposes, 0, -1)  # (n_frames, D, q)
        fk = self.mean[k] + np.einsum("...dq,...q->...d", E[k], a)
        fk1 = self.mean[k + 1] + np.einsum("...dq,...q->...d", E[k + 1], a)
        dmu = (self.n_frames - 1) * (fk1 - fk)
        poses = self.pose(mu, a)
        outside = (mu < 0.0) | (mu > 1.0)
        dmu = np.where(outside[..., None], 0.0, dmu)
        _, B = self.basis(mu)
        return poses, np.concatenate([dmu[..., None], B], axis=-1)

    def latent_logpdf(self, a: np.ndarray) -> np.ndarray:
        """Log density of the latent prior N(0, I) at a (..., q)."""
        a = np.asarray(a, dtype=float)
        return -0.5 * (np.sum(a * a, axis=-1) + self.n_components * _LOG_2PI)

    def posterior_latent(self, poses: np.ndarray, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior N(a_mean, a_cov) of the latent given frames at known phases.

        a_mean = M^-1 B^T (y - m), a_cov = sigma2 M^-1, M = sigma2 I + B^T B over the
        stacked frames (eqs. 3.6, 4.5 with W restricted to the observed phases).
        """
        y, mu = self._check_obs(poses, phases)
        m, B = self.basis(mu)
        r = (y - m).ravel()
        Bs = B.reshape(-1, self.n_components)
        M = self.sigma2 * np.eye(self.n_components) + Bs.T @ Bs
        a = np.linalg.solve(M, Bs.T @ r)
        return a, self.sigma2 * np.linalg.inv(M)

    def log_likelihood(self, poses: np.ndarray, phases: np.ndarray | None = None, *, complete: bool = True) -> float:
        """log p(poses | phases, model) with the shared latent marginalised out.

        The stacked frames are Gaussian: N(m(mu), B B^T + sigma2 I), B the eigenposes at
        the phases; Woodbury keeps it q x q. ``phases=None`` estimates them first
        (``estimate_phases``), which makes it a profile likelihood over the phases.
        """
        if phases is None:
            phases = self.estimate_phases(poses, complete=complete)
        y, mu = self._check_obs(poses, phases)
        m, B = self.basis(mu)
        Bs = B.reshape(-1, self.n_components)
        return float(gaussian_loglik((y - m).ravel()[None], np.zeros(Bs.shape[0]), Bs, self.sigma2)[0])

    def aligned_log_likelihood(self, aligned: np.ndarray) -> np.ndarray:
        """PPCA log density of aligned executions (N, n_frames, D) or (n_frames, D); (N,)."""
        X = np.asarray(aligned, dtype=float).reshape(-1, self.n_frames * self.dim)
        return gaussian_loglik(X, self.mean.ravel(), self.W, self.sigma2)

    def estimate_phases(self, poses: np.ndarray, *, complete: bool = True, latent: np.ndarray | None = None) -> np.ndarray:
        """Monotone phase of each frame by DTW against the model motion pose(., latent).

        ``latent=None`` uses the mean motion. ``complete``: the frames run from phase 0
        to 1; otherwise they may be any part of the action.
        """
        y = self._check_poses(poses)
        grid = np.linspace(0.0, 1.0, PHASE_GRID_STEPS * (self.n_frames - 1) + 1)
        a = np.zeros(self.n_components) if latent is None else np.asarray(latent, dtype=float)
        template = self.pose(grid, np.broadcast_to(a, (len(grid), self.n_components)))
        if y.shape[0] == 1:
            return np.array([self.project_pose(y[0]).phases[0]])
        return dtw_phases(y, template, open_ends=not complete)

    def project(
        self,
        poses: np.ndarray,
        phases: np.ndarray | None = None,
        *,
        complete: bool = True,
        n_rounds: int = 3,
    ) -> Projection:
        """Best (phases, a): minimise sum_t ||y_t - pose(mu_t, a)||^2 / sigma2 + ||a||^2.

        With phases given, a is the posterior mean (closed form). Otherwise phases and a
        alternate ``n_rounds`` times: phases by DTW against pose(., a) (``estimate_phases``),
        a by the posterior mean; the best round is kept. One pose: see ``project_pose``.
        """
        y = self._check_poses(poses)
        if phases is not None:
            mu = self._check_obs(y, phases)[1]
            a, _ = self.posterior_latent(y, mu)
            return self._projection(y, mu, a)
        if y.shape[0] == 1:
            return self.project_pose(y[0])
        best: Projection | None = None
        a = None
        for _ in range(max(1, n_rounds)):
            mu = self.estimate_phases(y, complete=complete, latent=a)
            a, _ = self.posterior_latent(y, mu)
            p = self._projection(y, mu, a)
            if best is None or p.cost < best.cost:
                best = p
        assert best is not None
        return best

    def project_pose(self, pose: np.ndarray, *, phase_range: tuple[float, float] = (0.0, 1.0)) -> Projection:
        """Best (mu, a) for a single pose (D,), mu searched in ``phase_range``.

        For each mu on a grid (``PHASE_GRID_STEPS`` an interval) a is the posterior mean;
        the best grid phase is refined by golden-section search over its two neighbours.
        """
        y = self._check_poses(np.asarray(pose, dtype=float)[None])[0]
        lo, hi = float(phase_range[0]), float(phase_range[1])
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"phase range must lie in [0, 1], got {phase_range}")
        n = max(2, int(np.ceil((hi - lo) * PHASE_GRID_STEPS * (self.n_frames - 1))) + 1)
        grid = np.linspace(lo, hi, n)
        costs, _ = self._single_cost(y, grid)
        i = int(np.argmin(costs))
        a_lo, b_hi = grid[max(i - 1, 0)], grid[min(i + 1, n - 1)]
        mu_best = _golden_section(lambda m: float(self._single_cost(y, np.array([m]))[0][0]), a_lo, b_hi)
        if self._single_cost(y, np.array([mu_best]))[0][0] > costs[i]:
            mu_best = grid[i]
        mu = np.array([mu_best])
        _, A = self._single_cost(y, mu)
        return self._projection(y[None], mu, A[0])

    def _single_cost(self, y: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m, B = self.basis(mu)  # (G, D), (G, D, q)
        r = y - m
        M = self.sigma2 * np.eye(self.n_components) + np.einsum("gdq,gdp->gqp", B, B)
        a = np.linalg.solve(M, np.einsum("gdq,gd->gq", B, r)[..., None])[..., 0]
        res = r - np.einsum("gdq,gq->gd", B, a)
        return np.sum(res * res, axis=1) / self.sigma2 + np.sum(a * a, axis=1), a

    def reconstruct(self, poses: np.ndarray, phases: np.ndarray | None = None, *, complete: bool = True) -> np.ndarray:
        """Model poses (T, D) of the best projection of an observed execution."""
        return self.project(poses, phases, complete=complete).poses

    def _projection(self, y: np.ndarray, mu: np.ndarray, a: np.ndarray) -> Projection:
        model = self.pose(mu, np.broadcast_to(a, (len(mu), self.n_components)))
        cost = float(np.sum((y - model) ** 2) / self.sigma2 + np.sum(a * a))
        return Projection(phases=mu, latent=a, poses=model, cost=cost)

    def _check_poses(self, poses: np.ndarray) -> np.ndarray:
        y = np.atleast_2d(np.asarray(poses, dtype=float))
        if y.ndim != 2 or y.shape[1] != self.dim:
            raise ValueError(f"poses must be (T, {self.dim}), got {np.shape(poses)}")
        if not np.all(np.isfinite(y)):
            raise ValueError("poses contain NaN or infinite values")
        return y

    def _check_obs(self, poses: np.ndarray, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = self._check_poses(poses)
        mu = np.atleast_1d(np.asarray(phases, dtype=float))
        if mu.shape != (y.shape[0],):
            raise ValueError(f"{mu.shape} phases for {y.shape[0]} poses")
        if not np.all(np.isfinite(mu)):
            raise ValueError("phases contain NaN")
        return y, mu


def classify(
    models: Mapping[str, MotionModel],
    poses: np.ndarray,
    *,
    phases: np.ndarray | None = None,
    key_frames: np.ndarray | None = None,
    key_phases: tuple[float, ...] = DEFAULT_KEY_PHASES,
) -> tuple[str, dict[str, float]]:
    """Best-likelihood action for one complete execution (T, D); returns (name, log-likelihoods).

    With ``key_frames`` the execution is aligned as in training and scored by each
    model's PPCA density; with ``phases`` by ``log_likelihood`` at those phases;
    otherwise each model estimates the phases itself (``estimate_phases``).
    """
    if not models:
        raise ValueError("no models to classify with")
    scores: dict[str, float] = {}
    for name, model in models.items():
        if key_frames is not None:
            aligned = warp(poses, key_frames, model.n_frames, key_phases)
            scores[name] = float(model.aligned_log_likelihood(aligned)[0])
        else:
            scores[name] = model.log_likelihood(poses, phases, complete=True)
    best = max(scores, key=lambda k: scores[k])
    return best, scores


def _golden_section(f, lo: float, hi: float, n_iter: int = 40) -> float:
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(n_iter):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    return 0.5 * (a + b)
