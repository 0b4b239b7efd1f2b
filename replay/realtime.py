"""``replay run --realtime``: replay a recording at its own rate, dropping the frames a slow tracker misses.

The frames of the run's range go through a ``common.pacing.Pacer``: each is handed to the tracker
no earlier than its recorded time after the first, and a frame whose successor has already arrived
when the tracker asks is dropped, as a live camera's would be. The dropped frames have no estimate
in the run file; the summary record lists them (``realtime``, schemas/RUNS.md). Which frames drop
depends on the machine and its load, not on the seed: a realtime run is not reproducible bit for
bit, unlike every other run.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING, Any

from handreplay.common.pacing import Pacer
from handreplay.formats.recording_io import Frame
from handreplay.formats.run_file import RunWriter
from handreplay.replay.sinks import RunFileSink

if TYPE_CHECKING:
    from handreplay.replay.runner import Summary

SHOWN_DROPS = 10
"""Dropped frames the note after the run names (the summary record lists them all)."""


def paced_frames(frames: Iterable[Frame], frame_range: tuple[int, int], pacer: Pacer[Frame]) -> Iterator[Frame]:
    """The frames of ``frame_range`` at their recorded pace (the frames before it are not waited for)."""
    start, stop = frame_range
    return pacer.pace((f for f in frames if start <= f.index < stop), lambda f: int(f.timestamp_ns))


def realtime_record(pacer: Pacer[Frame]) -> dict[str, Any]:
    """The summary's ``realtime`` record: frames handed to the tracker and those dropped, with the time
    spent waiting for frames to be due (the tracker was ahead)."""
    return {"frames_tracked": pacer.handed, "dropped_frames": len(pacer.dropped),
            "dropped": [f.index for f in pacer.dropped], "waited_seconds": pacer.waited_ns / 1e9}


def realtime_note(pacer: Pacer[Frame]) -> str:
    """One line for the user after a realtime run."""
    dropped = [f.index for f in pacer.dropped]
    if not dropped:
        return f"realtime: no frame dropped ({pacer.handed} frames at the recording's pace)"
    shown = ", ".join(map(str, dropped[:SHOWN_DROPS])) + (", ..." if len(dropped) > SHOWN_DROPS else "")
    return (f"realtime: {len(dropped)} of {len(dropped) + pacer.handed} frames dropped, the tracker fell behind "
            f"the recording's pace (frames {shown}; all in the run summary's realtime.dropped)")


class RealtimeRunFileSink(RunFileSink):
    """The run file's sink that also stores ``realtime_record`` in the summary."""

    def __init__(self, writer: RunWriter, *, timings: bool, pacer: Pacer[Frame]) -> None:
        super().__init__(writer, timings=timings)
        self.pacer = pacer

    def finish(self, summary: Summary) -> None:
        record = summary.to_dict(timings=self.timings)
        record["realtime"] = realtime_record(self.pacer)
        self.writer.finish(record)
