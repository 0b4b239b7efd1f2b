"""`replay run --realtime`: the drop decision as a pure function, the pacer on a fake clock, and the run's record."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handreplay.common.mcap_file import McapFile
from handreplay.common.pacing import Pacer, is_stale, simulate
from handreplay.formats.run_file import read_run
from handreplay.recorder.cli import main as recorder_main
from handreplay.replay import pipeline
from handreplay.replay.cli import main as replay_main

MS = 1_000_000
FPS30 = [round(i * 1e9 / 30) for i in range(10)]  # 0, 33.3, 66.7, ... ms


class FakeClock:
    """Time that moves only when someone sleeps or works."""

    def __init__(self) -> None:
        self.now = 5_000 * MS  # any origin: the pacer counts from its first reading
        self.slept: list[float] = []

    def __call__(self) -> int:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += round(seconds * 1e9)


def test_a_frame_is_stale_once_its_successor_has_arrived() -> None:
    assert is_stale(33 * MS, 40 * MS) and is_stale(33 * MS, 33 * MS) and not is_stale(33 * MS, 32 * MS)


def test_a_tracker_slower_than_the_frames_takes_the_newest_known_answer() -> None:
    # 50 ms a frame at 30 fps: frame 0 at 0 (busy to 50), 1 at 50 (to 100); at 100 frame 3 (100 ms) has
    # arrived, so 2 is dropped; 3 to 150, 4 (133) to 200; at 200 frame 6 has arrived: 5 dropped.
    taken, dropped = simulate(FPS30[:7], lambda i: 50 * MS)
    assert (taken, dropped) == ([0, 1, 3, 4, 6], [2, 5])
    # a tracker that keeps up drops nothing, however irregular its work
    assert simulate(FPS30, lambda i: (10 + 20 * (i % 2)) * MS) == (list(range(10)), [])
    # one long stall (the first frame's compilation) drops what arrived meanwhile, then keeps up
    assert simulate(FPS30, lambda i: 120 * MS if i == 0 else 5 * MS) == ([0, 3, 4, 5, 6, 7, 8, 9], [1, 2])


@pytest.mark.parametrize("work_ms", [5, 50, 120])
def test_the_pacer_on_a_fake_clock_matches_the_pure_policy(work_ms: int) -> None:
    clock = FakeClock()
    pacer: Pacer[int] = Pacer(clock=clock, sleep=clock.sleep)
    taken = []
    for i in pacer.pace(range(10), lambda i: 7 * 10**9 + FPS30[i]):  # absolute times: only differences count
        taken.append(i)
        clock.now += work_ms * MS  # the tracker's step
    assert (taken, pacer.dropped) == simulate(FPS30, lambda i: work_ms * MS)
    assert pacer.handed == len(taken)
    assert pacer.waited_ns == pytest.approx(sum(clock.slept) * 1e9, abs=10)
    if work_ms == 5:  # ahead of the frames: it waited for each, 28.3 ms a frame on average
        assert not pacer.dropped and sum(clock.slept) == pytest.approx(9 / 30 - 9 * 0.005, abs=1e-6)


def test_a_realtime_run_records_what_it_dropped(sample: Path, tmp_path: Path, fake: None,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    clock = FakeClock()

    def slow_clock() -> int:  # every look at the clock costs 50 ms: the tracker is slower than 30 fps
        clock.now += 50 * MS
        return clock.now

    monkeypatch.setattr(pipeline, "Pacer", lambda: Pacer(clock=slow_clock, sleep=clock.sleep))
    out = tmp_path / "rt.run.mcap"
    assert replay_main(["run", str(sample), "--frames", "0:30", "--realtime", "--out", str(out), "--no-rrd"]) == 0
    assert "frames dropped, the tracker fell behind" in capsys.readouterr().err
    run = read_run(out)
    with McapFile(out) as mcap:
        summary = json.loads(dict(mcap.metadata())["handreplay.run.summary"]["json"])
    record = summary["realtime"]
    assert run.lineage["realtime"] is True and record["dropped_frames"] == len(record["dropped"]) > 0
    assert record["frames_tracked"] + record["dropped_frames"] == 30
    # the dropped frames are exactly those without an estimate
    assert sorted(set(range(30)) - set(run.frames.tolist())) == record["dropped"]
    assert np.all(np.diff(run.frames) > 0)
    # scored like any run, on the frames it tracked; recorder info says what was dropped
    assert replay_main(["eval", str(out), "--out", str(tmp_path / "eval")]) == 0
    capsys.readouterr()
    assert recorder_main(["info", str(out)]) == 0
    assert f"realtime:     {record['dropped_frames']} frames dropped" in capsys.readouterr().out
