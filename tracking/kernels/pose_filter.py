"""The pose prior's Kalman filter and its regimes in compiled code (``pose_prior``, ``prior_fusion``).

====================================  ===================================================
kernel                                numpy reference
====================================  ===================================================
``filter_predict``, ``filter_gate``   ``tests/reference/pose_prior.predict``, ``gate``
``filter_update``                     ``pose_prior.PoseFilter._update_numpy``
``gauss_markov_transition``           ``pose_prior.GaussMarkov.transition_numpy``
``effective_parameters``              ``pose_prior.effective_parameters_numpy`` (``VarianceFactor``)
``mixture_regime``                    ``tests/reference/prior_fusion.mixture`` (the actions' marginals
                                      and ``pose_prior.mixture_of``)
====================================  ===================================================

The references of ``filter_update``, ``gauss_markov_transition`` and ``effective_parameters``
stay in ``pose_prior``: production runs them too, where a matrix is singular (numpy raises as
the caller expects) and, for the transition, when a prior is constructed (without numba).

The per-frame algebra of ``pose_prior.PoseFilter`` and ``prior_fusion.PriorFusion``: a
handful of 20-32-dimensional matrices, where numpy's per-call overhead (~60 calls a frame)
cost more than the arithmetic. Linear systems are solved by LU with partial pivoting, as
numpy's ``linalg.solve`` (LAPACK getrf/getrs).
"""

from __future__ import annotations

import math

import numpy as np

from handreplay.tracking.kernels.hand import apply_increment, pose_difference
from handreplay.tracking.kernels.jit import jit
from handreplay.tracking.kernels.motion import segment


@jit
def _lu_solve(A, B):
    """Solve A X = B in place (A (n, n) overwritten by its LU factors, B (n, m) by X), partial pivoting,
    as LAPACK's getrf/getrs (numpy's ``solve``).

    Returns False on an exactly singular A (a zero pivot: numpy's ``solve`` raises there)."""
    n = A.shape[0]
    m = B.shape[1]
    for j in range(n):
        p = j
        big = abs(A[j, j])
        for i in range(j + 1, n):
            v = abs(A[i, j])
            if v > big:
                big = v
                p = i
        if p != j:
            for c in range(n):
                t = A[j, c]
                A[j, c] = A[p, c]
                A[p, c] = t
            for c in range(m):
                t = B[j, c]
                B[j, c] = B[p, c]
                B[p, c] = t
        piv = A[j, j]
        if piv == 0.0 or not math.isfinite(piv):
            return False
        for i in range(j + 1, n):
            f = A[i, j] / piv
            A[i, j] = f
            if f == 0.0:
                continue
            for c in range(j + 1, n):
                A[i, c] -= f * A[j, c]
            for c in range(m):
                B[i, c] -= f * B[j, c]
    for i in range(n - 1, -1, -1):
        for c in range(i + 1, n):
            f = A[i, c]
            if f == 0.0:
                continue
            for k in range(m):
                B[i, k] -= f * B[c, k]
        piv = A[i, i]
        for k in range(m):
            B[i, k] /= piv
    return True


@jit
def _is_cholesky_pd(S, work):
    """Whether the symmetric S (n, n) has a Cholesky factor (every pivot > 0), as ``np.linalg.cholesky``
    succeeds; ``work`` (n, n) is scratch."""
    n = S.shape[0]
    for j in range(n):
        d = S[j, j]
        for m in range(j):
            d -= work[j, m] * work[j, m]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        work[j, j] = d
        for i in range(j + 1, n):
            v = S[i, j]
            for m in range(j):
                v -= work[i, m] * work[j, m]
            work[i, j] = v / d
    return True


@jit
def effective_parameters(H, precision):
    """p_eff = tr((H + diag(precision))^-1 H) of ``pose_prior.VarianceFactor``; NaN where singular."""
    n = H.shape[0]
    A = np.empty((n, n))
    B = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            A[i, j] = H[i, j]
            B[i, j] = H[i, j]
        A[i, i] += precision[i]
    if not _lu_solve(A, B):
        return math.nan
    t = 0.0
    for i in range(n):
        t += B[i, i]
    return t


