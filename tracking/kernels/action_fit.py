"""The LM tracker's action fits in compiled code (``LMTracker._fit_actions``).

====================================  ===================================================
kernel                                reference
====================================  ===================================================
``action_fit_terms``                  the linearised action fits' objective, tested through the
                                      LM tracker (``tests/test_lm_tracker.py``)
====================================  ===================================================
"""

from __future__ import annotations

import numpy as np

from handreplay.tracking.kernels.jit import jit
from handreplay.tracking.kernels.motion import segment


@jit
def action_fit_terms(x, ids, table, n_frames, F, G0, b0, c0, theta0, dg0, w_g, w_mu, mu_centre, info, a_hat, w_e,
                     centre, want, cost_out, g_out, H_out, T_out):
    """The linearised action fits of ``LMTracker._fit_actions`` for problems x (m, 6 + 1 + q + 20).

    Unknowns x = (dg, mu, a, e): angles pose_k(mu, a) + e (stacked tables as ``action_pose``), the
    data term c0 + 2 b0^T D + D^T G0 D with D = (dg, angles - theta0) (the free fit's Gauss-Newton
    model), priors w_g |dg0 + dg|^2, w_mu (mu - mu_centre)^2, |a|^2 + (a - a_hat)^T info (a - a_hat),
    w_e |e - centre|^2, all halved. Writes the objective (m,) and, with ``want``, its gradient (m, n),
    Gauss-Newton Hessian (m, n, n) and T (m, 26, n) = d D / d x. The phase derivative is 0 outside [0, 1].
    """
    m_count = x.shape[0]
    q = a_hat.shape[1]
    n = 6 + 1 + q + 20
    ia = 7
    ie = 7 + q
    q1 = q + 1
    D = np.empty(26)
    gi = np.empty(26)
    GT = np.empty((20, q + 1))
    for m in range(m_count):
        k = ids[m]
        mu = x[m, 6]
        nf1 = n_frames[k] - 1
        j, t = segment(n_frames[k], mu)
        r0 = table[k * F + j]
        r1 = table[k * F + j + 1]
        inside = 0.0 <= mu <= 1.0
        T = T_out[m]
        if want:
            for i in range(26):
                for c in range(n):
                    T[i, c] = 0.0
            for i in range(6):
                T[i, i] = 1.0
        for d in range(20):
            y0 = r0[d * q1]
            y1 = r1[d * q1]
            for c in range(1, q1):
                y0 += r0[d * q1 + c] * x[m, ia + c - 1]
                y1 += r1[d * q1 + c] * x[m, ia + c - 1]
            theta = y0 + t * (y1 - y0)
            D[6 + d] = theta + x[m, ie + d] - theta0[d]
            if want:
                dmu = 0.0
                if inside:
                    dmu = nf1 * (r1[d * q1] - r0[d * q1])
                    for c in range(1, q1):
                        dmu += nf1 * (r1[d * q1 + c] - r0[d * q1 + c]) * x[m, ia + c - 1]
                T[6 + d, 6] = dmu
                for c in range(1, q1):
                    T[6 + d, 6 + c] = r0[d * q1 + c] + t * (r1[d * q1 + c] - r0[d * q1 + c])
                T[6 + d, ie + d] = 1.0
        for i in range(6):
            D[i] = x[m, i]
        # data: c0 + 2 b0.D + D G0 D
        rr = c0
        for i in range(26):
            acc = b0[i]
            for l in range(26):
                acc += G0[i, l] * D[l]
            gi[i] = acc
            rr += (b0[i] + acc) * D[i]
        cost = 0.5 * rr
        # priors
        for i in range(6):
            v = dg0[i] + x[m, i]
            cost += 0.5 * w_g[i] * v * v
        dm = mu - mu_centre[m]
        cost += 0.5 * w_mu * dm * dm
        for p in range(q):
            ap = x[m, ia + p]
            da = 0.0
            for r in range(q):
                da += info[m, p, r] * (x[m, ia + r] - a_hat[m, r])
            cost += 0.5 * (ap * ap + (ap - a_hat[m, p]) * da)
            if want:
                g_out[m, ia + p] = ap + da
        for d in range(20):
            de = x[m, ie + d] - centre[m, d]
            cost += 0.5 * w_e * de * de
            if want:
                g_out[m, ie + d] = w_e * de
        cost_out[m] = cost
        if not want:
            continue
        for i in range(6):
            g_out[m, i] = w_g[i] * (dg0[i] + x[m, i])
        g_out[m, 6] = w_mu * dm
        # Gradient T^T gi and Hessian T^T G0 T by blocks: T = [I 0 0; 0 dtheta I] with dtheta (20, 1 + q)
        # in columns 6 .. ie of rows 6 .. 26 (G0 = [Ggg Ggt; Gtg Gtt]).
        H = H_out[m]
        for c in range(6):
            g_out[m, c] += gi[c]
        for c in range(q1):
            acc = 0.0
            for d in range(20):
                acc += T[6 + d, 6 + c] * gi[6 + d]
            g_out[m, 6 + c] += acc
        for d in range(20):
            g_out[m, ie + d] += gi[6 + d]
        for d in range(20):  # GT = Gtt dtheta (20, 1 + q), and Ggt dtheta (6, 1 + q)
            for c in range(q1):
                acc = 0.0
                for l in range(20):
                    acc += G0[6 + d, 6 + l] * T[6 + l, 6 + c]
                GT[d, c] = acc
        for i in range(6):
            for c in range(6):
                H[i, c] = G0[i, c]
            for c in range(q1):
                acc = 0.0
                for l in range(20):
                    acc += G0[i, 6 + l] * T[6 + l, 6 + c]
                H[i, 6 + c] = acc
            for d in range(20):
                H[i, ie + d] = G0[i, 6 + d]
        for r in range(q1):
            for c in range(r, q1):
                acc = 0.0
                for d in range(20):
                    acc += T[6 + d, 6 + r] * GT[d, c]
                H[6 + r, 6 + c] = acc
            for d in range(20):
                H[6 + r, ie + d] = GT[d, r]
        for d in range(20):
            for l in range(d, 20):
                H[ie + d, ie + l] = G0[6 + d, 6 + l]
        for i in range(6):
            H[i, i] += w_g[i]
        H[6, 6] += w_mu
        for p in range(q):
            H[ia + p, ia + p] += 1.0
            for r in range(p, q):
                H[ia + p, ia + r] += info[m, p, r]
        for d in range(20):
            H[ie + d, ie + d] += w_e
        for r in range(n):
            for c in range(r):
                H[r, c] = H[c, r]
