"""Probabilistic PCA (Tipping & Bishop 1999) by EM and in closed form.

Model: t = W x + mean + eps, x ~ N(0, I_q), eps ~ N(0, sigma2 I_d), so that
t ~ N(mean, C) with C = W W^T + sigma2 I (thesis 3.1.2, eqs. 3.4-3.9, 4.4-4.5).

Everything works in the "sample space" form: the d x d sample covariance S is never
formed, only products S W = Xc^T (Xc W) / N, so a fit costs O(N d q) an iteration and
the dimension may exceed the number of samples (240 dimensions, tens of executions).
Densities use the Woodbury identity and the matrix determinant lemma with the
q x q matrix M = sigma2 I + W^T W (eq. 4.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

_LOG_2PI = float(np.log(2.0 * np.pi))

InitKind = Literal["thesis", "random", "pca"]
TolKind = Literal["W", "loglik"]


@dataclass(frozen=True)
class PPCAParams:
    """Maximum-likelihood PPCA parameters (from ``ppca_ml``)."""

    mean: np.ndarray
    """(d,) sample mean."""
    W: np.ndarray
    """(d, q) loading matrix, columns orthogonal, by decreasing norm."""
    sigma2: float
    """Isotropic noise variance: mean of the discarded eigenvalues of S."""
    eigenvalues: np.ndarray
    """(min(N, d),) eigenvalues of the sample covariance S (1/N normalised), decreasing."""


def sample_eigenvalues(X: np.ndarray) -> np.ndarray:
    """The min(N, d) largest eigenvalues of the 1/N sample covariance of ``X``'s rows, decreasing.

    From the singular values of the centred data, so the d x d covariance is never formed.
    """
    X = _as_data(X)
    Xc = X - X.mean(axis=0)
    s = np.linalg.svd(Xc, compute_uv=False)
    return s**2 / X.shape[0]


def components_for_variance(X: np.ndarray, fraction: float) -> int:
    """Smallest q whose top-q sample eigenvalues explain at least ``fraction`` of the variance.

    Capped at the largest q a PPCA fit accepts (``max_components``).
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"variance fraction must be in (0, 1], got {fraction}")
    X = _as_data(X)
    ev = sample_eigenvalues(X)
    total = float(ev.sum())
    if total <= 0.0:
        raise ValueError("data has zero variance")
    q = int(np.searchsorted(np.cumsum(ev) / total, fraction - 1e-12) + 1)
    return max(1, min(q, max_components(*X.shape)))


def max_components(n_samples: int, dim: int) -> int:
    """Largest latent dimension with a positive ML noise variance: q < min(N - 1, d)."""
    return max(0, min(n_samples - 1, dim) - 1)


def ppca_ml(X: np.ndarray, n_components: int) -> PPCAParams:
    """Closed-form ML PPCA (Tipping & Bishop 1999, eqs. 7-8).

    sigma2 = mean of the d - q smallest eigenvalues of S (the zero ones included when
    d > N); W = U_q (Lambda_q - sigma2 I)^(1/2), the rotation R = I.
    """
    X = _as_data(X)
    N, d = X.shape
    q = _check_components(n_components, N, d)
    mean = X.mean(axis=0)
    Xc = X - mean
    _, s, Vt = np.linalg.svd(Xc, full_matrices=False)
    ev = s**2 / N
    sigma2 = float((np.sum(Xc * Xc) / N - ev[:q].sum()) / (d - q))
    sigma2 = max(sigma2, 0.0)
    scale = np.sqrt(np.maximum(ev[:q] - sigma2, 0.0))
    W = Vt[:q].T * scale
    return PPCAParams(mean=mean, W=_canonical_W(W), sigma2=sigma2, eigenvalues=ev)


