"""The decorator every kernel is compiled with: numba's ``njit``, cached on disk, stale when a callee changes.

The package docstring says where the cache lives and when each process compiles instead.
"""

from __future__ import annotations

from typing import Any

import numba
from numba.core.caching import NullCache
from numba.core.registry import CPUDispatcher


def jit(fn):
    """``numba.njit(cache=True)``; without a usable cache folder, compiled in every process.

    numba raises RuntimeError at decoration when no cache location is writable (neither the
    ``__pycache__`` beside the kernel's module, nor numba's user-wide cache folder, nor
    ``NUMBA_CACHE_DIR``); the kernel then still works, compiled on first use in each process.
    ``error_model="numpy"``: a division by zero gives inf or nan as in numpy, not an exception.
    The cache is keyed on the kernels ``fn`` calls as well (``_key_on_callees``).
    """
    try:
        kernel = numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError:
        return numba.njit(cache=False, nogil=True, error_model="numpy")(fn)
    _key_on_callees(kernel)
    return kernel


def _key_on_callees(kernel: CPUDispatcher) -> None:
    """Make ``kernel``'s disk cache stale whenever a kernel it calls changes, in whatever module.

    numba checks a cached kernel against a hash of its own module's source only, yet the machine
    code it caches has its callees compiled in: after an edit of ``hand.chain`` the cached
    ``particle.pf_refine`` would go on running the old chain (when one file held every kernel,
    any edit made all of them stale). The stamp numba stores and compares becomes the module's
    hash with the stamps of the kernels ``kernel`` calls, which hold their own callees' (a module
    is compiled after the modules it imports), so that an edit anywhere below a kernel recompiles
    it. Where a callee has no disk cache, or numba keeps its stamp elsewhere (``numba<1`` is
    pinned; ``tests/test_kernels.py`` checks the invalidation), ``kernel`` is not cached either.
    """
    py_func = kernel.py_func
    callees = [py_func.__globals__.get(name) for name in py_func.__code__.co_names]
    callees = [c for c in callees if isinstance(c, CPUDispatcher)]
    if not callees:
        return
    dispatchers: list[Any] = [kernel, *callees]  # numba's private cache objects (numba < 1 is pinned)
    try:
        cache_file = dispatchers[0]._cache._cache_file
        stamps = tuple(callee._cache._cache_file._source_stamp for callee in dispatchers[1:])
        cache_file._source_stamp = (cache_file._source_stamp, stamps)
    except AttributeError:
        dispatchers[0]._cache = NullCache()
