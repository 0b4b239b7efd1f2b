"""What a run's times leave out: a kernel's first-use compile (its accounting: ``test_kernels.py``), and the
cycle collector's walks over the objects that were there before the run."""

from __future__ import annotations

import gc
from pathlib import Path

import numba
import numpy as np
import pytest

from handreplay.formats.recording_reader import Frame
from handreplay.replay.pipeline import RunSpec, execute, prepare
from handreplay.replay.runner import replay_frames, warm_up
from handreplay.replay.sinks import BaseSink
from handreplay.tracking.camera import default_camera
from handreplay.tracking.kernels import jit
from handreplay.tracking.tracker import Decision, Estimate, Observation


class _CompilingTracker:
    """A tracker whose third step compiles a fresh numba function (as a code path first taken mid-run would)."""

    name = "compiling"
    model_names = ("free",)

    def __init__(self) -> None:
        self.steps = 0
        self.pose = np.zeros(27)
        self.pose[2], self.pose[3] = 0.5, 1.0

    def _estimate(self) -> Estimate:
        joints = np.full((21, 3), 0.5)  # no kernel: the first call of one would load it, which is no compile
        return Estimate(pose=self.pose.copy(), joints=joints, keypoints=default_camera().project(joints),
                        model="free", phase=float("nan"), latent=np.zeros(0),
                        decision=Decision(model="free", previous="free", reason="only model", log_evidence={},
                                          posterior={"free": 1.0}))

    def start(self, observation: Observation) -> Estimate:
        return self._estimate()

    def step(self, observation: Observation) -> Estimate:
        self.steps += 1
        if self.steps == 3:
            fresh = numba.njit(lambda x, k=self.steps: x * k + 1.0)  # a new function: compiled now, never cached
            fresh(np.ones(3))
        return self._estimate()


def test_a_compile_during_a_run_is_left_out_of_the_frame_time_and_the_wall_time() -> None:
    keypoints = np.zeros((21, 3))
    keypoints[:, 2] = 1.0
    frames = [_frame(i, keypoints) for i in range(6)]
    results: list = []

    class Keep(BaseSink):
        def add(self, result):
            results.append(result)

    before = jit.compile_seconds()
    summary = replay_frames(frames, _CompilingTracker(), np.zeros((6, 21), dtype=bool), [Keep()],
                            frame_range=(0, 6), camera_project=default_camera().project)
    compiled = jit.compile_seconds() - before
    assert compiled > 0.01 and summary.compile_seconds == pytest.approx(compiled)
    assert results[3].compute_seconds < compiled / 2  # the compiling frame's time is its tracking alone
    assert summary.compute_seconds < compiled / 2 and summary.wall_seconds < compiled
    assert summary.to_dict()["compile_seconds"] == pytest.approx(compiled, abs=1e-3)
    assert summary.to_dict(timings=False)["compile_seconds"] is None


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
    keypoints = np.zeros((21, 3))
    keypoints[:, 2] = 1.0
    seen: list[int] = []

    class Counting(BaseSink):
        def add(self, result):
            seen.append(gc.get_freeze_count())

    def replay() -> None:
        replay_frames([_frame(i, keypoints) for i in range(3)], _CompilingTracker(), np.zeros((3, 21), dtype=bool),
                      [Counting()], frame_range=(0, 3), camera_project=default_camera().project)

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
