"""Issue 23, class 7: frames with nothing observed cost next to nothing.

An empty frame's free fit has only its prior, whose optimum is the previous pose: the estimate
is the prediction. ``lm-free`` solves the first such frame and reuses it while the pose and the
shape stay as it left them. Counted, not timed: the free fit runs once for a stretch of empty
frames, and every estimate equals what the full fit gives. ``lm`` takes its action fits' optimum
in closed form on such a frame (the priors alone are a quadratic), and ``pf`` projects no particle
for a likelihood that is known; both checked against what the full computation gives.
"""

from __future__ import annotations

import io
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from handreplay.formats import run_file
from handreplay.formats.recording_io import read_recording
from handreplay.formats.recording_reader import Frame
from handreplay.formats.run_file import FrameResult, RunWriter
from handreplay.replay import pipeline
from handreplay.tracking import lm_tracker
from handreplay.tracking.keypoint_fit import pose_log_likelihood
from handreplay.tracking.lm_tracker import LMTracker
from handreplay.tracking.tracker import Observation

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def demo():
    return read_recording(ROOT / "recordings" / "demo.mcap")


def _observations(demo, n_seen: int = 6, n_empty: int = 60) -> list[Observation]:
    seen = [Observation.from_array(demo.keypoints[i]) for i in range(n_seen)]
    empty = Observation(np.zeros((21, 2)), np.zeros(21))
    # seen, a stretch of empty frames, seen again, empty again
    return seen + [empty] * n_empty + seen[:3] + [empty] * n_empty


def _same(a, b) -> None:
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, (np.ndarray, float)):
            np.testing.assert_array_equal(x, y)
        elif f.name == "fits":
            assert x.keys() == y.keys()
            for k in x:
                for g in fields(x[k]):
                    np.testing.assert_array_equal(getattr(x[k], g.name), getattr(y[k], g.name))
        else:
            assert x == y, f.name


def test_empty_frames_skip_the_fit_and_give_the_same_estimates(demo, monkeypatch: pytest.MonkeyPatch) -> None:
    obs = _observations(demo)
    fast = LMTracker(demo.camera, demo.shape)
    calls = []
    solve = LMTracker._fit_free

    def counted(self, o):
        calls.append(bool(o.visible.any()))
        return solve(self, o)

    monkeypatch.setattr(LMTracker, "_fit_free", counted)
    got = [fast.start(obs[0])] + [fast.step(o) for o in obs[1:]]
    assert calls.count(False) <= 4  # two stretches of 60 empty frames: the first of each (and one check)
    monkeypatch.undo()

    slow = LMTracker(demo.camera, demo.shape)
    monkeypatch.setattr(LMTracker, "_track", LMTracker._track_observed)  # the full fit on every frame
    want = [slow.start(obs[0])] + [slow.step(o) for o in obs[1:]]
    for a, b in zip(got, want):
        _same(a, b)


def test_a_relocated_track_is_solved_again(demo) -> None:
    obs = _observations(demo, n_empty=3)
    tracker = LMTracker(demo.camera, demo.shape)
    tracker.start(obs[0])
    for o in obs[1:9]:
        last = tracker.step(o)
    moved = last.pose.copy()
    moved[0] += 0.01
    tracker.relocate(moved)
    assert tracker.step(obs[8]).pose[0] == pytest.approx(moved[0])


def _run_bytes(demo, results: list[FrameResult], *, timings: bool) -> bytes:
    stream = io.BytesIO()
    writer = RunWriter(stream, lineage={"input": {"path": "demo.mcap"}}, camera=demo.camera, model_names=("free",),
                       particles=False, fits=True, timings=timings, chunk_size=1 << 14, views=False)
    for result in results:
        writer.add(result)
    writer.finish({})
    return stream.getvalue()


@pytest.mark.parametrize("timings", [False, True])
def test_empty_frames_reuse_their_messages_and_write_the_same_bytes(demo, monkeypatch: pytest.MonkeyPatch,
                                                                    timings: bool) -> None:
    """The run writer re-encodes nothing for a frame that repeats the last one's arrays (what lm-free gives on
    an empty frame): counted, and the file is byte for byte the one that messages built afresh give."""
    obs = _observations(demo)
    tracker = LMTracker(demo.camera, demo.shape)
    estimates = [tracker.start(obs[0])] + [tracker.step(o) for o in obs[1:]]
    # Content a byte comparison must tell apart though == does not: -0.0 against 0.0, NaN against NaN.
    negative = estimates[40].pose.copy()
    negative[negative == 0] = -0.0
    estimates[41] = replace(estimates[40], pose=negative, phase=float("nan"))
    results = [FrameResult(Frame(i, 1_000 + i * 33_333_333, np.zeros((21, 3), np.float32)), e, ~o.visible,
                           np.zeros(21, bool), 0.001 * (i % 7)) for i, (e, o) in enumerate(zip(estimates, obs))]
    encoded = []
    real = run_file.encode_array
    monkeypatch.setattr(run_file, "encode_array", lambda *a, **k: encoded.append(1) or real(*a, **k))
    got = _run_bytes(demo, results, timings=timings)
    # 9 arrays a frame (estimate 5, decision 2, fits 2): every seen frame, and about 1 of each empty stretch
    seen = sum(1 for o in obs if o.visible.any())
    assert len(encoded) <= 9 * (seen + 6), (len(encoded), seen)
    monkeypatch.setattr(RunWriter, "_reused", lambda self, topic, content: None)  # every message built afresh
    assert got == _run_bytes(demo, results, timings=timings)