@jit
def gauss_markov_transition(C, Q, A_out, S_out):
    """A = I - Q C^-1 / 2 and S = sym(Q - Q C^-1 Q / 4) (``GaussMarkov.transition``) into A_out, S_out.

    Returns 1 where S passed the Cholesky test (positive definite: the reference keeps it), 0 where it
    did not (the caller clips its negative eigenvalues), -1 where C is singular."""
    d = C.shape[0]
    Cw = np.empty((d, d))
    X = np.empty((d, d))
    for i in range(d):
        for j in range(d):
            Cw[i, j] = C[i, j]
            X[i, j] = Q[i, j]
    if not _lu_solve(Cw, X):  # X = C^-1 Q; Q C^-1 = X^T
        return -1
    for i in range(d):
        for j in range(d):
            A_out[i, j] = (1.0 if i == j else 0.0) - 0.5 * X[j, i]
    # T = Q - (Q C^-1) Q / 4, row i: Q[i] - 0.25 sum_k X[k, i] Q[k]
    T = np.empty((d, d))
    for i in range(d):
        for j in range(d):
            T[i, j] = 0.0
        for k in range(d):
            f = X[k, i]
            for j in range(d):
                T[i, j] += f * Q[k, j]
        for j in range(d):
            T[i, j] = Q[i, j] - 0.25 * T[i, j]
    for i in range(d):
        for j in range(d):
            S_out[i, j] = 0.5 * (T[i, j] + T[j, i])
    return 1 if _is_cholesky_pd(S_out, T) else 0


@jit
def mixture_regime(mean_table, E_table, n_frames, sigma2, phases, weights, pooled_mean, pooled_cov, mean_out,
                   cov_out):
    """The moment-matched mixture (``pose_prior.mixture_of``) of the pooled prior (weight ``weights[0]``)
    and every action's marginal at its phase (``tests/reference/prior_fusion.marginals``; weights[1:]),
    into mean_out (d,) and cov_out (d, d). Components of weight 0 are left out (never evaluated)."""
    K = mean_table.shape[0]
    d = mean_table.shape[2]
    q = E_table.shape[3]
    total = 0.0
    for k in range(K + 1):
        total += weights[k]
    w = np.empty(K + 1)
    for k in range(K + 1):
        w[k] = weights[k] / total
    means = np.empty((K + 1, d))
    covs = np.empty((K + 1, d, d))
    B = np.empty((d, q))
    for i in range(d):
        means[0, i] = pooled_mean[i]
        for j in range(d):
            covs[0, i, j] = pooled_cov[i, j]
    for k in range(K):
        if not w[k + 1] > 0.0:
            continue
        j0, t = segment(n_frames[k], phases[k])
        for i in range(d):
            means[k + 1, i] = (1.0 - t) * mean_table[k, j0, i] + t * mean_table[k, j0 + 1, i]
            for c in range(q):
                B[i, c] = (1.0 - t) * E_table[k, j0, i, c] + t * E_table[k, j0 + 1, i, c]
        for i in range(d):
            for j in range(d):
                acc = 0.0
                for c in range(q):
                    acc += B[i, c] * B[j, c]
                covs[k + 1, i, j] = acc
            covs[k + 1, i, i] += sigma2[k]
    for i in range(d):
        acc = 0.0
        for k in range(K + 1):
            if w[k] > 0.0:
                acc += w[k] * means[k, i]
        mean_out[i] = acc
    dev = np.empty(d)
    for i in range(d):
        for j in range(d):
            cov_out[i, j] = 0.0
    for k in range(K + 1):
        wk = w[k]
        if not wk > 0.0:
            continue
        for i in range(d):
            dev[i] = means[k, i] - mean_out[i]
        for i in range(d):
            for j in range(d):
                cov_out[i, j] += wk * (covs[k, i, j] + dev[i] * dev[j])
    for i in range(d):
        for j in range(i + 1, d):
            v = 0.5 * (cov_out[i, j] + cov_out[j, i])
            cov_out[i, j] = v
            cov_out[j, i] = v


