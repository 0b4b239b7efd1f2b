"""Offline smoothing of a run (``replay run --smooth``): the filter's steps, kept on disk, smoothed backwards.

A tracker that filters under the learnt pose prior (``pf``, ``lm``: ``Estimate.prior_step``)
hands every frame's filter step to a ``SmoothingSink`` (one of the run's sinks). Two kinds
(``parse_smooth``):

- ``interval`` (fixed-interval, ``--smooth``): the steps go to an anonymous temporary file as
  they come (one fixed-size record a frame: prediction, posterior, transition), and when the
  run ends the Rauch-Tung-Striebel pass (``tracking.smoothing``) reads them back from the last
  frame to the first, writing the smoothed poses to a second record file, which is then read
  forwards to emit them in frame order. Memory stays flat in the run's length (a 10,000-frame
  run keeps no frame in memory; the files take ~25 kB a frame).
- ``lag=N`` (fixed-lag): frame t is emitted once frame t + N is filtered, from the last N + 1
  steps held in memory (``tracking.smoothing.FixedLagSmoother``); the last N frames at the end.
  ``lag=0`` is accepted on purpose and is the filter itself (each frame emitted as soon as it
  is filtered, with no later frame to learn from): its smoothed estimates equal the filtered
  ones, a control row (``lag0``) for tables that compare lags, not a smoother.

Each smoothed frame becomes a ``SmoothedFrame`` (pose, joints by forward kinematics with the
shape the tracker had on that frame, their projection), handed to the ``add_smoothed`` of the
sinks it feeds (``replay.sinks``: the run file's ``/run/smoothed`` topic and the Rerun log). The
filtered estimates stay as they were: they are what a live tracker would have had.
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING

import numpy as np

from handreplay.common.errors import InputError
from handreplay.formats.run_file import FrameResult, SmoothedFrame
from handreplay.replay.sinks import BaseSink, Sink
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape, forward_kinematics
from handreplay.tracking.pose_prior import FilterStep
from handreplay.tracking.smoothing import FixedLagSmoother, Smoothed, smooth_backward

if TYPE_CHECKING:
    from handreplay.replay.runner import Summary

_LAG = re.compile(r"^lag=(\d+)$")
MAX_LAG = 300
"""Longest lag (frames): the fixed-lag pass costs N backward steps a frame."""


@dataclass(frozen=True)
class SmoothSpec:
    """``kind`` "interval" or "lag", with the lag in frames (0 for interval)."""

    kind: str
    lag: int = 0

    @property
    def label(self) -> str:
        """How tables name the smoothed estimate: ``rts`` (fixed interval) or ``lagN``."""
        return "rts" if self.kind == "interval" else f"lag{self.lag}"

    def to_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "lag": self.lag}


def parse_smooth(text: str | None) -> SmoothSpec | None:
    """``None`` (no smoothing), ``"interval"`` or ``"lag=N"`` (0 <= N <= ``MAX_LAG``; ``lag=0`` is the
    filter itself, see the module docstring); ``InputError`` otherwise."""
    if text is None:
        return None
    text = text.strip()
    if text == "interval":
        return SmoothSpec("interval")
    match = _LAG.match(text)
    if match and int(match.group(1)) <= MAX_LAG:
        return SmoothSpec("lag", int(match.group(1)))
    raise InputError(f"--smooth {text!r}: give `interval` (fixed-interval, the default of a bare --smooth) or "
                     f"`lag=N` with 0 <= N <= {MAX_LAG} (fixed-lag; lag=0 is the filter itself)")


class _Records:
    """Fixed-size records of one dtype appended to an anonymous temporary file, read back by index."""

    def __init__(self, size: int, dtype: str = "<f8") -> None:
        self.size = size
        self.dtype = np.dtype(dtype)
        self.count = 0
        self._file: IO[bytes] = tempfile.TemporaryFile()

    def append(self, record: np.ndarray) -> None:
        self._file.write(np.ascontiguousarray(record, dtype=self.dtype).tobytes())
        self.count += 1

    def read(self, index: int) -> np.ndarray:
        nbytes = self.size * self.dtype.itemsize
        self._file.seek(index * nbytes)
        return np.frombuffer(self._file.read(nbytes), dtype=self.dtype).copy()

    def close(self) -> None:
        self._file.close()


def _pack(step: FilterStep, phase: float) -> np.ndarray:
    return np.concatenate([[phase], step.predicted_pose, step.predicted_cov.ravel(), step.pose, step.cov.ravel(),
                           step.transition.ravel(), step.predicted_velocity, step.velocity])


def _unpack(record: np.ndarray, ids: np.ndarray, n: int) -> tuple[FilterStep, float]:
    """The step and phase of a float record with its int record [frame, timestamp, shape id, model id, restart]."""
    cuts = np.cumsum([1, 27, n * n, 27, n * n, n * n, 6])
    phase, pp, pc, po, co, tr, pv, ve = np.split(record, cuts)
    step = FilterStep(pp, pc.reshape(n, n), po, co.reshape(n, n), tr.reshape(n, n), pv, ve, bool(ids[4]))
    return step, float(phase[0])


class SmoothingSink(BaseSink):
    """Collects each frame's filter step (a run sink) and emits the smoothed frames (module docstring).

    ``shape_of()``: the tracker's hand shape now (it may change during a run); ``targets``: the
    sinks whose ``add_smoothed`` gets every ``SmoothedFrame``, in frame order for ``interval``,
    delayed by N frames for ``lag=N``. ``close`` after the last frame emits the rest (the backward
    pass); ``finish`` records its time in the run's summary.
    """

    def __init__(self, spec: SmoothSpec, camera: Camera, shape_of: Callable[[], HandShape],
                 targets: Sequence[Sink]) -> None:
        self.spec = spec
        self.camera = camera
        self.shape_of = shape_of
        self.targets = tuple(targets)
        self._shapes: list[HandShape] = []
        self._models: list[str] = []
        self._n: int | None = None
        self._records: _Records | None = None
        self._lag = FixedLagSmoother(spec.lag) if spec.kind == "lag" else None
        self._pending: list[tuple[int, int, int, str, float]] = []
        """Fixed-lag: (frame, timestamp, shape id, model, phase) of the steps not yet emitted."""
        self.backward_seconds = 0.0

    def _shape_id(self) -> int:
        shape = self.shape_of()
        if not self._shapes or self._shapes[-1] is not shape:
            self._shapes.append(shape)
        return len(self._shapes) - 1

    def _model_id(self, model: str) -> int:
        if model not in self._models:
            self._models.append(model)
        return self._models.index(model)

    def emit(self, smoothed: SmoothedFrame) -> None:
        """Hand one smoothed frame to every target, in their order."""
        for sink in self.targets:
            sink.add_smoothed(smoothed)

    def add(self, result: FrameResult) -> None:
        step = result.estimate.prior_step
        if step is None:
            raise InputError("--smooth needs a tracker that filters under the learnt prior (pf, lm and their "
                             "variants but the -thesis ones); this frame has no filter step")
        frame, ts = result.frame.index, int(result.frame.timestamp_ns)
        shape_id = self._shape_id()
        model, phase = result.estimate.model, float(result.estimate.phase)
        if self._lag is not None:
            self._pending.append((frame, ts, shape_id, model, phase))
            smoothed = self._lag.push(step)
            if smoothed is not None:
                self._emit(smoothed, *self._pending.pop(0))
            return
        if self._records is None:
            self._n = step.cov.shape[0]
            self._records = _Records(1 + 27 * 2 + 3 * self._n * self._n + 12)
            self._ids = _Records(5, "<i8")
        self._records.append(_pack(step, phase))
        self._ids.append(np.array([frame, ts, shape_id, self._model_id(model), int(step.restart)]))

    def _emit(self, s: Smoothed, frame: int, ts: int, shape_id: int, model: str, phase: float) -> None:
        joints = forward_kinematics(s.pose, self._shapes[shape_id])
        self.emit(SmoothedFrame(frame, ts, s.pose, joints, self.camera.project(joints), model, phase))

    def close(self) -> None:
        """The backward pass (interval) or the last N frames (lag), then release the files."""
        import time

        t0 = time.perf_counter()
        if self._lag is not None:
            for s in self._lag.flush():
                self._emit(s, *self._pending.pop(0))
            self.backward_seconds = time.perf_counter() - t0
            return
        if self._records is None:
            return
        records, n = self._records, self._n
        assert n is not None
        out = _Records(27)
        try:
            def backwards():
                for i in range(records.count - 1, -1, -1):
                    yield _unpack(records.read(i), self._ids.read(i), n)[0]

            for s in smooth_backward(backwards()):
                out.append(s.pose)
            # the smoothed poses were written last frame first: emit them in frame order
            for i in range(records.count):
                frame, ts, shape_id, model_id, _ = (int(v) for v in self._ids.read(i))
                phase = float(records.read(i)[0])
                pose = out.read(records.count - 1 - i)
                joints = forward_kinematics(pose, self._shapes[shape_id])
                self.emit(SmoothedFrame(frame, ts, pose, joints, self.camera.project(joints), self._models[model_id],
                                        phase))
        finally:
            out.close()
            records.close()
            self._ids.close()
            self._records = None
        self.backward_seconds = time.perf_counter() - t0

    def finish(self, summary: Summary) -> None:
        summary.smoothing_seconds = self.backward_seconds


__all__ = ["MAX_LAG", "SmoothSpec", "SmoothedFrame", "SmoothingSink", "parse_smooth"]
