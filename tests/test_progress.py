"""Progress off a terminal: plain lines every period, an estimate of the time left, quiet for short work."""

from __future__ import annotations

import io

from handreplay.common.progress import LineProgress, progress


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_lines_every_period_with_the_time_left_and_a_last_line() -> None:
    out, clock = io.StringIO(), _Clock()
    with LineProgress(10, "sweep", "run", file=out, every_s=30.0, clock=clock) as bar:
        for _ in range(4):
            clock.t += 20.0  # 20 s a run
            bar.update(1)
            bar.set_postfix({"ran": bar.n, "reused": 0})
    lines = out.getvalue().splitlines()
    # Lines at 40 s (2 runs) and 80 s (4 runs): 30 s apart at least; then the closing line.
    assert lines == ["sweep: 2/10 runs (20%), 40s elapsed, about 2m40s left [ran 1, reused 0]",
                     "sweep: 4/10 runs (40%), 1m20s elapsed, about 2m00s left [ran 3, reused 0]",
                     "sweep: 4/10 runs in 1m20s [ran 4, reused 0]"]


def test_short_work_prints_nothing() -> None:
    out, clock = io.StringIO(), _Clock()
    with LineProgress(3, "pf demo.mcap", "frame", file=out, every_s=30.0, clock=clock) as bar:
        for _ in range(3):
            clock.t += 1.0
            bar.update(1)
    assert out.getvalue() == ""


def test_a_file_gets_lines_not_a_bar() -> None:
    assert isinstance(progress(5, "x", "run", file=io.StringIO()), LineProgress)