def gaussian_loglik(
    X: np.ndarray, mean: np.ndarray, W: np.ndarray, sigma2: float
) -> np.ndarray:
    """Per-sample log N(x; mean, W W^T + sigma2 I), (N,), via Woodbury and the determinant lemma."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    d, q = W.shape
    if X.shape[1] != d:
        raise ValueError(f"samples have dimension {X.shape[1]}, model has {d}")
    R = X - mean
    M = sigma2 * np.eye(q) + W.T @ W
    L = np.linalg.cholesky(M)
    logdet = (d - q) * np.log(sigma2) + 2.0 * np.sum(np.log(np.diag(L)))
    P = np.linalg.solve(L, (R @ W).T)  # q x N: L^-1 W^T r
    quad = (np.sum(R * R, axis=1) - np.sum(P * P, axis=0)) / sigma2
    return -0.5 * (d * _LOG_2PI + logdet + quad)


def posterior_latent(B: np.ndarray, residual: np.ndarray, sigma2: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PPCA posterior of the latent given data: mean M^-1 B^T r and M = sigma2 I + B^T B (eqs. 3.6, 4.5).

    ``B`` (..., d, q) loadings (W, or a motion model's eigenposes at some phases), ``residual``
    (..., d) the data minus the mean, ``sigma2`` the noise variance (scalar or (...)); leading
    dimensions broadcast (one W for many samples, or one B per sample). The posterior covariance
    is sigma2 M^-1. Zero columns of B (padded latent dimensions) get a zero mean.
    """
    B = np.asarray(B, dtype=float)
    r = np.asarray(residual, dtype=float)
    q = B.shape[-1]
    s2 = np.asarray(sigma2, dtype=float)[..., None, None]
    M = s2 * np.eye(q) + np.einsum("...dq,...dp->...qp", B, B)
    rhs = np.einsum("...dq,...d->...q", B, r)
    mean = np.linalg.solve(M, rhs[..., None])[..., 0]
    return mean, M


def mean_loglik(X: np.ndarray, W: np.ndarray, sigma2: float) -> float:
    """Average per-sample log-likelihood of the data under its sample mean, W, sigma2.

    L / N = -1/2 (d ln 2 pi + ln|C| + tr(C^-1 S)) (Tipping & Bishop eq. 4), with the
    sample mean as the (ML) mean.
    """
    X = _as_data(X)
    Xc = X - X.mean(axis=0)
    return _mean_loglik_centred(Xc, float(np.sum(Xc * Xc)) / X.shape[0], W, sigma2)


