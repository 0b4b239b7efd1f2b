"""`replay run --smooth`: the smoothed estimates beside the filtered ones, in the run file and Rerun, and their scores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support import one_line_error, rrd_columns

from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording_io import read_recording
from handreplay.formats.run_file import read_run
from handreplay.replay.cli import main as replay_main
from handreplay.replay.evaluate import evaluate_file_all
from handreplay.replay.pipeline import BUNDLED_PRIORS, RunSpec, prepare
from handreplay.replay.sinks import BaseSink
from handreplay.replay.smoothing_sink import SmoothedFrame, SmoothingSink, parse_smooth
from handreplay.tracking.hand_model import forward_kinematics
from handreplay.tracking.registry import make_tracker
from handreplay.tracking.smoothing import FixedLagSmoother, smooth_interval
from handreplay.tracking.tracker import Observation

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


class _Collect(BaseSink):
    """Keeps the smoothed frames it gets."""

    def __init__(self) -> None:
        self.frames: list[SmoothedFrame] = []

    def add_smoothed(self, frame: SmoothedFrame) -> None:
        self.frames.append(frame)


def _run(tmp: Path, name: str, tracker: str, *extra: str, frames: str = "300:360") -> Path:
    out = tmp / f"{name}.run.mcap"
    argv = ["run", str(DEMO), "--tracker", tracker, "--frames", frames, "--out", str(out), "--no-rrd",
            "--no-timings", "--occlude", "fingers=0.6:15", "--particles", "64", *extra]
    assert replay_main(argv) == 0
    return out


@pytest.mark.parametrize("tracker", ["lm", "pf"])
def test_smoothed_run_keeps_the_filtered_estimates_and_is_byte_identical_on_rerun(tmp_path: Path, tracker: str) -> None:
    plain = read_run(_run(tmp_path, "plain", tracker))
    a = _run(tmp_path, "a", tracker, "--smooth")
    b = _run(tmp_path, "b", tracker, "--smooth")
    assert a.read_bytes() == b.read_bytes()
    run = read_run(a)
    assert plain.smoothed is None and run.smoothed is not None
    # the filtered estimates are the same run's, smoothing or not
    np.testing.assert_array_equal(run.poses, plain.poses)
    assert run.lineage["smooth"] == {"kind": "interval", "lag": 0}
    assert run.lineage["run_id"] != plain.lineage["run_id"]
    assert run.smoothed.poses.shape == run.poses.shape
    # the last frame's smoothed estimate is its filtered one; earlier ones differ
    np.testing.assert_allclose(run.smoothed.poses[-1], run.poses[-1], atol=1e-12)
    assert np.abs(run.smoothed.poses[:-5] - run.poses[:-5]).max() > 1e-3
    shape = read_recording(DEMO).shape
    np.testing.assert_allclose(run.smoothed.joints, forward_kinematics(run.smoothed.poses, shape), atol=1e-12)


def test_smoothed_estimates_are_the_rts_pass_over_the_trackers_filter_steps(tmp_path: Path) -> None:
    """The disk-backed fixed-interval pass and the fixed-lag sink give tracking.smoothing's answers
    on the same filter steps (the tracker stepped by hand)."""
    rec = read_recording(DEMO)
    priors = load_priors(BUNDLED_PRIORS)
    tracker = make_tracker("lm", rec.camera, rec.shape, priors.models(), np.random.default_rng(0),
                           pose_prior=priors.pose_prior())
    frames = range(200, 240)
    estimates = [tracker.start(Observation.from_array(rec.keypoints[frames[0]]))]
    estimates += [tracker.step(Observation.from_array(rec.keypoints[t])) for t in frames[1:]]
    steps = [e.prior_step for e in estimates]

    class _Result:
        def __init__(self, t, e):
            self.frame = type("F", (), {"index": t, "timestamp_ns": 33_333_333 * t})()
            self.estimate = e

    for spec, want in (("interval", [s.pose for s in smooth_interval(steps)]),
                       ("lag=7", None)):
        collect = _Collect()
        got = collect.frames
        sink = SmoothingSink(parse_smooth(spec), rec.camera, lambda: rec.shape, [collect])
        for t, e in zip(frames, estimates):
            sink.add(_Result(t, e))
        sink.close()
        if want is None:
            lag = FixedLagSmoother(7)
            want = [s.pose for s in (lag.push(st) for st in steps) if s is not None] + [s.pose for s in lag.flush()]
        assert [g.frame for g in got] == list(frames)
        assert [g.timestamp_ns for g in got] == [33_333_333 * t for t in frames]
        np.testing.assert_allclose(np.array([g.pose for g in got]), np.array(want), atol=1e-12)


def test_fixed_lag_writes_every_frame_and_zero_lag_is_the_filter(tmp_path: Path) -> None:
    run = read_run(_run(tmp_path, "lag0", "lm", "--smooth", "lag=0"))
    np.testing.assert_array_equal(run.smoothed.poses, run.poses)
    run = read_run(_run(tmp_path, "lag5", "lm", "--smooth", "lag=5"))
    assert run.smoothed.poses.shape == run.poses.shape and run.lineage["smooth"] == {"kind": "lag", "lag": 5}


def test_evaluation_scores_filtered_and_smoothed_side_by_side(tmp_path: Path) -> None:
    rows = evaluate_file_all(_run(tmp_path, "e", "lm", "--smooth", "lag=5"))
    assert [r.info["tracker"] for r in rows] == ["lm", "lm+lag5"]
    assert [r.info["estimate"] for r in rows] == ["filtered", "smoothed"]
    assert rows[0].values["occ_wa_mpjpe_mm"] != rows[1].values["occ_wa_mpjpe_mm"]


def test_rerun_log_shows_the_smoothed_skeleton(tmp_path: Path) -> None:
    out, rrd = tmp_path / "r.run.mcap", tmp_path / "r.rrd"
    assert replay_main(["run", str(DEMO), "--tracker", "lm", "--frames", "300:330", "--out", str(out), "--rrd",
                        str(rrd), "--no-timings", "--smooth"]) == 0
    entities = set(rrd_columns(rrd))
    assert any("world/camera/smoothed" in e for e in map(str, entities))
    assert any("world/smoothed/joints" in e for e in map(str, entities))


@pytest.mark.parametrize("argv, message", [
    (["--tracker", "lm-free", "--smooth"], "--smooth needs a tracker that filters"),
    (["--tracker", "lm-thesis", "--smooth"], "--smooth needs a tracker that filters"),
    (["--tracker", "lm", "--smooth", "lag=-2"], "--smooth"),
    (["--tracker", "lm", "--smooth", "backwards"], "--smooth 'backwards'"),
])
def test_bad_smoothing_gives_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                 argv: list[str], message: str) -> None:
    out = tmp_path / "x.run.mcap"
    assert replay_main(["run", str(DEMO), "--frames", "0:10", "--out", str(out), "--no-rrd", *argv]) == 2
    assert message in one_line_error(capsys)
    assert not out.exists()


def test_smooth_enters_the_planned_run_id() -> None:
    with prepare(RunSpec(DEMO, "lm", rerun="none", runs_dir=Path("/tmp"), smooth="lag=3")) as a, \
            prepare(RunSpec(DEMO, "lm", rerun="none", runs_dir=Path("/tmp"))) as b:
        assert a.run_id != b.run_id
