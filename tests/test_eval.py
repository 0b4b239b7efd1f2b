"""replay.evaluate and `replay eval`: metrics against hand-computed answers, pooling, the recording lookup, errors."""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from support import DEMO, ROOT, one_line_error, tiny_run

from handreplay.formats.recording import WRIST_ESTIMATED, WRIST_MEASURED, Recording, SequenceInfo
from handreplay.formats.recording_io import read_recording, write_recording
from handreplay.formats.run_file import read_run
from handreplay.replay.cli import main as replay_main
from handreplay.replay.evaluate import (
    METRICS,
    FrameSeries,
    RunMetrics,
    aggregate,
    evaluate_file,
    evaluate_run,
    markdown_table,
    pooled,
)


def fake_run(tmp: Path, recording: Path = DEMO, tracker: str = "pf", *extra: str, name: str = "a") -> Path:
    out = tmp / f"{name}.run.mcap"
    assert replay_main(["run", str(recording), "--tracker", tracker, "--frames", "0:30", "--no-rrd", "--out", str(out),
                        "--no-timings", *extra]) == 0
    return out


# -- metrics of one run, by hand

def test_metrics_of_a_known_offset_run() -> None:
    recording, run = tiny_run(["free", "free", "a", "a"])
    m = evaluate_run(run, recording)
    v, n = m.values, m.counts
    assert v["mpjpe_mm"] == pytest.approx(5.0) and n["mpjpe_mm"] == 4 * 21
    assert v["wa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-9) and n["wa_mpjpe_mm"] == 4 * 20
    # occluded: the four index keypoints of frame 1 (keypoint 20 of frame 0 was missing, not occluded)
    assert n["occ_mpjpe_mm"] == 4 and v["occ_mpjpe_mm"] == pytest.approx(5.0)
    assert v["occluded_share"] == pytest.approx(4 / (4 * 21 - 1))
    camera, truth = recording.camera, recording.joints
    px = np.linalg.norm(camera.project(truth + [0.003, 0.004, 0.0]) - camera.project(truth), axis=-1)
    assert v["px"] == pytest.approx(px.mean()) and v["occ_px"] == pytest.approx(px[1, 5:9].mean())
    assert v["angle_deg"] == pytest.approx(2.0 / 20)
    # labels free free a a, decisions free a a free: 2 of 4 right, 1 of 2 action frames, latency 0
    assert v["decision_acc"] == 0.5 and v["action_acc"] == 0.5 and v["free_acc"] == 0.5
    assert v["latency_frames"] == 0.0 and v["detected"] == 1.0
    assert v["action_decided"] == 0.5
    assert v["ms_per_frame"] == pytest.approx(10.0)
    assert np.isnan(m.series.occ_wa_mm[0]) and m.series.occ_wa_mm[1] == pytest.approx(0.0, abs=1e-9)


def test_pa_mpjpe_and_lost_tracks_of_a_run_that_turns_the_hand_over() -> None:
    recording, run = tiny_run(["free"] * 4)
    assert run.joints.shape[0] == 4  # the tiny run: 4 frames; stretch it to 30 by repetition
    T = 30
    idx = np.arange(T) % 4
    joints = recording.joints[idx]
    keypoints = recording.keypoints[idx].copy()
    keypoints[:, 20, 2] = 1.0
    keypoints[25:, :, 2] = 0.0  # the hand leaves the image on the last 5 frames
    rec = Recording(keypoints, np.arange(T, dtype=np.int64) * 33_000_000, recording.camera, recording.shape,
                    joints=joints)
    estimate = joints + [0.003, 0.004, 0.0]
    # Frames 5-16 (12 frames) and 22-29: the hand half as big and turned 180 degrees about its centroid. Such a
    # similarity is what Procrustes with scale removes: PA error 0, wrist-aligned error far above 30 mm.
    turned = estimate.copy()
    c = estimate.mean(axis=1, keepdims=True)
    turned = c + 0.5 * (estimate - c) * [-1.0, -1.0, 1.0]
    for frames in (slice(5, 17), slice(22, 30)):
        estimate[frames] = turned[frames]
    run = dataclasses.replace(run, frames=np.arange(T), timestamps_ns=np.arange(T), poses=np.zeros((T, 27)),
                              joints=estimate, keypoints=rec.camera.project(estimate), hidden=np.zeros((T, 21), bool),
                              models=["free"] * T, phases=np.full(T, np.nan), decisions=["free"] * T,
                              reasons=["hold"] * T, log_evidence=np.zeros((T, 2)), posterior=np.full((T, 2), 0.5),
                              compute_seconds=np.full(T, 0.01))
    m = evaluate_run(run, rec)
    v, n = m.values, m.counts
    assert m.series.wa_mm[5:17].min() > 30.0
    assert v["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-9) and n["pa_mpjpe_mm"] == T * 21
    # 5-16 is a lost track (12 frames); 22-29 is 3 observed frames, then the hand is out of the image.
    assert v["lost_frames"] == pytest.approx(12 / T) and n["lost_frames"] == T
    assert v["lost_tracks"] == 1.0 and n["lost_tracks"] == 1
    assert v["recoveries"] == 0.0
    records = aggregate([m, dataclasses.replace(m, values={**m.values, "lost_tracks": 0.0})])
    assert "1/2" in markdown_table(records, ["tracker", "lost_tracks"])


@pytest.mark.parametrize("info", [SequenceInfo(wrist=WRIST_ESTIMATED), SequenceInfo(extra={"joint0": "estimated"})])
def test_a_wrist_the_recording_does_not_measure_is_not_scored(info: SequenceInfo) -> None:
    # The run is exact at joints 1-20 and 40 mm off at the wrist on every one of 30 frames. Where the recording's
    # joint 0 is not measured (declared, or the note of a recording imported before the key) nothing counts it:
    # every error is 0 over 20 joints and no track is lost. Where it is measured, the same run is lost throughout.
    recording, run = tiny_run(["free"] * 4)
    T = 30
    joints = recording.joints[np.arange(T) % 4]
    keypoints = recording.keypoints[np.arange(T) % 4].copy()
    keypoints[..., 2] = 1.0
    estimate = joints.copy()
    estimate[:, 0] += [0.0, 0.04, 0.0]
    run = dataclasses.replace(run, frames=np.arange(T), timestamps_ns=np.arange(T), poses=np.zeros((T, 27)),
                              joints=estimate, keypoints=recording.camera.project(estimate),
                              hidden=np.zeros((T, 21), bool), models=["free"] * T, phases=np.full(T, np.nan),
                              decisions=["free"] * T, reasons=["hold"] * T, log_evidence=np.zeros((T, 2)),
                              posterior=np.full((T, 2), 0.5), compute_seconds=np.full(T, 0.01))
    unmeasured = Recording(keypoints, np.arange(T, dtype=np.int64) * 33_000_000, recording.camera, recording.shape,
                           joints=joints, info=info)
    v, n = (m := evaluate_run(run, unmeasured)).values, m.counts
    for key in ("mpjpe_mm", "wa_mpjpe_mm", "pa_mpjpe_mm", "px", "obs_px"):
        assert v[key] == pytest.approx(0.0, abs=1e-4) and n[key] == T * 20, key  # float32 keypoints
    assert v["lost_tracks"] == 0.0 and np.allclose(m.series.wa_mm, 0.0)
    measured = dataclasses.replace(unmeasured, info=SequenceInfo(wrist=WRIST_MEASURED))
    for wrist_measured in (measured, dataclasses.replace(unmeasured, info=SequenceInfo())):
        v, n = (m := evaluate_run(run, wrist_measured)).values, m.counts
        assert v["wa_mpjpe_mm"] == pytest.approx(40.0) and n["wa_mpjpe_mm"] == T * 20
        assert v["mpjpe_mm"] == pytest.approx(40.0 / 21) and n["mpjpe_mm"] == T * 21 and n["pa_mpjpe_mm"] == T * 21
        assert v["lost_tracks"] == 1.0 and v["lost_frames"] == 1.0


def test_a_recording_without_ground_truth_gets_2d_metrics_against_the_visible_observations() -> None:
    recording, run = tiny_run(["free"] * 4)
    bare = Recording(recording.keypoints, recording.timestamps_ns, recording.camera, recording.shape)
    m = evaluate_run(run, bare)
    assert math.isnan(m.values["mpjpe_mm"]) and m.counts["mpjpe_mm"] == 0
    assert m.counts["obs_px"] == 4 * 21 - 1  # the missing keypoint is not compared
    assert m.values["obs_px"] > 0 and math.isnan(m.values["decision_acc"])


def _row(seed: int, value: float, count: int, tracker: str = "lm") -> RunMetrics:
    info = {"tracker": tracker, "shape": "recording", "occlusion": "none", "seed": seed}
    values = {k: float("nan") for k in METRICS}
    counts = {k: 0 for k in METRICS}
    values["mpjpe_mm"], counts["mpjpe_mm"] = value, count
    return RunMetrics(info, values, counts, FrameSeries(np.zeros(0), None, [], np.zeros(0), np.zeros(0)))


def test_runs_pool_by_count_within_a_seed_and_average_over_seeds() -> None:
    rows = [_row(0, 10.0, 1), _row(0, 4.0, 2), _row(1, 8.0, 5)]
    assert pooled(rows[:2], "mpjpe_mm") == (6.0, 3)
    (record,) = aggregate(rows)
    assert record["runs"] == 3 and record["seeds"] == 2
    assert record["mpjpe_mm"] == pytest.approx(7.0) and record["mpjpe_mm_std"] == pytest.approx(1.0)
    assert math.isnan(record["px"])


# -- real run files

def test_eval_agrees_with_the_runs_own_summary(tmp_path: Path, fake: None) -> None:
    out = fake_run(tmp_path, DEMO, "pf", "--occlude", "drop=0.3", "--seed", "2")
    m = evaluate_file(out)
    summary = read_run(out).summary
    assert m.values["mpjpe_mm"] == pytest.approx(summary["mean_error_mm"])
    assert m.values["wa_mpjpe_mm"] == pytest.approx(summary["mean_wrist_aligned_error_mm"])
    assert m.values["px"] == pytest.approx(summary["mean_pixel_error"])
    assert 0.15 < m.values["occluded_share"] < 0.45
    assert m.info["frames"] == 30 and m.series.labels == read_recording(DEMO).labels[:30]
    # the fake decides for the first action on frames 10-19, free elsewhere
    assert m.values["action_decided"] == pytest.approx(10 / 30)


def test_a_run_of_a_recording_without_a_measured_wrist_summarises_as_eval_scores(tmp_path: Path, fake: None) -> None:
    demo = read_recording(DEMO)
    path = tmp_path / "no-wrist.mcap"
    write_recording(path, dataclasses.replace(demo, info=dataclasses.replace(demo.info, wrist=WRIST_ESTIMATED)))
    out = fake_run(tmp_path, path, "pf", "--seed", "2")
    m, summary = evaluate_file(out), read_run(out).summary
    assert m.counts["mpjpe_mm"] == 30 * 20
    assert m.values["mpjpe_mm"] == pytest.approx(summary["mean_error_mm"])
    assert m.values["wa_mpjpe_mm"] == pytest.approx(summary["mean_wrist_aligned_error_mm"])
    assert m.values["px"] == pytest.approx(summary["mean_pixel_error"])
    measured = evaluate_file(fake_run(tmp_path, DEMO, "pf", "--seed", "2", name="b"))
    assert m.values["wa_mpjpe_mm"] != pytest.approx(measured.values["wa_mpjpe_mm"])


def test_replay_eval_writes_tables_and_plots(tmp_path: Path, fake: None, capsys: pytest.CaptureFixture[str]) -> None:
    runs = [fake_run(tmp_path, DEMO, t, "--occlude", o, name=f"{t}-{i}")
            for t in ("pf", "lm-free") for i, o in enumerate(["none", "drop=0.4"])]
    capsys.readouterr()
    assert replay_main(["eval", *map(str, runs), "--out", str(tmp_path / "eval")]) == 0
    table = capsys.readouterr().out
    assert table.startswith("| tracker | shape | occlusion |") and len(table.strip().splitlines()) == 2 + 4
    for name in ("summary.md", "summary.csv", "runs.csv", "error_vs_occlusion.png", "error_over_time.png",
                 "confusion.png"):
        assert (tmp_path / "eval" / name).is_file(), name
    first = (tmp_path / "eval" / "error_over_time.png").read_bytes()
    assert replay_main(["eval", *map(str, runs), "--out", str(tmp_path / "eval")]) == 0
    assert (tmp_path / "eval" / "error_over_time.png").read_bytes() == first  # deterministic PNG


def test_a_moved_recording_is_found_with_recordings_dir_and_a_changed_one_is_refused(
        tmp_path: Path, fake: None, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    data.mkdir()
    copy = data / "rec.mcap"
    shutil.copyfile(DEMO, copy)
    out = fake_run(tmp_path, copy, "lm-free")
    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.move(copy, moved / "rec.mcap")
    capsys.readouterr()
    assert replay_main(["eval", str(out)]) == 2
    error = one_line_error(capsys)
    assert "not found" in error and "--recordings" in error
    assert replay_main(["eval", str(out), "--recordings", str(moved)]) == 0
    capsys.readouterr()
    shutil.copyfile(ROOT / "recordings" / "train" / "synth-s00.mcap", moved / "rec.mcap")
    assert replay_main(["eval", str(out), "--recordings", str(moved)]) == 2
    assert "sha256 differs" in one_line_error(capsys)


def test_a_file_that_is_not_a_run_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert replay_main(["eval", str(DEMO)]) == 2
    assert "not a handreplay run" in one_line_error(capsys)
    junk = tmp_path / "junk.run.mcap"
    junk.write_bytes(b"not mcap at all")
    assert replay_main(["eval", str(junk)]) == 2
    assert str(junk) in one_line_error(capsys)
    assert replay_main(["eval", str(tmp_path / "missing.run.mcap")]) == 2
    assert "no such file" in one_line_error(capsys)
