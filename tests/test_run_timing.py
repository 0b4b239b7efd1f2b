"""What a run's times leave out: a kernel's first-use compile (its accounting: ``test_kernels.py``), and the
cycle collector's walks over the objects that were there before the run."""

from __future__ import annotations

import gc
import types
from pathlib import Path

import numba
import numpy as np
import pytest

from handreplay.formats.recording_reader import Frame
from handreplay.replay import runner
from handreplay.replay.pipeline import RunSpec, execute, prepare
from handreplay.replay.runner import replay_frames, warm_up
from handreplay.replay.sinks import BaseSink
from handreplay.tracking.camera import default_camera
from handreplay.tracking.kernels import jit
from handreplay.tracking.tracker import Decision, Estimate, Observation


class _Tracker:
    """A tracker whose steps take 1 s each on a fake clock, and whose third step also compiles for 4 s:
    on the fake clock and numba's compile counter (``compiling``), or for real (a fresh numba function)."""

    name = "compiling"
    model_names = ("free",)

    def __init__(self, clock: list[float] | None = None, compiled: list[float] | None = None) -> None:
        self.steps = 0
        self.clock, self.compiled = clock, compiled

    def _estimate(self) -> Estimate:
        pose = np.zeros(27)
        pose[2], pose[3] = 0.5, 1.0
        joints = np.full((21, 3), 0.5)  # no kernel: the first call of one would load it, which is no compile
        return Estimate(pose=pose, joints=joints, keypoints=default_camera().project(joints),
                        model="free", phase=float("nan"), latent=np.zeros(0),
                        decision=Decision(model="free", previous="free", reason="only model", log_evidence={},
                                          posterior={"free": 1.0}))

    def _work(self) -> None:
        if self.clock is not None:
            self.clock[0] += 1.0
        if self.steps == 3:
            if self.compiled is not None and self.clock is not None:
                self.clock[0] += 4.0
                self.compiled[0] += 4.0
            else:
                fresh = numba.njit(lambda x, k=self.steps: x * k + 1.0)  # a new function: compiled now, never cached
                fresh(np.ones(3))

    def start(self, observation: Observation) -> Estimate:
        self._work()
        return self._estimate()

    def step(self, observation: Observation) -> Estimate:
        self.steps += 1
        self._work()
        return self._estimate()


class _Keep(BaseSink):
    def __init__(self) -> None:
        self.results: list = []

    def add(self, result):
        self.results.append(result)


def _replay(tracker: _Tracker, sink: BaseSink, n: int = 6):
    keypoints = np.zeros((21, 3))
    keypoints[:, 2] = 1.0
    return replay_frames([_frame(i, keypoints) for i in range(n)], tracker, np.zeros((n, 21), dtype=bool), [sink],
                         frame_range=(0, n), camera_project=default_camera().project)


def test_a_compile_during_a_run_is_left_out_of_the_frame_time_and_the_wall_time(monkeypatch: pytest.MonkeyPatch
                                                                                  ) -> None:
    # On a fake clock, so that the arithmetic is exact: 6 frames of 1 s, one of them with 4 s of compile.
    clock, compiled = [0.0], [0.0]
    monkeypatch.setattr(runner, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    monkeypatch.setattr(runner, "compile_seconds", lambda: compiled[0])
    sink = _Keep()
    summary = _replay(_Tracker(clock, compiled), sink)
    assert [r.compute_seconds for r in sink.results] == [1.0] * 6  # the compiling frame's too
    assert (summary.compute_seconds, summary.wall_seconds, summary.compile_seconds) == (6.0, 6.0, 4.0)
    assert summary.to_dict()["compile_seconds"] == 4.0 and summary.to_dict()["tracking_fps"] == 1.0
    assert summary.to_dict(timings=False)["compile_seconds"] is None


def test_a_run_counts_what_numba_compiles_during_it() -> None:
    before = jit.compile_seconds()
    summary = _replay(_Tracker(), _Keep())
    assert summary.compile_seconds > 0 and summary.compile_seconds == pytest.approx(jit.compile_seconds() - before)


def _frame(index: int, keypoints: np.ndarray) -> Frame:
    return Frame(index=index, timestamp_ns=index, keypoints=keypoints)


def test_warming_up_leaves_the_run_as_it_would_have_been(tmp_path: Path) -> None:
    # The warm-up tracks a copy: the run draws what it would have drawn, byte for byte.
    spec = RunSpec(None, tracker="pf-free", particles=100, frames="0:12", rerun="none", timings=False,
                   foxglove=False)
    plain = prepare(RunSpec(**{**spec.__dict__, "out": tmp_path / "plain.run.mcap"}))
    plain.compile_seconds = 0.0  # execute skips its own warm-up
    execute(plain)
    warmed = prepare(RunSpec(**{**spec.__dict__, "out": tmp_path / "warmed.run.mcap"}))
    heard: list[str] = []
    warmed.compile(announce=heard.append)
    assert warm_up(warmed.tracker, warmed.reader.camera, announce=heard.append) == 0.0  # compiled by now
    execute(warmed)
    assert (tmp_path / "plain.run.mcap").read_bytes() == (tmp_path / "warmed.run.mcap").read_bytes()
    assert all(line.startswith("compiling the tracking kernels (first use only, about ") for line in heard)


def test_a_run_freezes_the_old_objects_for_its_frames_only() -> None:
    seen: list[int] = []

    class Counting(BaseSink):
        def add(self, result):
            seen.append(gc.get_freeze_count())

    def replay() -> None:
        _replay(_Tracker(), Counting(), 3)

    assert gc.get_freeze_count() == 0
    replay()
    assert min(seen) > 0 and gc.get_freeze_count() == 0  # frozen while it ran, given back after
    gc.freeze()  # a caller's own freeze stays as it made it
    try:
        frozen = gc.get_freeze_count()
        seen.clear()
        replay()
        assert seen == [frozen] * 3 and gc.get_freeze_count() == frozen
    finally:
        gc.unfreeze()
