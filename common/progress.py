"""Progress of long work, on stderr: the one progress display of every long command.

``progress(total, desc, unit)`` is a tqdm bar where stderr is a terminal, and ``LineProgress``
where it is a file or a pipe (CI logs, ``nohup``, a job scheduler): there a bar would print
nothing (tqdm's ``disable=None``) or a mess of carriage returns, so a line is printed every
``LINE_EVERY_S`` seconds (done, share, elapsed, estimated time left) and, if any was, one when the
work ends: a 30-minute experiments report shows it is alive, a 2-second run stays quiet.
``show=False`` (``--json`` output, library callers that report on their own) shows nothing.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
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


def _scaled(n: float) -> str:
    """``n`` with an SI prefix, as tqdm's ``unit_scale`` writes it: 1234567 -> 1.23M."""
    for prefix in ("", "k", "M", "G", "T"):
        if abs(n) < 999.5:
            return f"{n:.3g}{prefix}" if prefix else f"{n:g}"
        n /= 1000
    return f"{n:.3g}P"


class LineProgress:
    """tqdm's ``update``/``set_postfix``/``close`` as plain progress lines (context manager).

    ``unit_scale``: counts with an SI prefix and the unit as is (bytes: ``1.2G/3.4GB``), else plain
    counts and the unit pluralised (``2/10 runs``). ``clock``: seconds, monotonic (tests pass their own).
    """

    def __init__(self, total: int | None, desc: str, unit: str, *, file: IO[str] | None = None,
                 every_s: float = LINE_EVERY_S, clock: Callable[[], float] = time.monotonic,
                 unit_scale: bool = False) -> None:
        self.total, self.desc, self.unit, self.unit_scale = total, desc, unit, unit_scale
        self.n = 0
        self._file = file if file is not None else sys.stderr
        self._every = every_s
        self._clock = clock
        self._start = self._last = clock()
        self._postfix = ""
        self._closed = False
        self._printed = False
        self._lock = threading.Lock()  # recorder dataset hashes on threads, each updating the one display

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _line(self, *, done: bool = False) -> None:
        elapsed = self._clock() - self._start
        if self.unit_scale:
            count = f"{_scaled(self.n)}/{_scaled(self.total)}" if self.total else _scaled(self.n)
            text = f"{self.desc}: {count}{self.unit}"
        else:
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
        with self._lock:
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


class _Hidden:
    """What ``progress(..., show=False)`` gives: the same calls, nothing shown."""

    n = 0

    def __enter__(self) -> _Hidden:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, values: Mapping[str, Any] | None = None, refresh: bool = True, **more: Any) -> None:
        pass

    def close(self) -> None:
        pass


def progress(total: int | None, desc: str, unit: str, *, show: bool = True, file: IO[str] | None = None,
             unit_scale: bool = False, every_s: float = LINE_EVERY_S,
             clock: Callable[[], float] = time.monotonic) -> Any:
    """The progress of long work: use ``update(n)``, ``set_postfix``, ``close`` (or ``with``).

    Parameters
    ----------
    total : int, optional
        How many units the work has (None: not known, counts only).
    desc, unit : str
        What the work is (``"sweep"``) and what it counts (``"run"``; ``"B"`` with ``unit_scale``).
    show : bool
        False: nothing is shown (``--json`` output; callers that report on their own).
    file : text stream, optional
        Where it goes (default: stderr); a terminal gets a tqdm bar, anything else ``LineProgress``.
    unit_scale : bool
        Counts with SI prefixes (bytes).
    every_s, clock : optional
        Off a terminal: seconds between lines, and the clock they are measured on (tests pass their own).
    """
    if not show:
        return _Hidden()
    stream = file if file is not None else sys.stderr
    try:
        terminal = stream.isatty()
    except (AttributeError, ValueError):
        terminal = False
    if terminal:
        from tqdm import tqdm

        # leave=False: the bar goes when the work ends; the command's own last line says what was done.
        return tqdm(total=total, desc=desc, unit=unit, file=stream, leave=False, unit_scale=unit_scale)
    return LineProgress(total, desc, unit, file=stream, every_s=every_s, clock=clock, unit_scale=unit_scale)


def counted(items: Iterable[Any], bar: Any) -> Iterator[Any]:
    """``items``, one ``bar.update(1)`` after each; the bar closed at the end (or when the loop stops early)."""
    try:
        for item in items:
            yield item
            bar.update(1)
    finally:
        bar.close()
