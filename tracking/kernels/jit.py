"""The decorator every kernel is compiled with: numba's ``njit``, cached on disk, stale when a callee changes.

The package docstring says where the cache lives and when each process compiles instead. Compiling
takes seconds a kernel, tens of seconds for a tracker's kernels, so this module also keeps account
of it: ``compile_seconds()`` (the process's time spent compiling so far, so that a run can leave it
out of its compute times), ``uncached_kernels()`` (how many kernels would compile on first use, of
all or of those a tracker calls, to announce how long that takes) and ``on_compile`` (a callback
before the first compile in a block).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Collection, Iterator
from contextlib import contextmanager
from typing import Any

import numba
from numba.core import event
from numba.core.caching import NullCache
from numba.core.registry import CPUDispatcher

COMPILE_SECONDS_PER_KERNEL = 1.0
"""Typical seconds numba takes to compile one kernel a tracker calls, with its callees (pf calls 21:
about 24 s on an idle core, 80 s at a load of 8 on 2 cores; lm 16: 14 s; lm-free 8: about 6 s); what
the announcement of a first use's compile multiplies the tracker's kernels to compile by."""

_KERNELS: list[CPUDispatcher] = []
"""Every kernel ``jit`` made, in the order their modules were imported."""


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
        kernel = numba.njit(cache=False, nogil=True, error_model="numpy")(fn)
    else:
        _key_on_callees(kernel)
    _KERNELS.append(kernel)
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


class _CompileClock(event.Listener):
    """numba's ``numba:compile`` events (a cache miss being compiled; a load from the disk cache sends
    none) summed into seconds. Events nest (a kernel compiles its callees inside its own compile), so
    only the outermost one counts, per thread."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.compiled = 0
        self._local = threading.local()
        self._hooks: list[Callable[[], None]] = []

    def on_start(self, ev: event.Event) -> None:
        depth = getattr(self._local, "depth", 0)
        if depth == 0:
            hooks, self._hooks = self._hooks, []
            for hook in hooks:  # before the clock starts: an announcement is not compile time
                hook()
            self._local.t0 = time.perf_counter()
        self._local.depth = depth + 1
        self.compiled += 1

    def on_end(self, ev: event.Event) -> None:
        self._local.depth -= 1
        if self._local.depth == 0:
            self.seconds += time.perf_counter() - self._local.t0


_CLOCK = _CompileClock()
event.register("numba:compile", _CLOCK)  # at import: before any kernel exists, hence before any compiles


def compile_seconds() -> float:
    """Seconds this process has spent compiling kernels so far (loads from the disk cache not included)."""
    return _CLOCK.seconds


def compiled_count() -> int:
    """Kernel signatures this process has compiled so far, callees included."""
    return _CLOCK.compiled


@contextmanager
def on_compile(callback: Callable[[], None]) -> Iterator[None]:
    """Call ``callback`` once, just before the first kernel compiles within the block (not at all if none does)."""
    _CLOCK._hooks.append(callback)
    try:
        yield
    finally:
        if callback in _CLOCK._hooks:
            _CLOCK._hooks.remove(callback)


def kernel_name(kernel: CPUDispatcher) -> str:
    """``module.kernel`` (``"particle.pf_refine"``): how ``tracking.registry.reached_kernels`` names a kernel."""
    return f"{kernel.py_func.__module__.rsplit('.', 1)[-1]}.{kernel.py_func.__name__}"


def _callees(kernel: CPUDispatcher) -> list[CPUDispatcher]:
    """The kernels ``kernel`` calls (the globals its code names that are kernels), as ``_key_on_callees`` finds them."""
    py_func = kernel.py_func
    found = [py_func.__globals__.get(name) for name in py_func.__code__.co_names]
    return [c for c in found if isinstance(c, CPUDispatcher)]


def with_callees(names: Collection[str]) -> set[str]:
    """``names`` (``kernel_name``s) and every kernel they call, directly or not: what compiles with them."""
    by_name = {kernel_name(kernel): kernel for kernel in _KERNELS}
    out: set[str] = set()
    todo = [name for name in names if name in by_name]
    while todo:
        name = todo.pop()
        if name not in out:
            out.add(name)
            todo += [kernel_name(c) for c in _callees(by_name[name])]
    return out


def pending_kernels(names: Collection[str] | None = None) -> list[str]:
    """The kernels defined so far that would compile on their first use in this process: neither compiled in it
    yet nor in the disk cache for their current source and this machine. ``names``: only those, e.g. the kernels
    a tracker calls (``tracking.registry.reached_kernels``); their callees compile inside them (and a changed
    callee makes its callers stale, ``_key_on_callees``), so they are not counted apart."""
    chosen = None if names is None else set(names)
    return [kernel_name(kernel) for kernel in _KERNELS
            if (chosen is None or kernel_name(kernel) in chosen) and not kernel.overloads and not _cached(kernel)]


def uncached_kernels(names: Collection[str] | None = None) -> int:
    """How many kernels ``pending_kernels(names)`` names."""
    return len(pending_kernels(names))


def _cached(kernel: CPUDispatcher) -> bool:
    """Whether ``kernel``'s disk cache holds machine code of its current source for this machine (numba's
    private cache objects, as ``_key_on_callees``; numba < 1 is pinned): its index is empty when stale."""
    dispatcher: Any = kernel  # numba's private attributes, which its stubs do not declare
    try:
        index = dispatcher._cache._cache_file._load_index()
        magic = dispatcher.targetctx.codegen().magic_tuple()
    except Exception:  # NullCache (no writable cache folder), an unreadable index: it compiles (numba's own check)
        return False
    return any(key[1] == magic for key in index)
