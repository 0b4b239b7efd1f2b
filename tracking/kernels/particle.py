"""The particle filter's step and its refinement for the pose prior in compiled code (``particle_filter``).

====================================  ===================================================
kernel                                numpy reference
====================================  ===================================================
``model_log_mass``                    scipy's ``logsumexp`` per model (``tests/test_kernels.py``)
``pf_dynamics``                       ``tests/reference/particle_filter.dynamics``
``pf_shift_terms``                    the mean-shift objective of ``ParticleFilter._gauss_newton``
                                      (tested through the particle filter)
``pf_refine_terms``, ``pf_refine``    ``tests/reference/particle_filter.refine`` (the refinement for
                                      the pose prior: its objective, and its Gauss-Newton solve by
                                      ``levenberg_marquardt``)
``views_refine_terms``,               ``tests/reference/particle_filter_views`` (the same refinement
``views_refine``                      over every camera of a rig, ``ParticleFilter._filtered_views``)
====================================  ===================================================
"""

from __future__ import annotations

import math

import numpy as np

from handreplay.tracking.kernels.hand import apply_increment, pixels_of, pose_difference
from handreplay.tracking.kernels.jit import jit
from handreplay.tracking.kernels.least_squares import damped_step
from handreplay.tracking.kernels.motion import action_pose, segment


@jit
def model_log_mass(logw, mid, n_models, wn_out):
    """Per model m: log sum of exp(logw) over its particles (-inf without any), (n_models,); and each
    particle's weight normalised within its model, wn_out (N,) (``ParticleFilter._per_model``)."""
    n = logw.shape[0]
    mx = np.full(n_models, -np.inf)
    for i in range(n):
        if logw[i] > mx[mid[i]]:
            mx[mid[i]] = logw[i]
    s = np.zeros(n_models)
    for i in range(n):
        m = mid[i]
        v = math.exp(logw[i] - mx[m]) if mx[m] > -np.inf else math.nan
        wn_out[i] = v
        s[m] += v
    out = np.empty(n_models)
    for m in range(n_models):
        out[m] = mx[m] + math.log(s[m]) if s[m] > 0.0 else -np.inf
    for i in range(n):
        wn_out[i] /= s[mid[i]]
    return out


@jit
def pf_dynamics(x, mid, mu, mu_prev, rate, a, entered, e, shift, sd_global, sigma_angle, phase_rate, spread, jitter,
                sigma_latent, lo, hi, table, n_frames, F, x_out):
    """One dynamics step of ``ParticleFilter._propagate`` with its normal draws ``e`` (in the order
    drawn: 6 global per particle, then 20 per free particle, then 1 + q per action particle).

    Global pose and free angles: random walk plus the model's mean shift, angles clipped to
    [lo, hi]; an action particle's rate is drawn log-normal when it entered this frame (median
    phase_rate, spread) and walks log-normally (jitter) after, its phase advances by it (not on
    entry) plus the shift, never below mu_prev nor above 1, its latent takes an AR(1) step, and
    its angles are its model's pose. Updates mu, rate, a in place; the poses go to x_out.
    """
    n = x.shape[0]
    q = a.shape[1]
    delta = np.empty((1, 26))
    pose = np.empty((1, 27))
    newx = np.empty((1, 27))
    n_free = 0
    for i in range(n):
        if mid[i] == 0:
            n_free += 1
    cut = n * 6 + n_free * 20
    jf = 0
    ja = 0
    rho = math.sqrt(1.0 - sigma_latent * sigma_latent)
    one_id = np.empty(1, dtype=np.int64)
    one_mu = np.empty(1)
    one_a = np.empty((1, q))
    angles = np.empty((1, 20))
    for i in range(n):
        m = mid[i]
        for c in range(6):
            delta[0, c] = e[6 * i + c] * sd_global[c] + shift[m, c]
        if m == 0:
            base = n * 6 + 20 * jf
            for c in range(20):
                delta[0, 6 + c] = e[base + c] * sigma_angle + shift[0, 6 + c]
            jf += 1
        else:
            for c in range(20):
                delta[0, 6 + c] = 0.0
        for c in range(27):
            pose[0, c] = x[i, c]
        apply_increment(pose, delta, newx)
        for c in range(20):
            v = newx[0, 7 + c]
            newx[0, 7 + c] = min(max(v, lo[c]), hi[c])
        if m > 0:
            base = cut + (1 + q) * ja
            ja += 1
            if entered[i]:
                r = phase_rate * math.exp(spread * e[base] - 0.5 * spread * spread)
                adv = 0.0
            else:
                r = rate[i] * math.exp(jitter * e[base] - 0.5 * jitter * jitter)
                adv = r
            rate[i] = r
            v = mu[i] + adv + shift[m, 6]
            mu[i] = min(max(v, mu_prev[i]), 1.0)
            for c in range(q):
                a[i, c] = rho * a[i, c] + sigma_latent * e[base + 1 + c] + shift[m, 7 + c]
                one_a[0, c] = a[i, c]
            one_id[0] = m
            one_mu[0] = mu[i]
            action_pose(table, n_frames, F, one_id, one_mu, one_a, angles)
            for c in range(20):
                newx[0, 7 + c] = angles[0, c]
        for c in range(27):
            x_out[i, c] = newx[0, c]


