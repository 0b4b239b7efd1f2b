"""`replay run`: determinism of the run file and the Rerun log, lineage, occlusion, safe outputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from support import one_line_error, rrd_columns

import handreplay.schemas as S
from handreplay.common.hashing import sha256_file
from handreplay.formats.run_file import read_run
from handreplay.replay.cli import main as replay_main
from handreplay.replay.runner import rngs, run_mask
from handreplay.tracking.occlusion import parse_occlusion

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"
PRIORS = ROOT / "recordings" / "priors.npz"
FAST = {"pf": ["--particles", "64"], "pf-free": ["--particles", "64"], "lm": [], "lm-free": []}


def _run(tmp: Path, name: str, tracker: str = "pf", *extra: str, frames: str = "0:30") -> tuple[Path, Path]:
    out, rrd = tmp / f"{name}.run.mcap", tmp / f"{name}.rrd"
    argv = ["run", str(DEMO), "--tracker", tracker, *FAST[tracker], "--frames", frames, "--out", str(out),
            "--rrd", str(rrd), "--no-timings", *extra]
    assert replay_main(argv) == 0
    return out, rrd


@pytest.mark.parametrize("tracker", ["pf", "lm"])
def test_same_inputs_and_seed_give_identical_bytes_and_rerun_content(tmp_path: Path, tracker: str) -> None:
    a, ra = _run(tmp_path, "a", tracker, "--seed", "3", "--occlude", "drop=0.3")
    b, rb = _run(tmp_path, "b", tracker, "--seed", "3", "--occlude", "drop=0.3")
    assert a.read_bytes() == b.read_bytes()
    assert rrd_columns(ra) == rrd_columns(rb)
    c, _ = _run(tmp_path, "c", tracker, "--seed", "4", "--occlude", "drop=0.3")
    assert c.read_bytes() != a.read_bytes()  # the seed reaches the occlusion (and the pf's draws)


def test_run_file_holds_every_frame_and_its_lineage(tmp_path: Path) -> None:
    out, rrd = _run(tmp_path, "pf", "pf", "--seed", "1", "--occlude", "finger=index@12-20", frames="10:40")
    run = read_run(out)
    assert list(run.frames) == list(range(10, 40))
    lineage = run.lineage
    assert lineage["input"]["sha256"] == sha256_file(DEMO)
    assert lineage["priors"]["sha256"] == sha256_file(PRIORS)
    assert lineage["tracker"] == "pf" and lineage["seed"] == 1 and lineage["frames"] == [10, 40]
    assert lineage["occlusion"]["spec"] == "finger=index@12-20"
    assert lineage["settings"]["n_particles"] == 64
    assert len(lineage["run_id"]) == 16
    # The occluded keypoints are exactly the spec's (the demo has no missing keypoints there).
    assert run.hidden[2:10, 5:9].all() and not run.hidden[:2].any() and not run.hidden[:, :5].any()
    assert run.model_names[0] == "free" and len(run.model_names) == 6
    assert np.allclose(run.posterior.sum(axis=1), 1.0)
    assert run.summary["frames"] == 30 and run.summary["mean_error_mm"] is not None
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert topics == {S.TOPIC_CALIBRATION, S.TOPIC_RUN_ESTIMATE, S.TOPIC_RUN_DECISION, S.TOPIC_RUN_PARTICLES,
                      S.TOPIC_RUN_SCALARS, S.TOPIC_TF, S.TOPIC_RUN_SCENE, S.TOPIC_RUN_ANNOTATIONS, S.TOPIC_RUN_SHAPE,
                      S.TOPIC_RUN_RECOVERY}
    assert [(r.frame, r.source) for r in run.shapes] == [(10, "recording")]  # ground truth: the recording's own
    assert lineage["shape"]["source"] == "recording" and lineage["shape"]["recording_shape"] == "ground-truth"
    entities = set(rrd_columns(rrd))
    for entity in ("world/camera/estimate", "world/camera/occluded", "world/camera/ground_truth",
                   "world/tracker/joints", "world/tracker/hand", "world/tracker/particles", "world/tracker/fingertips",
                   "posterior/free", "evidence/free", "error/mpjpe_mm", "tracker/ess", "posterior_bands/image",
                   "posterior_bands/cursor", "legend", "decisions"):
        assert f"/{entity}" in entities or f"/{entity} (static)" in entities, entity


def test_lm_runs_record_the_per_model_fits(tmp_path: Path) -> None:
    out, _ = _run(tmp_path, "lm", "lm", frames="0:5")
    with open(out, "rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
    assert S.TOPIC_RUN_FITS in topics and S.TOPIC_RUN_PARTICLES not in topics


def test_the_mask_is_the_seeded_spec_and_spares_the_first_frame() -> None:
    spec = parse_occlusion("drop=0.5")
    a = run_mask(spec, 100, 10, rngs(7)[1])
    b = run_mask(spec, 100, 10, rngs(7)[1])
    assert np.array_equal(a, b) and not a[10].any() and 0.4 < a.mean() < 0.6


def test_timings_are_recorded_by_default(tmp_path: Path) -> None:
    out = tmp_path / "t.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "lm-free", "--frames", "0:5", "--out", str(out), "--no-rrd"]) == 0
    run = read_run(out)
    assert np.all(run.compute_seconds > 0) and run.summary["tracking_fps"] > 0


@pytest.mark.parametrize("argv, message", [
    (["--occlude", "drop=2"], "--occlude"),
    (["--frames", "5:2"], "--frames"),
    (["--frames", "x"], "--frames"),
    (["--particles", "0"], "--particles"),
    (["--seed", "-1"], "--seed"),
    (["--rrd", "view.txt"], ".rrd"),
    (["--priors", "/nonexistent/priors.npz"], "priors.npz"),
])
def test_bad_arguments_give_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               argv: list[str], message: str) -> None:
    out = tmp_path / "x.run.mcap"
    view = [] if "--rrd" in argv else ["--no-rrd"]
    assert replay_main(["run", str(DEMO), "--out", str(out), *view, *argv]) == 2
    assert message in one_line_error(capsys)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_outputs_are_never_overwritten_or_half_written(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "x.run.mcap"
    out.write_bytes(b"keep")
    assert replay_main(["run", str(DEMO), "--out", str(out), "--no-rrd"]) == 2
    assert "exists" in one_line_error(capsys) and out.read_bytes() == b"keep"
    assert replay_main(["run", str(DEMO), "--out", str(DEMO), "--force", "--no-rrd"]) == 2
    assert "input" in one_line_error(capsys)

    from handreplay.replay import runner

    calls = {"n": 0}
    original = runner.Observation.from_array

    def interrupt(*args: object, **kwargs: object) -> object:
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(runner.Observation, "from_array", interrupt)
    fresh = tmp_path / "y.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "lm-free", "--out", str(fresh), "--rrd",
                        str(tmp_path / "y.rrd")]) == 130
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.run.mcap"]


def test_missing_or_broken_recordings_give_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert replay_main(["run", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "o.mcap"), "--no-rrd"]) == 2
    one_line_error(capsys)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(DEMO.read_bytes()[:5000])
    assert replay_main(["run", str(broken), "--out", str(tmp_path / "o.mcap"), "--no-rrd"]) == 2
    assert "broken.mcap" in one_line_error(capsys)
    assert not (tmp_path / "o.mcap").exists()


def test_not_a_run_file_is_refused(tmp_path: Path) -> None:
    from handreplay.common.errors import InputError

    with pytest.raises(InputError, match="not a handreplay run"):
        read_run(DEMO)


def test_run_records_the_dataset_version_and_warns_when_the_recording_changed(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    from handreplay.recorder.cli import main as recorder_main

    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(DEMO, data / "seq.mcap")
    assert recorder_main(["dataset", "commit", "--root", str(data), "-m", "first"]) == 0
    capsys.readouterr()
    out = tmp_path / "a.run.mcap"
    assert replay_main(["run", str(data / "seq.mcap"), "--tracker", "lm-free", "--frames", "0:3", "--out", str(out),
                        "--no-rrd"]) == 0
    claim = read_run(out).lineage["input"]["dataset"]
    assert claim["version"] and claim["path"] == "seq.mcap" and claim["sha256_expected"] == sha256_file(DEMO)
    assert "warning" not in capsys.readouterr().err
    shutil.copy(next((ROOT / "recordings" / "train").glob("*.mcap")), data / "seq.mcap")
    assert replay_main(["run", str(data / "seq.mcap"), "--tracker", "lm-free", "--frames", "0:3", "--out", str(out),
                        "--no-rrd", "--force"]) == 0
    err = capsys.readouterr().err
    assert "has changed since dataset version" in err and claim["version"][:12] in err


@pytest.mark.slow
def test_a_killed_run_leaves_a_file_that_recover_salvages_up_to_the_last_chunk(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    argv = ["-m", "handreplay.replay.cli", "run", str(DEMO), "--tracker", "pf-free", "--particles", "1000", "--frames", "0:300",
            "--no-rrd", "--no-timings", "--full-particles"]
    complete = tmp_path / "complete.run.mcap"
    killed = tmp_path / "killed.run.mcap"
    proc = subprocess.Popen([sys.executable, *argv, "--out", str(killed)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    partial: list[Path] = []
    # Whole particle clouds are ~100 kB a frame: two 4 MB chunks are flushed after ~80 frames.
    while time.monotonic() < deadline and proc.poll() is None:
        partial = list(tmp_path.glob(".killed.run.mcap.*.tmp"))
        if partial and partial[0].stat().st_size > 9_000_000:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert partial and not killed.exists(), "the writer finished or never wrote before the kill"
    salvaged = tmp_path / "salvaged.run.mcap"
    assert replay_main(["recover", str(partial[0]), str(salvaged)]) == 3
    assert subprocess.run([sys.executable, *argv, "--out", str(complete)], cwd=ROOT, capture_output=True, check=False).returncode == 0
    got, ref = read_run(salvaged), read_run(complete)
    n = len(got.frames)
    assert n >= 40 and list(got.frames) == list(range(n)) and n < 300
    assert got.lineage == ref.lineage
    assert np.array_equal(got.poses, ref.poses[:n]) and got.decisions == ref.decisions[:n]


def test_the_tracker_starts_on_the_first_frame_that_shows_enough_keypoints(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import dataclasses

    from handreplay.formats.recording_io import read_recording, write_recording

    rec = read_recording(DEMO)
    keypoints = rec.keypoints[:20].copy()
    keypoints[:5, 3:, 2] = 0.0  # frames 0-4 show 3 keypoints: too few to start from
    short = dataclasses.replace(rec, keypoints=keypoints, timestamps_ns=rec.timestamps_ns[:20], poses=rec.poses[:20],
                                joints=rec.joints[:20], labels=rec.labels[:20], phase=rec.phase[:20],
                                fit_residual=None, info=dataclasses.replace(rec.info, executions=[]))
    path = tmp_path / "late.mcap"
    write_recording(path, short)
    out = tmp_path / "late.run.mcap"
    assert replay_main(["run", str(path), "--tracker", "lm-free", "--out", str(out), "--no-rrd",
                        "--occlude", "drop=0.5"]) == 0
    run = read_run(out)
    assert list(run.frames) == list(range(5, 20)) and run.summary["first_frame"] == 5
    assert not run.hidden[0].any()  # the start frame is never occluded
    keypoints[:, 3:, 2] = 0.0
    write_recording(path, dataclasses.replace(short, keypoints=keypoints), overwrite=True)
    assert replay_main(["run", str(path), "--tracker", "lm-free", "--out", str(out), "--no-rrd", "--force"]) == 2
    assert "late.mcap" in one_line_error(capsys) and read_run(out).summary["first_frame"] == 5  # old run kept