class PPCA:
    """Probabilistic PCA fitted by EM (thesis eqs. 3.6-3.8, 4.4-4.5).

    Args:
        n_components: latent dimension q; None uses ``variance`` instead.
        variance: with ``n_components=None``, the smallest q whose top-q sample
            eigenvalues explain at least this fraction of the variance.
        max_iter: most EM iterations (the thesis's first criterion).
        tol: stop when the change falls below it (the thesis's second criterion);
            0 runs all ``max_iter`` iterations.
        tol_kind: ``"W"``: max |W_new - W_old| over entries, relative to max |W_new|;
            ``"loglik"``: increase of the mean log-likelihood per sample, relative to
            its absolute value. A loose log-likelihood tolerance stops far from the
            optimum (docs/DESIGN.md, "PPCA convergence"): prefer ``"W"``.
        init: ``"thesis"``: W uniform in [0, 1], sigma2 = 0.6 (converges very slowly:
            the uniform start puts a large common direction into W);
            ``"random"`` (default): W normal with the scale of the data,
            N(0, tr(S) / (d q)) entries, sigma2 = tr(S) / d;
            ``"pca"``: the closed-form ML solution (EM then only confirms it).
        algorithm: ``"em"``: the thesis's EM (eqs. 3.6-3.8, 4.4-4.5). When sigma2 is
            small against the leading eigenvalues it needs tens of thousands of
            iterations (each shrinks the error in W's scale only by ~ 1 - sigma2 /
            lambda); ``"px-em"`` (default): the same E- and M-steps plus the parameter-
            expansion step of Liu, Rubin & Wu (1998), which reaches the same ML
            solution in tens of iterations. Both never decrease the likelihood.
        random_state: seed or ``np.random.Generator`` for the initial W.

    Learnt attributes: ``mean_`` (d,), ``W_`` (d, q) canonicalised (orthogonal columns by
    decreasing norm, sign fixed so each column's largest-magnitude entry is positive;
    the density is invariant to this rotation), ``sigma2_``, ``loglik_`` (mean log-
    likelihood per sample after each iteration, with the initial value first),
    ``n_iter_``, ``converged_``, ``explained_variance_`` (data variance along the
    learnt principal axes, (q,)), ``explained_variance_ratio_``, ``total_variance_``,
    ``n_samples_``, ``n_features_``, ``n_components_``.
    """

    def __init__(
        self,
        n_components: int | None = None,
        *,
        variance: float | None = None,
        max_iter: int = 1000,
        tol: float = 1e-9,
        tol_kind: TolKind = "W",
        init: InitKind = "random",
        algorithm: Literal["em", "px-em"] = "px-em",
        random_state: int | np.random.Generator | None = 0,
    ) -> None:
        self.n_components = n_components
        self.variance = variance
        self.max_iter = max_iter
        self.tol = tol
        self.tol_kind = tol_kind
        self.init = init
        self.algorithm = algorithm
        self.random_state = random_state

    def fit(self, X: np.ndarray) -> PPCA:
        """Fit by EM to the rows of ``X`` (N, d)."""
        X = _as_data(X)
        N, d = X.shape
        if self.tol_kind not in ("W", "loglik"):
            raise ValueError(f"tol_kind must be 'W' or 'loglik', got {self.tol_kind!r}")
        if self.max_iter < 0 or self.tol < 0:
            raise ValueError("max_iter and tol must be non-negative")
        if self.n_components is None:
            if self.variance is None:
                raise ValueError("give n_components or variance")
            q = components_for_variance(X, self.variance)
        else:
            q = _check_components(self.n_components, N, d)
        mean = X.mean(axis=0)
        Xc = X - mean
        trace_S = float(np.sum(Xc * Xc)) / N
        if trace_S <= 0.0:
            raise ValueError("data has zero variance")
        if self.algorithm not in ("em", "px-em"):
            raise ValueError(f"algorithm must be 'em' or 'px-em', got {self.algorithm!r}")
        expand = self.algorithm == "px-em"
        W, sigma2 = self._initial(Xc, q, trace_S)
        logliks = [_mean_loglik_centred(Xc, trace_S, W, sigma2)]
        converged = False
        n_iter = 0
        for n_iter in range(1, self.max_iter + 1):  # noqa: B007 (the count is read after the loop)
            W_new, sigma2 = _em_step(Xc, trace_S, W, sigma2, expand)
            logliks.append(_mean_loglik_centred(Xc, trace_S, W_new, sigma2))
            if self.tol_kind == "W":
                change = float(np.max(np.abs(W_new - W)) / max(np.max(np.abs(W_new)), 1e-300))
            else:
                change = (logliks[-1] - logliks[-2]) / max(abs(logliks[-1]), 1e-300)
            W = W_new
            if change < self.tol:
                converged = True
                break
        self.mean_ = mean
        self.W_ = _canonical_W(W)
        self.sigma2_ = float(sigma2)
        self.loglik_ = np.asarray(logliks)
        self.n_iter_ = n_iter
        self.converged_ = converged
        self.n_samples_, self.n_features_, self.n_components_ = N, d, q
        self.total_variance_ = trace_S
        self.explained_variance_ = _axis_variance(Xc, self.W_)
        self.explained_variance_ratio_ = self.explained_variance_ / trace_S
        return self

    def _initial(self, Xc: np.ndarray, q: int, trace_S: float) -> tuple[np.ndarray, float]:
        N, d = Xc.shape
        rng = np.random.default_rng(self.random_state)
        if self.init == "thesis":
            return rng.uniform(0.0, 1.0, size=(d, q)), 0.6
        if self.init == "random":
            return rng.normal(0.0, np.sqrt(trace_S / (d * q)), size=(d, q)), trace_S / d
        if self.init == "pca":
            params = ppca_ml(Xc, q)
            return params.W, max(params.sigma2, 1e-12 * trace_S / d)
        raise ValueError(f"init must be 'thesis', 'random' or 'pca', got {self.init!r}")

    @property
    def covariance_(self) -> np.ndarray:
        """(d, d) model covariance W W^T + sigma2 I."""
        return self.W_ @ self.W_.T + self.sigma2_ * np.eye(self.W_.shape[0])

    @property
    def M_(self) -> np.ndarray:
        """(q, q) M = sigma2 I + W^T W (eq. 4.5)."""
        return self.sigma2_ * np.eye(self.W_.shape[1]) + self.W_.T @ self.W_

    def transform(self, X: np.ndarray) -> np.ndarray:
        """Posterior mean latent <x_n> = M^-1 W^T (t_n - mean) (eq. 3.6), (N, q)."""
        R = np.atleast_2d(np.asarray(X, dtype=float)) - self.mean_
        return posterior_latent(self.W_, R, self.sigma2_)[0]

    def inverse_transform(self, Z: np.ndarray, *, thesis_eq_3_9: bool = False) -> np.ndarray:
        """Map latents back to data space, (N, d).

        Default: W z + mean (the model's noise-free mean given z). With
        ``thesis_eq_3_9``: W (W^T W)^-1 M z + mean (eq. 3.9), the optimal reconstruction
        from a posterior mean z = <x_n>: it equals the orthogonal projection of t_n onto
        the principal subspace.
        """
        Z = np.atleast_2d(np.asarray(Z, dtype=float))
        if thesis_eq_3_9:
            Z = np.linalg.solve(self.W_.T @ self.W_, self.M_ @ Z.T).T
        return Z @ self.W_.T + self.mean_

    def score_samples(self, X: np.ndarray) -> np.ndarray:
        """Log-likelihood of each sample under N(mean, W W^T + sigma2 I), (N,)."""
        return gaussian_loglik(X, self.mean_, self.W_, self.sigma2_)

    def score(self, X: np.ndarray) -> float:
        """Mean log-likelihood per sample."""
        return float(np.mean(self.score_samples(X)))