@jit
def pf_shift_terms(X, ids, q, E, L, T, tilted, cam, z, conf, s2, table, n_frames, F, P, lat, want, cost_out, g_out,
                   H_out, D_out, Hdata_out):
    """The particle filter's mean-shift objective (``ParticleFilter._gauss_newton``) for problems X (m, 27 + 1 + q + 26):
    pose, phase, latent and the summed increment delta from the prediction.

    E = sum_j c_j log(1 + |u_j - z_j|^2 / s^2) + 1/2 delta^T P delta + 1/2 |lat a|^2; with ``want``, its
    gradient (m, 26) and Gauss-Newton Hessian (IRLS weights 2 c / (s^2 (1 + e))) in the shift
    coordinates: [dt, rotation vector, 20 angle steps] for free motion (id 0), [dt, rotation vector,
    d mu, d a, 0...] for an action, whose angles pose_k(mu, a) enter by the chain rule through the
    stacked tables (phase derivative 0 outside [0, 1]). D_out: the data Hessian's diagonal (what the
    damping scales), Hdata_out: the data Hessian.
    """
    m_count = X.shape[0]
    q1 = q + 1
    pose = np.empty((1, 27))
    uv = np.empty((1, 21, 2))
    J = np.zeros((1, 21, 2, 26))
    Jc = np.empty((21, 2, 26))
    cs = np.empty((2, 20))
    Xk = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    dmu = np.empty(20)
    B = np.empty((20, q + 1))
    for m in range(m_count):
        pixels_of(X[m], E, L, T, tilted, cam, want, pose, uv, J, Xk, W, cs)
        cost = 0.0
        for i in range(21):
            du = uv[0, i, 0] - z[i, 0]
            dv = uv[0, i, 1] - z[i, 1]
            cost += conf[i] * math.log1p((du * du + dv * dv) / s2)
        for c in range(26):
            dl = X[m, 27 + q1 + c]
            cost += 0.5 * P[m, c] * dl * dl
        for p in range(q):
            ap = lat[m, 7 + p] * X[m, 28 + p]
            cost += 0.5 * ap * ap
        cost_out[m] = cost
        if not want:
            continue
        k = ids[m]
        for i in range(21):
            for d in range(2):
                for c in range(26):
                    Jc[i, d, c] = J[0, i, d, c]
        if k > 0:
            # chain rule: angles = pose_k(mu, a); d/dmu and d/da from the tables
            mu = X[m, 27]
            nf1 = n_frames[k] - 1
            j, t = segment(n_frames[k], mu)
            r0 = table[k * F + j]
            r1 = table[k * F + j + 1]
            inside = 0.0 <= mu <= 1.0
            for d in range(20):
                dd0 = r1[d * q1] - r0[d * q1]
                v = nf1 * dd0 if inside else 0.0
                for c in range(1, q1):
                    Dt = r1[d * q1 + c] - r0[d * q1 + c]
                    B[d, c] = r0[d * q1 + c] + t * Dt
                    if inside:
                        v += (nf1 * Dt) * X[m, 27 + c]
                dmu[d] = v
            for i in range(21):
                for dd in range(2):
                    acc = 0.0
                    for d in range(20):
                        acc += J[0, i, dd, 6 + d] * dmu[d]
                    Jc[i, dd, 6] = acc
                    for c in range(1, q1):
                        acc = 0.0
                        for d in range(20):
                            acc += J[0, i, dd, 6 + d] * B[d, c]
                        Jc[i, dd, 6 + c] = acc
                    for c in range(6 + q1, 26):
                        Jc[i, dd, c] = 0.0
        g = g_out[m]
        Hd = Hdata_out[m]
        for r in range(26):
            g[r] = 0.0
            for c in range(26):
                Hd[r, c] = 0.0
        for i in range(21):
            du = uv[0, i, 0] - z[i, 0]
            dv = uv[0, i, 1] - z[i, 1]
            w = 2.0 * conf[i] / (s2 * (1.0 + (du * du + dv * dv) / s2))
            if w == 0.0:
                continue
            for dd in range(2):
                res = du if dd == 0 else dv
                row = Jc[i, dd]
                for r in range(26):
                    wr = w * row[r]
                    if wr == 0.0:
                        continue
                    g[r] += wr * res
                    for c in range(r, 26):
                        Hd[r, c] += wr * row[c]
        for r in range(26):
            for c in range(r):
                Hd[r, c] = Hd[c, r]
        H = H_out[m]
        for r in range(26):
            for c in range(26):
                H[r, c] = Hd[r, c]
            H[r, r] += P[m, r] + lat[m, r]
            D_out[m, r] = Hd[r, r]
            g[r] += P[m, r] * X[m, 27 + q1 + r]
        for p in range(q):
            g[7 + p] += lat[m, 7 + p] * lat[m, 7 + p] * X[m, 28 + p]


