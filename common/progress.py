"""Progress of long work, on stderr: a tqdm bar on a terminal, plain lines where stderr is not one.

Where stderr is a file or a pipe (CI logs, ``nohup``, a job scheduler) a bar would print nothing
(tqdm's ``disable=None``) or a mess of carriage returns; ``progress`` then prints a line every
``LINE_EVERY_S`` seconds (done, share, elapsed, estimated time left) and, if it printed any, one
when the work ends: a 30-minute ``replay experiments`` shows it is alive, a 2-second run stays quiet.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping
from typing import IO, Any

LINE_EVERY_S = float(os.environ.get("HANDREPLAY_PROGRESS_S", "30"))
"""Seconds between progress lines off a terminal (environment ``HANDREPLAY_PROGRESS_S``)."""


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes}m{seconds:02d}s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m"


class LineProgress:
    """tqdm's ``update``/``set_postfix``/``close`` as plain progress lines (context manager)."""

    def __init__(self, total: int | None, desc: str, unit: str, *, file: IO[str] | None = None,
                 every_s: float = LINE_EVERY_S, clock: Any = time.monotonic) -> None:
        self.total, self.desc, self.unit = total, desc, unit
        self.n = 0
        self._file = file if file is not None else sys.stderr
        self._every = every_s
        self._clock = clock
        self._start = self._last = clock()
        self._postfix = ""
        self._closed = False
        self._printed = False

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _line(self, *, done: bool = False) -> None:
        elapsed = self._clock() - self._start
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        text = f"{self.desc}: {count} {self.unit}{'s' if (self.total or self.n) != 1 else ''}"
        if done:
            text += f" in {_duration(elapsed)}"
        else:
            if self.total:
                text += f" ({100 * self.n / self.total:.0f}%)"
            text += f", {_duration(elapsed)} elapsed"
            if self.total and 0 < self.n < self.total:
                text += f", about {_duration(elapsed * (self.total - self.n) / self.n)} left"
        if self._postfix:
            text += f" [{self._postfix}]"
        print(text, file=self._file, flush=True)
        self._printed = True

    def update(self, n: int = 1) -> None:
        self.n += n
        now = self._clock()
        if now - self._last >= self._every and not (self.total and self.n >= self.total):
            self._last = now
            self._line()

    def set_postfix(self, values: Mapping[str, Any] | None = None, refresh: bool = True, **more: Any) -> None:
        items = {**(values or {}), **more}
        self._postfix = ", ".join(f"{k} {v}" for k, v in items.items())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._printed:
                self._line(done=True)


def progress(total: int | None, desc: str, unit: str, *, file: IO[str] | None = None, leave: bool = False,
             unit_scale: bool = False) -> Any:
    """A progress bar on a terminal, else ``LineProgress``: use ``update(n)``, ``set_postfix``, ``close``."""
    stream = file if file is not None else sys.stderr
    try:
        terminal = stream.isatty()
    except (AttributeError, ValueError):
        terminal = False
    if terminal:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, file=stream, leave=leave, unit_scale=unit_scale)
    return LineProgress(total, desc, unit, file=stream)
