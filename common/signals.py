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
from types import FrameType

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
