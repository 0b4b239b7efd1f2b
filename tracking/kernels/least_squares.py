"""The Levenberg-Marquardt core's algebra in compiled code (``levenberg_marquardt``).

====================================  ===================================================
kernel                                reference
====================================  ===================================================
``damped_step``, ``normal_equations``  numpy's ``linalg.solve`` and ``einsum``
                                      (``tests/test_kernels.py``)
``lm_update``                         the solver's bookkeeping, tested through
                                      ``levenberg_marquardt`` (``tests/test_levenberg_marquardt.py``)
====================================  ===================================================
"""

from __future__ import annotations

import math

import numpy as np

from handreplay.tracking.kernels.jit import jit


@jit
def damped_step(H, g, mu, free, scale, out):
    """Levenberg-Marquardt steps out (n, p): (H + mu D) delta = -g on the free variables, per problem.

    H (n, p, p) symmetric positive semi-definite, g (n, p), mu (n,), free (n, p) bool, scale (n, p)
    the damping's diagonal D (``levenberg_marquardt.Damping``); fixed variables get delta = 0.
    Solved by Cholesky (the damped matrix is positive definite); a problem whose matrix is not
    (damping 0 on a singular H) gets NaN steps, which no cost accepts.
    """
    n, p = g.shape
    A = np.empty((p, p))
    y = np.empty(p)
    for k in range(n):
        for i in range(p):
            for j in range(p):
                A[i, j] = H[k, i, j] if (free[k, i] and free[k, j]) else 0.0
            A[i, i] = H[k, i, i] + mu[k] * scale[k, i] if free[k, i] else 1.0
        ok = True
        # Cholesky A = L L^T in the lower triangle.
        for j in range(p):
            d = A[j, j]
            for m in range(j):
                d -= A[j, m] * A[j, m]
            if not d > 0.0:
                ok = False
                break
            d = math.sqrt(d)
            A[j, j] = d
            for i in range(j + 1, p):
                v = A[i, j]
                for m in range(j):
                    v -= A[i, m] * A[j, m]
                A[i, j] = v / d
        if not ok:
            for i in range(p):
                out[k, i] = math.nan
            continue
        for i in range(p):
            v = -g[k, i] if free[k, i] else 0.0
            for m in range(i):
                v -= A[i, m] * y[m]
            y[i] = v / A[i, i]
        for i in range(p - 1, -1, -1):
            v = y[i]
            for m in range(i + 1, p):
                v -= A[m, i] * out[k, m]
            out[k, i] = v / A[i, i]


@jit
def normal_equations(J, r, omega, g_out, H_out):
    """g = J^T Omega r (n, p) and H = J^T Omega J (n, p, p) of residual blocks r (n, K, d), their
    Jacobians J (n, K, d, p) and block weights omega (n, K) (``levenberg_marquardt.normal_equations``).
    Blocks of weight 0 are skipped."""
    n, K, d, p = J.shape
    for k in range(n):
        for i in range(p):
            g_out[k, i] = 0.0
            for j in range(p):
                H_out[k, i, j] = 0.0
        for b in range(K):
            w = omega[k, b]
            if w == 0.0:
                continue
            for c in range(d):
                row = J[k, b, c]
                rv = w * r[k, b, c]
                for i in range(p):
                    wi = w * row[i]
                    if wi == 0.0:
                        continue
                    g_out[k, i] += row[i] * rv
                    for j in range(i, p):
                        H_out[k, i, j] += wi * row[j]
        for i in range(p):
            for j in range(i):
                H_out[k, i, j] = H_out[k, j, i]


@jit
def lm_update(rows, f, ft, x, trial, mu, decrease, increase, minimum, maximum, monotone, accepted, track_best, best_x,
              best_f, ftol, freeze, running):
    """One iteration's bookkeeping of ``levenberg_marquardt`` for problems ``rows`` (in place).

    A trial is kept if ``monotone`` is off, or if it lowers the cost and is ``accepted``; the damping
    then shrinks (``decrease``, not below ``minimum``), else grows (``increase``). With ``track_best``
    each problem's lowest-cost iterate is kept apart. With ``freeze`` a problem stops running when a
    kept step lowered its cost by at most ``ftol`` of it, or its damping passed ``maximum``; without,
    returns whether every problem's damping passed ``maximum``.
    """
    all_over = True
    k = x.shape[1]
    for i in range(rows.shape[0]):
        r = rows[i]
        f_old = f[r]
        better = True
        if monotone:
            better = ft[i] < f_old and accepted[i]
        if better:
            for c in range(k):
                x[r, c] = trial[i, c]
            f[r] = ft[i]
            mu[r] = max(mu[r] * decrease, minimum)
        else:
            mu[r] *= increase
        if track_best and ft[i] < best_f[r]:
            for c in range(k):
                best_x[r, c] = trial[i, c]
            best_f[r] = ft[i]
        over = mu[r] > maximum
        if not over:
            all_over = False
        if freeze:
            gain = f_old - ft[i]
            if (better and gain >= 0.0 and gain <= ftol * f_old) or over:
                running[r] = False
    return all_over
