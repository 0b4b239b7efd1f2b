"""SIGINT and SIGTERM: one path out of a command (clean message, temporary files removed, exit 130 / 143).

Python turns Ctrl-C into ``KeyboardInterrupt`` but lets SIGTERM kill the process on the spot,
which leaves the temporary files of every output being written (``.NAME.PID.HEX.tmp``: an
18 MB .rrd in one try). ``install()`` makes both signals raise :class:`Interrupted` in the main
thread, so that every ``finally`` runs (``common.atomic.atomic_path`` removes its temporary
file, outputs stay as they were) and the CLI prints one line and exits ``128 + signal``. A
second signal while that cleanup runs takes the default action at once (the user insists);
``recorder dataset status`` then names what was left and ``recorder dataset clean`` removes it.
The CLIs install this before they import their commands, so an interrupt during the imports
(their first seconds) is just as clean.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Iterable
from types import FrameType
from typing import TypeVar

T = TypeVar("T")

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_HARD_EXIT: list[str] = []


class Interrupted(BaseException):
    """A SIGINT or SIGTERM arrived (a ``BaseException``, like ``KeyboardInterrupt``: no ``except Exception``
    swallows it)."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signal.Signals(signum).name)

    @property
    def exit_code(self) -> int:
        """``128 + signal``: 130 for SIGINT, 143 for SIGTERM, as a shell reports a process killed by it."""
        return 128 + self.signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


def _raise(signum: int, frame: FrameType | None) -> None:
    for sig in SIGNALS:  # the next one is not caught: cleanup must not make a process unkillable
        signal.signal(sig, _default)
    raise Interrupted(signum)


def _default(signum: int, frame: FrameType | None) -> None:
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def install() -> None:
    """Make SIGINT and SIGTERM raise ``Interrupted`` (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is threading.main_thread():
        for sig in SIGNALS:
            signal.signal(sig, _raise)


def restore() -> None:
    """Python's defaults again: SIGINT raises ``KeyboardInterrupt``, SIGTERM terminates."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def exit_hard_after_main(reason: str) -> None:
    """Ask the console script to end with ``os._exit`` once its output is flushed: a native library holds
    a thread that blocks the interpreter's exit for ever (a Rerun stream to a viewer that stopped
    answering blocks in its destructor). In-process callers of ``main(argv)`` are not affected."""
    _HARD_EXIT.append(reason)


_IN_JOB: list[bool] = []


def worker_signals() -> None:
    """Initializer of a pool's worker process (forked, so it inherits the parent's handlers).

    SIGINT is ignored: Ctrl-C reaches the whole process group, and the parent, which gets it
    too, decides (``stop_workers``). SIGTERM (from the parent) raises ``Interrupted`` inside a job
    run through ``in_worker``, so its temporary files go as the parent's do, and ends an idle
    worker at once (no traceback from a worker waiting on its queue)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_term)


def _worker_term(signum: int, frame: FrameType | None) -> None:
    # Stays installed: an Interrupted raised inside a finaliser or weakref callback is printed and
    # swallowed by Python, so ``stop_workers`` sends SIGTERM again to a worker still running.
    if _IN_JOB:
        raise Interrupted(signum)
    os._exit(128 + signum)


def in_worker(fn: Callable[..., T], *args: object, **kwargs: object) -> T:
    """``fn(*args, **kwargs)`` in a worker of ``worker_signals``: interrupted, it unwinds (every
    ``finally`` runs) and the worker exits ``128 + signal`` rather than take the next job."""
    _IN_JOB.append(True)
    try:
        return fn(*args, **kwargs)
    except Interrupted as interrupted:
        os._exit(interrupted.exit_code)
    finally:
        _IN_JOB.clear()


WORKER_GRACE_S = 10.0
"""Seconds a pool's worker has to unwind after SIGTERM (removing its temporary files) before it is killed."""


def stop_workers(processes: Iterable[object], reason: str) -> None:
    """Stop a pool's worker processes now (the parent was interrupted): SIGTERM to each, so that it
    unwinds (``in_worker``); wait for them up to ``WORKER_GRACE_S``; kill what is left. The pool
    itself is not joined (a worker stopped mid-queue-operation can leave its locks held for ever,
    which made ``Pool.terminate`` hang): the console script exits hard once its line is out."""
    alive = [p for p in processes if p.is_alive()]  # type: ignore[attr-defined]
    deadline = time.monotonic() + WORKER_GRACE_S
    while alive and time.monotonic() < deadline:
        for process in alive:  # again every few seconds: see _worker_term
            process.terminate()  # type: ignore[attr-defined]
        resend = min(deadline, time.monotonic() + _RESEND_S)
        for process in alive:
            process.join(max(0.0, resend - time.monotonic()))  # type: ignore[attr-defined]
        alive = [p for p in alive if p.is_alive()]  # type: ignore[attr-defined]
    for process in alive:
        process.kill()  # type: ignore[attr-defined]
        process.join(1.0)  # type: ignore[attr-defined]
    exit_hard_after_main(reason)


_RESEND_S = 3.0


def hard_exit_requested() -> bool:
    return bool(_HARD_EXIT)


def exit_quietly_on_signals() -> None:
    """After a console command finished: a late SIGINT or SIGTERM ends the process at once with
    ``128 + signal``, without a traceback (nothing is left to clean up)."""
    if threading.current_thread() is threading.main_thread():
        for sig in SIGNALS:
            signal.signal(sig, _exit_now)


def _exit_now(signum: int, frame: FrameType | None) -> None:
    os._exit(128 + signum)
