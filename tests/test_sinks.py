"""A run's outputs are sinks (``replay/sinks.py``): each sees every frame, the smoothed frames, the end once."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

import handreplay.schemas as S
from handreplay.formats.run_file import VIEW_TOPICS, FrameResult, SmoothedFrame, read_run
from handreplay.replay import pipeline
from handreplay.replay.pipeline import RunSpec, execute, prepare
from handreplay.replay.runner import Summary
from handreplay.replay.sinks import BaseSink, end_run

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


class _Calls(BaseSink):
    """Records every call it gets, in order: ("add", frame), ("smoothed", frame), ("close",), ("finish", summary)."""

    def __init__(self, log: list[tuple[Any, ...]] | None = None, name: str = "") -> None:
        self.log = [] if log is None else log
        self.name = name

    def add(self, result: FrameResult) -> None:
        self.log.append((self.name, "add", result.frame.index))

    def add_smoothed(self, frame: SmoothedFrame) -> None:
        self.log.append((self.name, "smoothed", frame.frame))

    def close(self) -> None:
        self.log.append((self.name, "close"))

    def finish(self, summary: Summary) -> None:
        self.log.append((self.name, "finish", summary.to_dict(timings=True)))


def _run_with(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, sink: _Calls, **spec: Any) -> Path:
    """``execute`` with ``sink`` where the Rerun log's sinks go (``rerun="none"`` gives none of its own)."""
    monkeypatch.setattr(pipeline, "_rerun_sinks", lambda p, stack, group: [sink])
    out = tmp_path / "run.mcap"
    execute(prepare(RunSpec(DEMO, out=out, rerun="none", timings=False, **spec)))
    return out


@pytest.mark.parametrize("smooth", ["interval", "lag=3"])
def test_a_sink_sees_every_frame_the_smoothed_frames_and_the_end_once(monkeypatch: pytest.MonkeyPatch,
                                                                       tmp_path: Path, smooth: str) -> None:
    sink = _Calls()
    run = read_run(_run_with(monkeypatch, tmp_path, sink, tracker="lm", frames="300:330", smooth=smooth))
    frames = run.frames.tolist()
    assert frames == list(range(300, 330)) and run.smoothed is not None
    if smooth == "interval":  # the backward pass, when the frames end, smooths every frame
        expected = [("add", t) for t in frames] + [("smoothed", t) for t in frames]
    else:  # frame t is smoothed once frame t + 3 is filtered, the last 3 when the frames end
        expected = [("add", t) for t in frames[:3]]
        expected += [call for t in frames[3:] for call in (("add", t), ("smoothed", t - 3))]
        expected += [("smoothed", t) for t in frames[-3:]]
    assert [c[1:] for c in sink.log[:-2]] == expected
    assert [c[1] for c in sink.log[-2:]] == ["close", "finish"]
    # the smoothing sink ended before it: the summary it finishes with has the backward pass's time
    assert sink.log[-1][2]["smoothing_seconds"] is not None


def test_sinks_get_frames_in_their_order_and_the_end_in_reverse() -> None:
    log: list[tuple[Any, ...]] = []
    sinks = [_Calls(log, "a"), _Calls(log, "b")]
    summary = Summary(("m",))
    end_run(sinks, summary)
    assert [c[:2] for c in log] == [("b", "close"), ("a", "close"), ("b", "finish"), ("a", "finish")]


def test_a_run_with_only_the_run_file(tmp_path: Path) -> None:
    out = tmp_path / "plain.run.mcap"
    summary = execute(prepare(RunSpec(DEMO, tracker="lm", frames="300:320", out=out, rerun="none", foxglove=False,
                                      timings=False)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.run.mcap"]  # no .rrd beside it
    run = read_run(out)
    assert run.frames.tolist() == list(range(300, 320)) and summary.frames == 20
    assert run.summary == summary.to_dict(timings=False)
    with open(out, "rb") as f:
        mcap_summary = make_reader(f).get_summary()
    assert mcap_summary is not None
    topics = {c.topic for c in mcap_summary.channels.values()}
    assert S.TOPIC_RUN_ESTIMATE in topics and not topics & set(VIEW_TOPICS)