@jit
def pf_refine_terms(x, starts, rows, E, L, T, tilted, cam, vis, scale, z, P0, want, cost_out, g_out, H_out, rr_out):
    """The objective of the particle filter's refinement for the pose prior (``ParticleFilter._refine``) at poses
    x (m, 27), problem i held to its start ``starts[rows[i]]``: 1/2 |r|^2 + 1/2 d^T P0 d, d = x (-) start
    (``pose_difference``), r = scale (u_vis(x) - z) the weighted residuals (2 v,) of the visible keypoints
    ``vis`` (v,); rr_out the |r|^2 (m,). With ``want``, its gradient J^T r + P0 d (m, 26) and Gauss-Newton
    Hessian J^T J + diag(P0) (m, 26, 26), J the weighted residuals' Jacobian in the local increment
    (P0 = 0 gives the data terms alone). Reference: the objective of ``tests/reference/particle_filter.refine``.
    """
    n_vis = vis.shape[0]
    pose = np.empty((1, 27))
    uv = np.empty((1, 21, 2))
    J = np.zeros((1, 21, 2, 26))
    Jk = np.empty((2 * n_vis, 26))
    r = np.empty(2 * n_vis)
    d = np.empty(26)
    cs = np.empty((2, 20))
    Xk = np.empty((21, 3))
    W = np.empty((5, 4, 3))
    for m in range(x.shape[0]):
        pixels_of(x[m], E, L, T, tilted, cam, want, pose, uv, J, Xk, W, cs)
        rr = 0.0
        for j in range(n_vis):
            for dd in range(2):
                k = 2 * j + dd
                r[k] = scale[k] * (uv[0, vis[j], dd] - z[k])
                rr += r[k] * r[k]
        pose_difference(x[m], starts[rows[m]], d)
        prior = 0.0
        for c in range(26):
            prior += P0[c] * d[c] * d[c]
        rr_out[m] = rr
        cost_out[m] = 0.5 * rr + 0.5 * prior
        if not want:
            continue
        for j in range(n_vis):
            for dd in range(2):
                k = 2 * j + dd
                for c in range(26):
                    Jk[k, c] = scale[k] * J[0, vis[j], dd, c]
        g = g_out[m]
        H = H_out[m]
        g[:] = 0.0
        H[:, :] = 0.0
        # Row by row (each sum in the order of the rows; vectorises over b): a keypoint's row depends on
        # the global pose and its finger's angles only, so most products are zero and skipped.
        for k in range(2 * n_vis):
            row = Jk[k]
            rk = r[k]
            for a in range(26):
                ja = row[a]
                if ja == 0.0:
                    continue
                g[a] += ja * rk
                Ha = H[a]
                for b in range(a, 26):
                    Ha[b] += ja * row[b]
        for a in range(26):
            for b in range(a + 1, 26):
                H[b, a] = H[a, b]
            g[a] += P0[a] * d[a]
            H[a, a] += P0[a]


