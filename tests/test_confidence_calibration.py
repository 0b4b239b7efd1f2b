"""Confidences calibrated against the error they predict: the isotonic fit, its file, `replay calibrate` and runs."""

from __future__ import annotations

import itertools
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from support import DEMO, one_line_error

from handreplay.common.errors import InputError
from handreplay.formats.calibration_file import (
    CalibrationFile,
    calibration_bytes,
    load_calibration,
    save_calibration,
)
from handreplay.formats.recording_io import read_recording, write_recording
from handreplay.formats.run_file import read_run
from handreplay.replay.calibration import recording_pairs
from handreplay.replay.cli import main as replay_main
from handreplay.replay.run_lineage import identity
from handreplay.replay.runner import corrupted_keypoints
from handreplay.tracking.confidence_calibration import (
    ConfidenceCalibration,
    pool_adjacent_violators,
    weighted_median,
)
from handreplay.tracking.corruption import parse_corruption


def _brute_force_isotonic(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The least-squares non-decreasing fit by enumeration: the optimum is constant on contiguous blocks, each at its
    weighted mean, so the best of every partition into blocks whose means do not decrease is the answer."""
    n, best, best_cost = len(y), None, np.inf
    for cuts in itertools.product((False, True), repeat=n - 1):
        edges = [0] + [i + 1 for i, cut in enumerate(cuts) if cut] + [n]
        f = np.concatenate([np.full(b - a, np.average(y[a:b], weights=w[a:b])) for a, b in zip(edges, edges[1:])])
        if np.all(np.diff(f) >= -1e-12):
            cost = float(np.sum(w * (y - f) ** 2))
            if cost < best_cost - 1e-12:
                best, best_cost = f, cost
    assert best is not None
    return best


def test_pool_adjacent_violators_gives_the_known_answer_and_the_brute_force_optimum() -> None:
    assert np.allclose(pool_adjacent_violators(np.array([1.0, 3, 2, 4])), [1, 2.5, 2.5, 4])
    assert np.allclose(pool_adjacent_violators(np.array([3.0, 2, 1])), [2, 2, 2])
    assert np.allclose(pool_adjacent_violators(np.array([1.0, 0]), np.array([3.0, 1])), [0.75, 0.75])
    rng = np.random.default_rng(0)
    for _ in range(40):
        n = int(rng.integers(1, 10))
        y = rng.integers(0, 2, n).astype(float) if rng.random() < 0.5 else rng.normal(size=n)
        w = rng.uniform(0.1, 3.0, n)
        assert np.allclose(pool_adjacent_violators(y, w), _brute_force_isotonic(y, w), atol=1e-9)


def test_the_calibration_is_monotone_in_0_1_and_learns_which_confidences_are_outliers() -> None:
    rng = np.random.default_rng(1)
    n = 20000
    conf = rng.uniform(0.05, 1.0, n)
    outlier = rng.random(n) < np.where(conf < 0.5, 0.6, 0.02)  # low confidence: mostly outliers
    error = np.where(outlier, rng.uniform(30, 80, n), np.hypot(*rng.normal(0, 1.0, (2, n))))
    cal = ConfidenceCalibration().fit(conf, error, rng.integers(0, 3, n))
    # the core's scale is the inlier noise (1 px; the median's own error and the outliers move it a little)
    assert cal.scale_px_ is not None and 0.9 < cal.scale_px_ < 1.4
    grid = np.linspace(0, 1.2, 500)
    p = cal.transform(grid)
    assert np.all(np.diff(p) >= 0) and p[0] == 0.0 and np.all(p[1:] > 0) and p.max() <= 1.0
    assert cal.transform(np.array([0.3]))[0] == pytest.approx(0.4, abs=0.05)
    assert cal.transform(np.array([0.8]))[0] == pytest.approx(0.98, abs=0.02)
    assert cal.knots_confidence_.size < 200  # pooled blocks, not one knot a pair
    with pytest.raises(ValueError, match="not fitted"):
        ConfidenceCalibration().transform(grid)


def test_every_subject_weighs_the_same() -> None:
    # subject a: 900 pairs all inliers at confidence 0.5; subject b: 100 pairs all outliers at 0.5
    conf = np.full(1000, 0.5)
    error = np.concatenate([np.full(900, 1.0), np.full(100, 50.0)])
    groups = np.array(["a"] * 900 + ["b"] * 100)
    cal = ConfidenceCalibration(threshold_px=5.0).fit(conf, error, groups)
    assert cal.transform(np.array([0.5]))[0] == pytest.approx(0.5)
    assert cal.inlier_share_ == pytest.approx(0.5)
    assert weighted_median(np.array([1.0, 2, 3]), np.array([1.0, 1, 5])) == 3.0


def _file(cal: ConfidenceCalibration) -> CalibrationFile:
    return CalibrationFile(cal, [{"name": "x.mcap", "sha256": "0" * 64, "subject": "s", "source": "t", "pairs": 3}],
                           parse_corruption("outliers=0.1:30-80").to_dict(), 7, {"handreplay": "test"})


def test_a_calibration_file_round_trips_byte_for_byte(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    cal = ConfidenceCalibration().fit(rng.uniform(0.1, 1, 500), rng.exponential(2.0, 500))
    path = tmp_path / "cal.npz"
    save_calibration(path, _file(cal))
    back = load_calibration(path)
    assert calibration_bytes(back) == path.read_bytes()
    grid = np.linspace(0, 1, 101)
    assert np.array_equal(back.calibration.transform(grid), cal.transform(grid))
    assert back.seed == 7 and back.corruption == parse_corruption("outliers=0.1:30-80").to_dict()
    assert back.calibration.threshold_px_ == cal.threshold_px_ and back.training[0]["name"] == "x.mcap"


def _rewrite(src: Path, dst: Path, meta_edit: object = None, arrays: dict[str, np.ndarray] | None = None) -> None:
    from handreplay.common.npz import npz_bytes

    with zipfile.ZipFile(src) as z:
        meta = json.loads(str(np.load(z.open("metadata.npy"))))
        stored = {n.removesuffix(".npy"): np.load(z.open(n)) for n in z.namelist() if n != "metadata.npy"}
    if callable(meta_edit):
        meta_edit(meta)
    stored = arrays if arrays is not None else stored
    dst.write_bytes(npz_bytes(meta, sorted(stored.items())))


@pytest.mark.parametrize("edit, arrays, message", [
    (lambda m: m.update(format="handreplay.priors"), None, "not a confidence-calibration file"),
    (lambda m: m.update(version=9), None, "version 9 is not supported"),
    (lambda m: m["fit"].update(threshold_px="3"), None, "fit.threshold_px"),
    (lambda m: m["fit"].pop("n_pairs"), None, "fit.n_pairs is missing"),
    (lambda m: m["settings"].update(coverage=2.0), None, "settings.coverage"),
    (lambda m: m.update(seed=-1), None, "seed"),
    (None, {"knots_confidence": np.array([0.2, 0.1]), "knots_probability": np.array([0.5, 0.6])}, "must increase"),
    (None, {"knots_confidence": np.array([0.1, 0.2]), "knots_probability": np.array([0.6, 0.5])}, "non-decreasing"),
    (None, {"knots_confidence": np.array([0.1, 0.2]), "knots_probability": np.array([0.5, np.nan])}, "NaN"),
    (None, {"knots_confidence": np.array([0.1, 0.2])}, "expected knots_confidence and knots_probability"),
    (None, {"knots_confidence": np.array([0.1, 0.2]), "knots_probability": np.array([0.5])}, "shape"),
])
def test_a_wrong_or_corrupt_calibration_file_is_one_clear_input_error(tmp_path: Path, edit: object,
                                                                      arrays: dict[str, np.ndarray] | None,
                                                                      message: str) -> None:
    good = tmp_path / "good.npz"
    save_calibration(good, _file(ConfidenceCalibration(threshold_px=3.0).fit(np.array([0.2, 0.9]),
                                                                              np.array([9.0, 1.0]))))
    bad = tmp_path / "bad.npz"
    _rewrite(good, bad, edit, arrays)
    with pytest.raises(InputError, match=message) as error:
        load_calibration(bad)
    assert error.value.path == bad
    truncated = tmp_path / "cut.npz"
    truncated.write_bytes(good.read_bytes()[:100])
    with pytest.raises(InputError):
        load_calibration(truncated)


def _constant(tmp: Path, value: float) -> Path:
    cal = ConfidenceCalibration.from_arrays({"knots_confidence": np.array([0.5]),
                                             "knots_probability": np.array([value])}, threshold_px=3.0, inlier_share=1.0, n_pairs=1,
                                            n_groups=1)
    path = tmp / "constant.npz"
    save_calibration(path, _file(cal))
    return path


def _run(tmp: Path, name: str, *extra: str, tracker: str = "lm-free") -> Path:
    out = tmp / f"{name}.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", tracker, "--frames", "300:340", "--out", str(out), "--no-rrd",
                        "--no-timings", *extra]) == 0
    return out


@pytest.mark.parametrize("tracker", ["lm-free", "pf"])
def test_a_calibration_to_one_value_tracks_as_confidences_all_set_to_it(tmp_path: Path, tracker: str) -> None:
    """The invariant: mapping every confidence to v (the calibration) and redrawing every confidence in v..v (the
    corruption) give the tracker the same observations, so the same estimates."""
    cal = _constant(tmp_path, 0.37)
    a = read_run(_run(tmp_path, "a", "--confidence-calibration", str(cal), tracker=tracker))
    b = read_run(_run(tmp_path, "b", "--corrupt", "confidence=redraw:0.37-0.37", tracker=tracker))
    plain = read_run(_run(tmp_path, "plain", tracker=tracker))
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.joints, b.joints)
    assert not np.array_equal(a.poses, plain.poses)  # the confidences matter: the invariant is not vacuous
    assert a.lineage["confidence_calibration"]["sha256"] == identity(a.lineage)["confidence_calibration"]
    assert "confidence_calibration" not in plain.lineage and "confidence_calibration" not in identity(plain.lineage)
    assert a.lineage["run_id"] != plain.lineage["run_id"]


def test_calibrate_learns_from_the_keypoints_a_corrupted_run_sees(tmp_path: Path) -> None:
    spec = "outliers=0.1:30-80:0.2-0.5,confidence=redraw:0.6-1"
    out = tmp_path / "cal.npz"
    assert replay_main(["calibrate", str(DEMO), "--corrupt", spec, "--seed", "3", "--out", str(out)]) == 0
    file = load_calibration(out)
    assert file.corruption == parse_corruption(spec).to_dict() and file.seed == 3
    rec = read_recording(DEMO)
    assert file.training[0]["sha256"] and file.training[0]["subject"] == rec.info.subject
    c = file.calibration
    # below 0.5 only outliers, above 0.6 only inliers (the corruption's ranges): the curve learnt it
    assert c.transform(np.array([0.3]))[0] < 0.05 and c.transform(np.array([0.8]))[0] > 0.95
    # the pairs are the confidences a `replay run --corrupt SPEC --seed 3` sees, in its drawing
    from handreplay.formats.recording_io import RecordingReader

    with RecordingReader(DEMO) as reader:
        _, seen = corrupted_keypoints(reader, parse_corruption(spec), 3)
    assert seen is not None
    pairs = recording_pairs(DEMO, parse_corruption(spec), 3)
    visible = seen[..., 2] > 0
    assert np.array_equal(np.sort(pairs.confidence), np.sort(seen[..., 2][visible].astype(float)))
    assert replay_main(["calibrate", "--info", str(out)]) == 0


def test_calibrate_refuses_a_recording_without_ground_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    rec = read_recording(DEMO)
    rec.joints = None
    rec.poses = None
    bare = tmp_path / "bare.mcap"
    write_recording(bare, rec)
    assert replay_main(["calibrate", str(bare), "--out", str(tmp_path / "c.npz")]) != 0
    line = one_line_error(capsys)
    assert "bare.mcap" in line and "ground-truth joints" in line


def test_a_sweep_passes_the_calibration_to_every_run_and_refuses_a_bad_file_at_once(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from handreplay.replay.sweep import grid

    cal = _constant(tmp_path, 0.5)
    jobs = grid([DEMO], ["lm-free", "pf"], ["none"], [0, 1], confidence_calibration=cal)
    assert len(jobs) == 4 and all(job.spec.confidence_calibration == cal for job in jobs)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an archive")
    assert replay_main(["sweep", str(DEMO), "--out", str(tmp_path / "sweep"), "--trackers", "lm-free",
                        "--confidence-calibration", str(bad)]) != 0
    assert "bad.npz" in one_line_error(capsys)
    assert not (tmp_path / "sweep").exists()


def test_view_of_a_calibrated_run_is_the_log_replay_run_wrote(tmp_path: Path) -> None:
    from support import rrd_columns

    cal = _constant(tmp_path, 0.37)
    out, rrd = tmp_path / "c.run.mcap", tmp_path / "c.rrd"
    assert replay_main(["run", str(DEMO), "--tracker", "lm-free", "--frames", "300:320", "--no-timings",
                        "--corrupt", "outliers=0.1:30-80", "--confidence-calibration", str(cal), "--out", str(out),
                        "--rrd", str(rrd)]) == 0
    again = tmp_path / "again.rrd"
    assert replay_main(["view", str(out), "--out", str(again)]) == 0
    assert rrd_columns(again) == rrd_columns(rrd)  # the calibrated confidences the tracker saw
    cal.write_bytes(cal.read_bytes() + b"\0")  # other bytes: the view refuses to guess
    assert replay_main(["view", str(out), "--out", str(tmp_path / "changed.rrd")]) != 0
