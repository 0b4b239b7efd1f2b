"""Compiled (numba) kernels, one module a domain; this package loads each on its first use.

======================  ===================================================================
module                  kernels
======================  ===================================================================
``trig``                ``sincos``: cos and sin of a pose's angles, within 1 ulp of libm
``hand``                the hand model: FK, projection, Jacobians, ``apply_increment`` and its
                        inverse ``pose_difference``
``likelihood``          the keypoint likelihood (``keypoint_fit``)
``least_squares``       the LM core's algebra (``levenberg_marquardt``)
``motion``              the motion models' key-frame tables (``MotionModel.pose``)
``particle``            the particle filter's step and its refinement for the pose prior
``action_fit``          the LM tracker's action fits
``pose_filter``         the pose prior's Kalman filter and its regimes (``pose_prior``,
                        ``prior_fusion``)
======================  ===================================================================

Each kernel is the compiled twin of a numpy reference, which stays the definition and the
test oracle: the references live in ``tests/reference/`` (one module a production module),
apart from the few that production code also runs as a fallback, which stay beside their
kernel's wrapper; every module's docstring has the table of its kernels and references, and
``tests/test_kernels.py`` compares each kernel with its reference.

The numpy versions batch over poses with elementwise array operations; these loop over
poses and joints in compiled code, so that a call on a handful of poses (a tracker's model
means, one pose in an optimiser's callback) costs microseconds instead of the ~100 numpy
calls of the reference, and a call on 1000 particles does one pass over memory. Results
agree with the references to rounding (a few 1e-16 m; the references use the half-angle
tangent for cos and sin).

The kernels take the shape's constants as arrays (``hand_model._Kinematics``: ``E`` (21, 3)
rest axes, bases and wrist; ``L`` (5, 3) bone lengths; ``T`` (2, 5, 3, 3) joint tilts and
whether any is non-zero) and the camera as ``(fx, fy, cx, cy)``; the wrappers in
``hand_model``, ``keypoint_fit`` and the trackers convert and check arguments. Pure numerics:
no I/O.

Compilation (``jit``): numba compiles each kernel on its first call (seconds) and caches the
machine code on disk (``cache=True``): in the ``__pycache__`` folder beside its module when
that is writable, else (a read-only site-packages) in numba's user-wide cache folder
(``$XDG_CACHE_HOME/numba``, by default ``~/.cache/numba``); ``NUMBA_CACHE_DIR`` overrides
both. A later process loads a kernel from the cache in milliseconds. Where no cache folder
is writable at all, each process compiles the kernels it uses (``tests/test_kernels.py``
runs both cases). A cached kernel is stale when its module or any kernel it calls, in
whatever module, has changed (``jit``): an edit of ``hand.chain`` recompiles the particle
filter's kernels too. A kernel calls another with ``bool(False)``, ``int(0)``, never a bare
constant: numba types a constant argument as a literal and compiles the callee (and its own
callees) once more for each literal value, which cost pf's first run 8 of its 33 s of compiling
(``tests/test_kernels.py`` checks that every tracker's run leaves each kernel one signature).

Loading: nothing is compiled at import, and importing this package imports neither numba nor
a kernel module. ``kernels.hand`` (any module of the table) imports that module, and numba,
on its first use: the wrappers call ``kernels.<module>.<kernel>(...)``, so that a process
that never computes kinematics never pays for numba.
"""

from __future__ import annotations

import importlib
from types import ModuleType

MODULES = ("trig", "hand", "likelihood", "least_squares", "motion", "particle", "action_fit", "pose_filter")
"""The kernel modules, one a domain (the table above)."""


def __getattr__(name: str) -> ModuleType:
    """Import a kernel module on its first use (PEP 562); later uses find it as an attribute."""
    if name in MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["MODULES"]
