"""The outputs of a run as one kind of thing: a ``Sink`` gets every frame, the smoothed frames and the end.

``replay.pipeline.execute`` holds the run's sinks in a list (the run file, its Foxglove views,
the Rerun log, the smoothing) and knows nothing of what each does with what it gets:

- ``add(result)``: every frame's result, in frame order, to every sink in list order
  (``replay.runner.replay_frames``);
- ``add_smoothed(frame)``: every smoothed frame, from the smoothing sink, to the sinks before it;
- ``close()``: the frames are over: flush what is buffered, run a backward pass;
- ``finish(summary)``: the run is over, with its totals (``replay.runner.Summary``).

``close`` and ``finish`` go to the sinks in reverse order (``end_run``), last added first, as an
``ExitStack`` unwinds: a sink that feeds those before it (the smoothing sink's smoothed frames,
emitted by its backward pass) or adds to the summary (the backward pass's time) ends before
them, and the run file, first in the list, stores the summary last. ``BaseSink`` gives the no-op
defaults; ``RunFileSink`` makes the run writer (``formats.run_file``, a layer below this one) a sink.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

from handreplay.formats.run_file import FrameResult, RunWriter, SmoothedFrame

if TYPE_CHECKING:
    from handreplay.replay.runner import Summary


class Sink(Protocol):
    """One output of a run (module docstring)."""

    def add(self, result: FrameResult) -> None:
        """One frame's result."""

    def add_smoothed(self, frame: SmoothedFrame) -> None:
        """One smoothed frame (``replay run --smooth``)."""

    def close(self) -> None:
        """No frame comes after this: flush, run a backward pass."""

    def finish(self, summary: Summary) -> None:
        """The run ended with these totals; a sink may add its own for the sinks before it."""


class BaseSink:
    """No-op defaults of every ``Sink`` method, for a sink to override what it cares about."""

    def add(self, result: FrameResult) -> None:
        return None

    def add_smoothed(self, frame: SmoothedFrame) -> None:
        return None

    def close(self) -> None:
        return None

    def finish(self, summary: Summary) -> None:
        return None


class RunFileSink(BaseSink):
    """The run writer as a sink: frames and smoothed frames as they come, the summary at the end.

    ``timings``: store the speeds in the summary (``Summary.to_dict``); without them identical runs
    give identical bytes.
    """

    def __init__(self, writer: RunWriter, *, timings: bool) -> None:
        self.writer = writer
        self.timings = timings

    def add(self, result: FrameResult) -> None:
        self.writer.add(result)

    def add_smoothed(self, frame: SmoothedFrame) -> None:
        self.writer.add_smoothed(frame)

    def finish(self, summary: Summary) -> None:
        self.writer.finish(summary.to_dict(timings=self.timings))


def end_run(sinks: Sequence[Sink], summary: Summary) -> None:
    """``close`` every sink, then ``finish`` every sink, each in reverse order (module docstring)."""
    for sink in reversed(sinks):
        sink.close()
    for sink in reversed(sinks):
        sink.finish(summary)


__all__ = ["BaseSink", "RunFileSink", "Sink", "end_run"]