@jit
def pf_refine(starts, iterations, E, L, T, tilted, cam, vis, scale, z, P0, lower, upper, damping, shift, x_out,
              cost_out, g_out, H_out, rr_out):
    """``ParticleFilter._refine``: per start (m, 27), the best iterate x_out (m, 27) and its objective cost_out (m,) of
    ``iterations`` Gauss-Newton steps on ``pf_refine_terms`` (held to the start), as ``levenberg_marquardt`` takes
    them in its Gauss-Newton mode: (H + ``damping`` (diag(H) + ``shift``)) delta = -g, x = x (+) delta with the
    angles clipped to [lower, upper] (20,), every step taken, the start counting as an iterate, a problem done
    when a step leaves its objective exactly unchanged (ftol 0). g_out (m, 26), H_out (m, 26, 26), rr_out (m,):
    the data terms J^T r, J^T J and |r|^2 at x_out. Reference: ``tests/reference/particle_filter.refine``.

    ``views_refine`` of a rig of one camera (its sums over one view are that view's terms, bit for bit).
    """
    eye3, eye26 = np.eye(3), np.eye(26)
    views_refine(starts, iterations, E, L, T, tilted, cam.reshape(1, 4), eye3.reshape(1, 3, 3), np.zeros((1, 3)),
                 np.eye(4).reshape(1, 4, 4), eye26.reshape(1, 26, 26), eye26.reshape(1, 26, 26),
                 np.array([0, vis.shape[0]], dtype=np.int64), vis, scale, z, P0, lower, upper, damping, shift, x_out,
                 cost_out, g_out, H_out, rr_out)


# -- several cameras: the views' data concatenated camera by camera (the visible keypoints ``vis`` of view v
# are ``vis[offsets[v]:offsets[v + 1]]``, their weights and pixels ``scale``, ``z`` the rows 2 offsets[v] ..
# 2 offsets[v + 1]); view v sees the rig-frame pose through (``Rs[v]``, ``ts[v]``, ``lefts[v]`` the matrix of
# q -> q_R q, ``tracking.views``) and its increment's gradient and Hessian come back as B^T g, B^T H B (``Bs[v]``,
# ``BTs[v]`` = B^T). View 0 is the rig frame, and alone holds the pose to its start (P0).


@jit
def view_pose(x, R, t, left, out):
    """out (1, 27): the rig-frame pose x (27,) as a camera with extrinsics (R, t, left) sees it."""
    for i in range(27):
        out[0, i] = x[i]
    for a in range(3):
        out[0, a] = R[a, 0] * x[0] + R[a, 1] * x[1] + R[a, 2] * x[2] + t[a]
    for a in range(4):
        out[0, 3 + a] = left[a, 0] * x[3] + left[a, 1] * x[4] + left[a, 2] * x[5] + left[a, 3] * x[6]