@jit
def filter_predict(pose, cov, velocity, A, S, mean, prev_mean, G, motion, pose_out, P_out, F_out):
    """``PoseFilter.predict``: the predicted pose_out (27,), P_out = sym(F P F^T + W) and F_out (n, n).

    motion 0 ("fit": state = the angles), 1 ("random-walk": G = G1 on the global pose), 2
    ("constant-velocity": G = G2 on the velocity, which moves the pose)."""
    n = cov.shape[0]
    ia = 0 if motion == 0 else 6
    d = A.shape[0]
    delta = np.zeros((1, 26))
    dev = np.empty(d)
    for i in range(d):
        dev[i] = pose[7 + i] - prev_mean[i]
    for i in range(d):
        acc = 0.0
        for j in range(d):
            acc += A[i, j] * dev[j]
        delta[0, 6 + i] = mean[i] + acc - pose[7 + i]
    if motion == 2:
        for i in range(6):
            delta[0, i] = velocity[i]
    apply_increment(pose.reshape(1, 27), delta, pose_out.reshape(1, 27))
    for i in range(n):
        for j in range(n):
            F_out[i, j] = 1.0 if i == j else 0.0
    for i in range(d):
        for j in range(d):
            F_out[ia + i, ia + j] = A[i, j]
    if motion == 2:
        for i in range(6):
            F_out[i, 26 + i] = 1.0
    # Y = F P, then F P F^T = Y F^T, both as sums of scaled rows (F's zeros skipped)
    Y = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            f = F_out[i, k]
            if f == 0.0:
                continue
            for j in range(n):
                Y[i, j] += f * cov[k, j]
    Ft = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            Ft[i, j] = F_out[j, i]
    for i in range(n):
        for j in range(n):
            P_out[i, j] = 0.0
        for k in range(n):
            y = Y[i, k]
            if y == 0.0:
                continue
            for j in range(n):
                P_out[i, j] += y * Ft[k, j]
    for i in range(d):
        for j in range(d):
            P_out[ia + i, ia + j] += S[i, j]
    if motion == 1:
        for i in range(6):
            for j in range(6):
                P_out[i, j] += G[i, j]
    elif motion == 2:
        for i in range(6):
            for j in range(6):
                P_out[26 + i, 26 + j] += G[i, j]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (P_out[i, j] + P_out[j, i])
            P_out[i, j] = v
            P_out[j, i] = v


@jit
def filter_update(pose, P, fit_pose, H, g, s2, motion, lower, upper, velocity, pose_out, cov_out, velocity_out):
    """``PoseFilter._update``: the posterior pose_out (27,), cov_out (n, n) and velocity_out (6,) of the
    prediction (pose, P) and the fit's data term (fit_pose, H, g, s2). Returns False where
    I + P H is singular (numpy's ``solve`` raises there; the outputs are then undefined)."""
    n = P.shape[0]
    e = np.empty(26)
    pose_difference(fit_pose, pose, e)
    if motion == 0:
        for i in range(6):
            e[i] = 0.0
    o = 6 if motion == 0 else 0  # the data term's first row/column in the state
    m = 26 - o
    Hs = np.empty((26, 26))  # H / s2
    for i in range(26):
        for j in range(26):
            Hs[i, j] = H[i, j] / s2
    b = np.zeros(n)
    for i in range(m):
        acc = 0.0
        for j in range(26):
            acc += Hs[o + i, j] * e[j]
        b[i] = acc - g[o + i] / s2
    # M = I + P Hn (Hn = H / s2 in the first m rows and columns), rhs R = [P b, P]
    M = np.empty((n, n))
    R = np.empty((n, n + 1))
    for i in range(n):
        for j in range(n):
            M[i, j] = 1.0 if i == j else 0.0
        for k in range(m):
            f = P[i, k]
            if f == 0.0:
                continue
            for j in range(m):
                M[i, j] += f * Hs[o + k, o + j]
        acc = 0.0
        for k in range(n):
            acc += P[i, k] * b[k]
        R[i, 0] = acc
        for j in range(n):
            R[i, 1 + j] = P[i, j]
    if not _lu_solve(M, R):
        return False
    for i in range(n):
        for j in range(n):
            cov_out[i, j] = 0.5 * (R[i, 1 + j] + R[j, 1 + i])
    if motion == 0:
        for i in range(27):
            pose_out[i] = fit_pose[i]
        for i in range(20):
            pose_out[7 + i] = pose[7 + i] + R[i, 0]
    else:
        delta = np.empty((1, 26))
        for i in range(26):
            delta[0, i] = R[i, 0]
        apply_increment(pose.reshape(1, 27), delta, pose_out.reshape(1, 27))
    for i in range(20):
        pose_out[7 + i] = min(max(pose_out[7 + i], lower[i]), upper[i])
    for i in range(6):
        velocity_out[i] = velocity[i] + R[26 + i, 0] if motion == 2 else 0.0
    return True


@jit
def filter_gate(pose, at, H, motion):
    """d^T H d of d = pose (-) at (its global part 0 under motion 0, "fit"): ``PoseFilter.step``'s
    re-linearisation test."""
    d = np.empty(26)
    pose_difference(pose, at, d)
    if motion == 0:
        for i in range(6):
            d[i] = 0.0
    total = 0.0
    for i in range(26):
        acc = 0.0
        for j in range(26):
            acc += d[j] * H[j, i]
        total += acc * d[i]
    return total
