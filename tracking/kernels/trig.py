"""cos and sin in compiled code: the hand model's kernels take a pose's 20 angles through ``sincos``.

==================  =======================================================================
kernel              reference
==================  =======================================================================
``sincos``          libm's ``cos`` and ``sin`` (numpy's), within 1 ulp (``tests/test_kernels.py``)
==================  =======================================================================
"""

from __future__ import annotations

import math

from handreplay.tracking.kernels.jit import jit

# fdlibm's kernels (__kernel_sin, __kernel_cos: minimax polynomials on [-pi/4, pi/4], error
# below 1 ulp) after a Cody-Waite reduction by pi/2 in three parts: within 1 ulp of libm for
# |x| < 1000 (tests/test_kernels.py), libm beyond.
# Written without calls or data-dependent branches, the loop over a pose's 20 angles compiles
# to SIMD code: libm's scalar cos and sin took two thirds of FK + projection.
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_PIO2_1, _PIO2_2, _PIO2_2T = 1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624879595063154e-21
_INVPIO2 = 6.36619772367581382433e-01
_REDUCE_MAX = 1.0e3  # beyond this |x| the reduction's rounding reaches 2 ulp: libm takes over


@jit
def sincos(a, c, s):
    """c, s = cos(a), sin(a) for a 1-d array (within 1 ulp of libm)."""
    n = a.shape[0]
    for i in range(n):
        x = a[i]
        k = math.floor(x * _INVPIO2 + 0.5)
        r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_2T
        z = r * r
        sn = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
        hz = 0.5 * z
        w = 1.0 - hz
        cn = w + (((1.0 - w) - hz) + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))))
        q = k - 4.0 * math.floor(k * 0.25)  # quadrant 0..3
        odd = q == 1.0 or q == 3.0
        bc = sn if odd else cn
        bs = cn if odd else sn
        c[i] = -bc if (q == 1.0 or q == 2.0) else bc
        s[i] = -bs if q >= 2.0 else bs
    for i in range(n):
        if not abs(a[i]) < _REDUCE_MAX:  # also inf and nan: libm gives nan
            c[i] = math.cos(a[i])
            s[i] = math.sin(a[i])