@jit
def views_refine_terms(x, start, E, L, T, tilted, cams, Rs, ts, lefts, Bs, BTs, offsets, vis, scale, z, P0, want,
                       g_out, H_out):
    """The refinement's objective 1/2 sum_v |r_v|^2 + 1/2 d^T P0 d at pose x (1, 27) held to ``start`` (1, 27),
    returned with sum_v |r_v|^2; with ``want``, its gradient g_out (26,) and Gauss-Newton Hessian H_out (26, 26)
    in the rig-frame increment (``kernels.particle.pf_refine_terms`` per view)."""
    row = np.zeros(1, dtype=np.int64)
    xc = np.empty((1, 27))
    c1 = np.empty(1)
    r1 = np.empty(1)
    g1 = np.empty((1, 26))
    H1 = np.empty((1, 26, 26))
    none = np.zeros(26)
    cost = 0.0
    rr = 0.0
    if want:
        g_out[:] = 0.0
        H_out[:, :] = 0.0
    for v in range(cams.shape[0]):
        a, b = offsets[v], offsets[v + 1]
        if v == 0:
            pf_refine_terms(x, start, row, E, L, T, tilted, cams[0], vis[a:b], scale[2 * a:2 * b], z[2 * a:2 * b], P0,
                            want, c1, g1, H1, r1)
        else:
            view_pose(x[0], Rs[v], ts[v], lefts[v], xc)
            pf_refine_terms(xc, xc, row, E, L, T, tilted, cams[v], vis[a:b], scale[2 * a:2 * b], z[2 * a:2 * b], none,
                            want, c1, g1, H1, r1)
        cost += c1[0]
        rr += r1[0]
        if want:
            if v == 0:
                g_out += g1[0]
                H_out += H1[0]
            else:
                g_out += BTs[v] @ g1[0]
                H_out += BTs[v] @ (H1[0] @ Bs[v])
    return cost, rr


@jit
def views_refine(starts, iterations, E, L, T, tilted, cams, Rs, ts, lefts, Bs, BTs, offsets, vis, scale, z, P0, lower,
                 upper, damping, shift, x_out, cost_out, g_out, H_out, rr_out):
    """``kernels.particle.pf_refine`` over every view: per start (m, 27) the best iterate x_out and its objective
    cost_out of ``iterations`` Gauss-Newton steps on ``views_refine_terms`` ((H + damping (diag(H) + shift)) delta =
    -g, angles clipped to [lower, upper], every step taken, the start an iterate, done when a step leaves the
    objective exactly unchanged); g_out, H_out, rr_out the data terms at x_out."""
    x = np.empty((1, 27))
    trial = np.empty((1, 27))
    best = np.empty((1, 27))
    start = np.empty((1, 27))
    g1 = np.empty((1, 26))
    H1 = np.empty((1, 26, 26))
    mu = np.full(1, damping)
    free = np.ones((1, 26), dtype=np.bool_)
    sc = np.empty((1, 26))
    delta = np.empty((1, 26))
    none = np.zeros(26)
    for s in range(starts.shape[0]):
        for c in range(27):
            x[0, c] = starts[s, c]
            best[0, c] = starts[s, c]
            start[0, c] = starts[s, c]
        f, _ = views_refine_terms(x, start, E, L, T, tilted, cams, Rs, ts, lefts, Bs, BTs, offsets, vis, scale, z, P0,
                                  bool(False), g1[0], H1[0])
        best_f = f
        for _ in range(iterations):
            views_refine_terms(x, start, E, L, T, tilted, cams, Rs, ts, lefts, Bs, BTs, offsets, vis, scale, z, P0,
                               bool(True), g1[0], H1[0])
            for i in range(26):
                sc[0, i] = H1[0, i, i] + shift
            damped_step(H1, g1, mu, free, sc, delta)
            apply_increment(x, delta, trial)
            for i in range(20):
                trial[0, 7 + i] = min(max(trial[0, 7 + i], lower[i]), upper[i])
            ft, _ = views_refine_terms(trial, start, E, L, T, tilted, cams, Rs, ts, lefts, Bs, BTs, offsets, vis, scale,
                                       z, P0, bool(False), g1[0], H1[0])
            gain = f - ft
            for c in range(27):
                x[0, c] = trial[0, c]
            f = ft
            if ft < best_f:
                for c in range(27):
                    best[0, c] = trial[0, c]
                best_f = ft
            if gain == 0.0:  # levenberg_marquardt's freeze at ftol 0
                break
        for c in range(27):
            x_out[s, c] = best[0, c]
        cost_out[s] = best_f
        _, rr = views_refine_terms(best, best, E, L, T, tilted, cams, Rs, ts, lefts, Bs, BTs, offsets, vis, scale, z, none,
                                   bool(True), g_out[s], H_out[s])
        rr_out[s] = rr