# --- lm and pf: what an empty frame computes, without the work whose result is known ---------


def _tracker(name: str, tmp_path: Path) -> Any:
    spec = pipeline.RunSpec(tracker=name, out=tmp_path / "unused.run.mcap", rerun="none", particles=64)
    return pipeline.prepare(spec).tracker.tracker  # the tracker itself, without the supervisor


def test_an_empty_frame_of_lm_is_the_optimum_of_its_priors(demo, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """With nothing observed lm's free fit stays put and every action fit is the minimum of its priors, taken in
    closed form instead of iterated: the same as the iterated fits of a frame whose every keypoint has a
    confidence so small (1e-30) that the data weigh nothing."""
    import copy

    tracker = _tracker("lm", tmp_path)
    tracker.start(Observation.from_array(demo.keypoints[0]))
    for i in range(1, 12):
        last = tracker.step(Observation.from_array(demo.keypoints[i]))
    empty = Observation(np.zeros((21, 2)), np.zeros(21))
    faint = Observation(np.asarray(last.keypoints, dtype=float), np.full(21, 1e-30))
    solves = []
    real = lm_tracker.levenberg_marquardt
    monkeypatch.setattr(lm_tracker, "levenberg_marquardt", lambda *a, **k: solves.append(1) or real(*a, **k))
    for _ in range(3):  # several frames on: the states (phases, latents, deviations) carried match too
        iterated = copy.deepcopy(tracker).step(faint)
        n_solves = len(solves)
        closed = tracker.step(empty)
        assert len(solves) == n_solves > 0  # the faint frame iterates, the empty one does not
        assert closed.model == iterated.model
        np.testing.assert_allclose(closed.pose, iterated.pose, atol=1e-7)
        assert closed.fits is not None and iterated.fits is not None
        for name, fit in closed.fits.items():
            other = iterated.fits[name]
            np.testing.assert_allclose(fit.pose, other.pose, atol=1e-7)
            np.testing.assert_allclose(fit.latent, other.latent, atol=1e-7)
            assert fit.phase == pytest.approx(other.phase, abs=1e-9, nan_ok=True)
            assert fit.cost == pytest.approx(other.cost, abs=1e-6)
        for name, value in closed.decision.log_evidence.items():
            assert value == pytest.approx(iterated.decision.log_evidence[name], abs=1e-5)


def test_an_empty_frame_of_pf_skips_only_what_it_knows(demo, tmp_path: Path) -> None:
    """pf on an empty frame projects no particle: the likelihood of nothing observed is the empty sum, negated,
    which the compiled likelihood gives for every pose (-0.0, sign included: the log-weights stay bit for bit)."""
    tracker = _tracker("pf", tmp_path)
    tracker.start(Observation.from_array(demo.keypoints[0]))
    tracker.step(Observation.from_array(demo.keypoints[1]))
    empty = Observation(np.full((21, 2), np.nan), np.zeros(21))
    ll = pose_log_likelihood(tracker._x, empty, tracker.camera, tracker.shape, tracker.sigma_px)
    assert np.array_equal(ll, np.zeros(len(ll))) and np.signbit(ll).all()
    before = tracker._logw.copy()
    estimate = tracker.step(empty)
    assert np.isfinite(estimate.pose).all() and estimate.prior_step is None
    assert estimate.particles is not None
    if not estimate.particles.resampled:  # nothing observed, nothing learnt: the weights stay as predicted
        np.testing.assert_allclose(tracker._logw, before, atol=1e-12)


def test_the_foxglove_views_of_repeated_frames_are_built_once_and_the_same_bytes(demo, tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """lm-free repeats its estimate on empty frames: the views' skeletons and points are built once for such a
    stretch (counted), and the run file is byte for byte the one that views built afresh give."""
    from handreplay.formats.recording import Recording, SequenceInfo
    from handreplay.formats.recording_io import write_recording
    from handreplay.replay import run_foxglove

    n = 80
    keypoints = np.zeros((n, 21, 3), np.float32)
    keypoints[:8] = demo.keypoints[:8]
    keypoints[40:44] = demo.keypoints[8:12]
    recording = tmp_path / "gaps.mcap"
    write_recording(recording, Recording(keypoints=keypoints, timestamps_ns=np.arange(n, dtype=np.int64) * 33_333_333,
                                         camera=demo.camera, shape=demo.shape,
                                         info=SequenceInfo(subject="gaps", source="test", fps=30.0)))
    out = tmp_path / "run.mcap"

    def run_bytes() -> bytes:
        spec = pipeline.RunSpec(recording=recording, tracker="lm-free", out=out, rerun="none", force=True, timings=False)
        pipeline.run(spec)
        return out.read_bytes()

    built = []
    skeleton = run_foxglove._skeleton
    monkeypatch.setattr(run_foxglove, "_skeleton", lambda *a, **k: built.append(1) or skeleton(*a, **k))
    got = run_bytes()
    assert len(built) < n // 2, len(built)  # the seen frames (12) and about one for each empty stretch
    monkeypatch.setattr(run_foxglove, "_memoised", lambda memo, role, values, build, *args: build(*args))
    assert got == run_bytes()
