"""Hand items over at the pace they were recorded, dropping those a slow consumer missed (``--realtime``).

A live camera delivers frame i at ``t0 + times[i]``, whether or not the tracker is ready. The
consumer of ``Pacer.pace`` asks for its next frame when it is done with the last one; it then gets
the newest frame delivered by now (every older one it never took is dropped), or, when none is
new, waits for the next to arrive. That is a camera with a one-frame buffer that the newest frame
overwrites: latency stays one frame's work, never a growing queue.

The decision is the pure function ``is_stale``; ``Pacer`` applies it with a clock and a sleep that
tests replace (``tests/test_pacing.py`` drives it with a fake clock). Wall-clock pacing makes a run
depend on the machine's speed and load: which frames drop is not a function of the seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


def is_stale(next_due_ns: int, elapsed_ns: int) -> bool:
    """Whether the frame on hand is stale when the consumer asks: the one after it, due ``next_due_ns``
    after the first frame, has already arrived ``elapsed_ns`` after the first frame was handed over."""
    return next_due_ns <= elapsed_ns


def simulate(times_ns: Iterable[int], work_ns: Callable[[int], int]) -> tuple[list[int], list[int]]:
    """(frames handed over, frames dropped) when frame i is due at ``times_ns[i]`` (the first at 0) and
    taking frame i keeps the consumer busy ``work_ns(i)``: ``Pacer``'s policy with a perfect clock."""
    times = list(times_ns)
    taken: list[int] = []
    dropped: list[int] = []
    now, i = 0, 0
    while i < len(times):
        while i + 1 < len(times) and is_stale(times[i + 1] - times[0], now):
            dropped.append(i)
            i += 1
        now = max(now, times[i] - times[0])  # wait for it to arrive
        taken.append(i)
        now += work_ns(i)
        i += 1
    return taken, dropped


class Pacer(Generic[T]):
    """``pace(items, time_ns)`` yields items at their recorded times; ``dropped`` lists those skipped.

    ``clock()`` gives nanoseconds (monotonic), ``sleep(seconds)`` waits: ``time.monotonic_ns`` and
    ``time.sleep`` unless a test gives others. The first item is handed over at once, and the clock
    counts from it.
    """

    def __init__(self, clock: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], object] = time.sleep) -> None:
        self._clock = clock
        self._sleep = sleep
        self.dropped: list[T] = []
        self.handed: int = 0
        self.waited_ns: int = 0
        """Total time spent waiting for items to be due (the consumer was ahead)."""

    def pace(self, items: Iterable[T], time_ns: Callable[[T], int]) -> Iterator[T]:
        source = iter(items)
        pending = next(source, None)
        if pending is None:
            return
        origin = time_ns(pending)
        start: int | None = None
        while pending is not None:
            now = self._clock()
            start = now if start is None else start
            elapsed = now - start
            following = next(source, None)
            while following is not None and is_stale(time_ns(following) - origin, elapsed):
                self.dropped.append(pending)
                pending, following = following, next(source, None)
            wait = time_ns(pending) - origin - elapsed
            if wait > 0:
                self.waited_ns += wait
                self._sleep(wait / 1e9)
            self.handed += 1
            yield pending
            pending = following
