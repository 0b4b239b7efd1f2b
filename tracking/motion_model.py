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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from handreplay.tracking import kernels
from handreplay.tracking.alignment import DEFAULT_KEY_PHASES, dtw_phases, warp
from handreplay.tracking.ppca import gaussian_loglik, posterior_latent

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
    def from_ppca(cls, mean: np.ndarray, W: np.ndarray, sigma2: float, n_frames: int, name: str = "") -> MotionModel:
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

    @property
    def tables(self) -> MotionTables:
        """This model alone as ``MotionTables`` (model id 1): the one implementation of eq. 3.12."""
        tables = self.__dict__.get("_tables")
        if tables is None:
            tables = MotionTables([self])
            object.__setattr__(self, "_tables", tables)
        return tables

    def basis(self, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean pose (..., D) and eigenposes (..., D, q) at phases ``mu`` (...,)."""
        mu = np.asarray(mu, dtype=float)
        G, _ = self.tables.basis(np.ones(mu.size, dtype=np.int64), mu.ravel())
        G = G.reshape(mu.shape + G.shape[1:])
        return G[..., 0], G[..., 1:]

    def pose(self, mu: np.ndarray | float, a: np.ndarray) -> np.ndarray:
        """pose(mu, a) (eq. 3.12): mu (...,) in [0, 1] (clipped), a (..., q) -> (..., D)."""
        mu, a = self._broadcast(mu, a)
        out = self.tables.pose(np.ones(mu.size, dtype=np.int64), mu.ravel(), a.reshape(-1, self.n_components))
        return out.reshape(mu.shape + (self.dim,))

    def pose_jacobian(self, mu: np.ndarray | float, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses (..., D) and d pose / d(mu, a_1..a_q) (..., D, 1 + q).

        Piecewise linear in mu: inside a segment d/dmu = (n_frames - 1)(f_{k+1} - f_k)
        with f = mean + eigenposes . a; at a sample phase it is the right-hand derivative
        (left-hand at mu = 1). Outside [0, 1] mu is clipped and d/dmu = 0.
        """
        mu, a = self._broadcast(mu, a)
        poses, J = self.tables.pose_jacobian(np.ones(mu.size, dtype=np.int64), mu.ravel(),
                                             a.reshape(-1, self.n_components))
        return poses.reshape(mu.shape + (self.dim,)), J.reshape(mu.shape + J.shape[1:])

    def _broadcast(self, mu: np.ndarray | float, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Phases (...,) and latents (..., q) broadcast against each other (read-only views)."""
        mu, a = np.asarray(mu, dtype=float), np.asarray(a, dtype=float)
        shape = np.broadcast_shapes(mu.shape, a.shape[:-1])
        return np.broadcast_to(mu, shape), np.broadcast_to(a, shape + (self.n_components,))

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
        a, M = posterior_latent(B.reshape(-1, self.n_components), (y - m).ravel(), self.sigma2)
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
            given, _ = self.posterior_latent(y, mu)
            return self._projection(y, mu, given)
        if y.shape[0] == 1:
            return self.project_pose(y[0])
        best: Projection | None = None
        a: np.ndarray | None = None  # the first round's phases come without a latent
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
        a, _ = posterior_latent(B, r, self.sigma2)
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


class MotionTables:
    """Motion models stacked for batched evaluation: the one implementation of eq. 3.12 that
    ``MotionModel``, the particle filter and the Levenberg-Marquardt tracker share.

    Model id 0 is free motion (a table of zeros), ids 1..K the models in order. Each model's
    [mean | eigenposes] at its n_k sample phases fills ``table`` (K + 1, F, D, 1 + q), padded to
    the longest model (F frames) and the most latent dimensions (q; a padded latent has zero
    eigenposes). For phase mu, s = clip(mu, 0, 1) (n_k - 1), segment j = min(floor s, n_k - 2),
    t = s - j:

        [m | B](mu) = T_j + t (T_{j+1} - T_j),   pose(mu, a) = m(mu) + B(mu) a
        d[m | B] / d mu = (n_k - 1)(T_{j+1} - T_j)   (0 outside [0, 1])

    the right-hand derivative at a sample phase (left-hand at mu = 1). Latent posterior at a
    phase: PPCA's (``ppca.posterior_latent``) with the model's B(mu) and sigma2 (eq. 3.6).
    """

    def __init__(self, models: Sequence[MotionModel]) -> None:
        models = list(models)
        self.q = max((m.n_components for m in models), default=0)
        self.F = max((m.n_frames for m in models), default=2)
        self.D = models[0].dim if models else 20
        K1 = len(models) + 1
        table = np.zeros((K1, self.F, self.D, 1 + self.q))
        self.n_frames = np.full(K1, 2, dtype=np.int64)
        self.q_of = np.zeros(K1, dtype=np.int64)
        self.sigma2 = np.ones(K1)
        for k, m in enumerate(models, start=1):
            table[k, : m.n_frames, :, 0] = m.mean
            table[k, : m.n_frames, :, 1 : 1 + m.n_components] = np.moveaxis(m.eigenposes, 0, -1)
            self.n_frames[k] = m.n_frames
            self.q_of[k] = m.n_components
            self.sigma2[k] = m.sigma2
        self.table = table
        self.rows = np.ascontiguousarray(table.reshape(K1 * self.F, self.D * (1 + self.q)))
        """The table as (K + 1) F rows of D (1 + q), what the compiled kernels read."""

    def _segments(self, ids: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        nf1 = self.n_frames[ids] - 1
        s = np.clip(mu, 0.0, 1.0) * nf1
        j = np.minimum(s.astype(np.int64), nf1 - 1)
        row = ids * self.F + j
        shape = (len(ids), self.D, 1 + self.q)
        return (self.rows.take(row, axis=0).reshape(shape), self.rows.take(row + 1, axis=0).reshape(shape), s - j,
                nf1)

    def basis(self, ids: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[mean | eigenposes] at phases mu (n, D, 1 + q) of models ``ids`` (n,), and its derivative in mu."""
        ids, mu = np.asarray(ids, dtype=np.int64), np.asarray(mu, dtype=float)
        T0, T1, t, nf1 = self._segments(ids, mu)
        Dt = T1 - T0
        inside = (mu >= 0.0) & (mu <= 1.0)
        return T0 + t[:, None, None] * Dt, np.where(inside, nf1, 0)[:, None, None] * Dt

    def pose(self, ids: np.ndarray, mu: np.ndarray, a: np.ndarray) -> np.ndarray:
        """pose_k(mu, a) (n, D) for ids (n,), phases (n,), latents (n, q) (compiled)."""
        from handreplay.tracking.hand_model import kernel_array

        out = np.empty((len(ids), self.D))
        ids = np.array(ids, dtype=np.int64)  # a fresh array: numba types writable and read-only ones apart
        kernels.motion.action_pose(self.rows, self.n_frames, self.F, ids, kernel_array(np.asarray(mu, dtype=float)),
                                   kernel_array(np.asarray(a, dtype=float)), out)
        return out

    def pose_jacobian(self, ids: np.ndarray, mu: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pose_k(mu, a) (n, D) and d pose / d(mu, a) (n, D, 1 + q)."""
        a = np.asarray(a, dtype=float)
        G, dG = self.basis(ids, mu)
        J = np.empty_like(G)
        J[:, :, 0] = dG[:, :, 0] + (dG[:, :, 1:] @ a[:, :, None])[..., 0]
        J[:, :, 1:] = G[:, :, 1:]
        return self.pose(ids, mu, a), J

    def posterior_latent(self, ids: np.ndarray, mu: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """The latents (n, q) that best explain ``poses`` (n, D) at phases mu: PPCA's posterior mean (eq. 3.6)."""
        G, _ = self.basis(ids, mu)
        a, _ = posterior_latent(G[:, :, 1:], np.asarray(poses, dtype=float) - G[:, :, 0], self.sigma2[ids])
        return a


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