def _em_step(
    Xc: np.ndarray, trace_S: float, W: np.ndarray, sigma2: float, expand: bool
) -> tuple[np.ndarray, float]:
    """One EM step: eqs. 3.7-3.8 (Tipping & Bishop eqs. 27-28), optionally parameter-expanded.

    E-step: M = sigma2 I + W^T W (eq. 4.5), <x_n> = M^-1 W^T (t_n - mean) (eq. 4.4) and
    the mean second moment A = (1/N) sum <x_n x_n^T> = sigma2 M^-1 + M^-1 W^T S W M^-1.
    M-step: W_new = S W M^-1 A^-1, which is eq. 3.7 S W (sigma2 I + M^-1 W^T S W)^-1;
    sigma2_new = tr(S - S W M^-1 W_new^T) / d (eq. 3.8).
    PX-EM (Liu, Rubin & Wu 1998) also fits the latent covariance, which comes out as A;
    mapping back to x ~ N(0, I) gives W_new A^(1/2). Same fixed points, likelihood still
    never decreases, but the scale of W no longer creeps by a factor ~ 1 - sigma2 / lambda
    an iteration.
    """
    N, d = Xc.shape
    q = W.shape[1]
    XW = Xc @ W
    SW = Xc.T @ XW / N
    WtSW = XW.T @ XW / N
    Minv = np.linalg.inv(sigma2 * np.eye(q) + W.T @ W)
    A = sigma2 * Minv + Minv @ WtSW @ Minv
    A = 0.5 * (A + A.T)
    SW_Minv = SW @ Minv
    W_new = SW_Minv @ np.linalg.inv(A)
    # tr(S W M^-1 W_new^T) = sum((S W M^-1) * W_new)
    sigma2_new = (trace_S - float(np.sum(SW_Minv * W_new))) / d
    if expand:
        W_new = W_new @ np.linalg.cholesky(A)
    return W_new, max(sigma2_new, 1e-300)


def _mean_loglik_centred(Xc: np.ndarray, trace_S: float, W: np.ndarray, sigma2: float) -> float:
    N, d = Xc.shape
    q = W.shape[1]
    M = sigma2 * np.eye(q) + W.T @ W
    L = np.linalg.cholesky(M)
    logdet = (d - q) * np.log(sigma2) + 2.0 * np.sum(np.log(np.diag(L)))
    XW = Xc @ W
    P = np.linalg.solve(L, XW.T)
    # tr(C^-1 S) = (tr S - tr(M^-1 W^T S W)) / sigma2
    tr_CinvS = (trace_S - float(np.sum(P * P)) / N) / sigma2
    return -0.5 * (d * _LOG_2PI + logdet + tr_CinvS)


def _axis_variance(Xc: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Sample variance along the orthonormalised columns of W, decreasing."""
    Q, _ = np.linalg.qr(W)
    Z = Xc @ Q
    ev = np.linalg.eigvalsh(Z.T @ Z / Xc.shape[0])
    return ev[::-1].copy()


def _canonical_W(W: np.ndarray) -> np.ndarray:
    """W R with orthogonal columns by decreasing norm and a fixed sign (same W W^T)."""
    U, s, _ = np.linalg.svd(W, full_matrices=False)
    Wc = U * s
    idx = np.argmax(np.abs(Wc), axis=0)
    signs = np.sign(Wc[idx, np.arange(Wc.shape[1])])
    signs[signs == 0] = 1.0
    return Wc * signs


def _check_components(n_components: int, n_samples: int, dim: int) -> int:
    q = int(n_components)
    q_max = max_components(n_samples, dim)
    if q < 1 or q > q_max:
        raise ValueError(
            f"n_components must be in 1..{q_max} for {n_samples} samples of dimension {dim} "
            f"(q < min(N - 1, d) keeps the noise variance positive), got {n_components}"
        )
    return q


def _as_data(X: np.ndarray) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"data must be 2-D (samples x features), got shape {X.shape}")
    if X.shape[0] < 2:
        raise ValueError("need at least 2 samples")
    if not np.all(np.isfinite(X)):
        raise ValueError("data contains NaN or infinite values")
    return X
