"""`recorder import openpose`: OpenPose per-frame JSON into a recording without ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support import one_line_error

from handreplay.formats.recording_io import read_recording
from handreplay.recorder.cli import main
from handreplay.recorder.importers.openpose import list_frames


def _hand(seed: int, conf: float | None = None) -> list[float]:
    rng = np.random.default_rng(seed)
    triples = np.column_stack([rng.uniform(0, 640, 21), rng.uniform(0, 480, 21),
                               np.full(21, conf) if conf is not None else rng.uniform(0.1, 1.0, 21)])
    return [float(v) for v in triples.ravel()]


def _frame(folder: Path, name: str, people: list[dict]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(json.dumps({"version": 1.3, "people": people}))


def _run(*argv: object) -> int:
    return main([str(a) for a in argv])


def test_person_choice_empty_frames_timestamps_and_calibration(tmp_path: Path) -> None:
    frames = tmp_path / "json"
    weak, strong = _hand(1, conf=0.2), _hand(2, conf=0.9)
    _frame(frames, "clip_000000000000_keypoints.json",
           [{"hand_right_keypoints_2d": weak, "hand_left_keypoints_2d": strong},
            {"hand_right_keypoints_2d": strong, "hand_left_keypoints_2d": weak}])
    _frame(frames, "clip_000000000001_keypoints.json", [])
    _frame(frames, "clip_000000000002_keypoints.json", [{"hand_right_keypoints_2d": [], "pose_keypoints_2d": [1, 2, 3]}])
    calibration = tmp_path / "cam.json"
    calibration.write_text(json.dumps({"fx": 500.0, "fy": 510.0, "cx": 300.0, "cy": 200.0, "width": 600, "height": 400}))
    out = tmp_path / "op.mcap"
    assert _run("import", "openpose", frames, "--out", out, "--fps", 10, "--calibration", calibration) == 0
    rec = read_recording(out)
    assert rec.n_frames == 3
    expected = np.array(strong, dtype=np.float32).reshape(21, 3)
    np.testing.assert_array_equal(rec.keypoints[0], expected)  # the person with the larger total confidence
    assert np.all(rec.keypoints[1:, :, 2] == 0)
    np.testing.assert_array_equal(rec.timestamps_ns, [0, 100_000_000, 200_000_000])
    assert (rec.camera.fx, rec.camera.fy, rec.camera.cx, rec.camera.cy, rec.camera.width, rec.camera.height) == (
        500.0, 510.0, 300.0, 200.0, 600, 400)
    assert rec.poses is None and rec.joints is None and rec.labels is None
    assert rec.info.source == "openpose" and rec.info.extra["frames_with_hand"] == "1"


def test_left_hand_mirror_and_natural_order(tmp_path: Path) -> None:
    frames = tmp_path / "json"
    a, b = _hand(3), _hand(4)
    _frame(frames, "f_10.json", [{"hand_left_keypoints_2d": b}])
    _frame(frames, "f_2.json", [{"hand_left_keypoints_2d": a}])
    assert [p.name for p in list_frames(frames)] == ["f_2.json", "f_10.json"]
    out = tmp_path / "left.mcap"
    assert _run("import", "openpose", frames, "--out", out, "--hand", "left", "--mirror", "--cx", 310) == 0
    rec = read_recording(out)
    a_kp = np.array(a).reshape(21, 3)
    np.testing.assert_allclose(rec.keypoints[0, :, 0], 2 * 310.0 - a_kp[:, 0], atol=1e-3)
    np.testing.assert_allclose(rec.keypoints[0, :, 1:], a_kp[:, 1:], atol=1e-4)
    np.testing.assert_allclose(rec.keypoints[1, :, 1], np.array(b).reshape(21, 3)[:, 1], atol=1e-3)
    assert rec.info.extra["mirrored"] == "true"


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"persons": []}), "'people' list"),
        (json.dumps({"people": [{"hand_right_keypoints_2d": [0.0] * 62}]}), "63 numbers"),
        ('{"people": [{"hand_right_keypoints_2d": [NaN' + ", 0" * 62 + "]}]}", "NaN"),
        (json.dumps({"people": [{"hand_right_keypoints_2d": ["a"] * 63}]}), "non-numbers"),
        (json.dumps({"people": [{"hand_right_keypoints_2d": [1.0, 2.0, 1.5] * 21}]}), "outside [0, 1]"),
        (json.dumps({"people": [3]}), "not an object"),
    ],
)
def test_malformed_json_exits_2_naming_the_file(tmp_path: Path, capsys, content: str, message: str) -> None:
    frames = tmp_path / "json"
    _frame(frames, "a.json", [{"hand_right_keypoints_2d": _hand(5)}])
    (frames / "b.json").write_text(content)
    out = tmp_path / "x.mcap"
    assert _run("import", "openpose", frames, "--out", out) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "b.json" in err and message in err
    assert not out.exists()


def test_missing_or_empty_folder_bad_calibration_and_existing_output(tmp_path: Path, capsys) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _run("import", "openpose", empty, "--out", tmp_path / "o.mcap") == 2
    assert "no .json files" in capsys.readouterr().err
    assert _run("import", "openpose", tmp_path / "nope", "--out", tmp_path / "o.mcap") == 2
    assert "no such folder" in capsys.readouterr().err
    frames = tmp_path / "json"
    _frame(frames, "a.json", [{"hand_right_keypoints_2d": _hand(6)}])
    calibration = tmp_path / "cam.json"
    calibration.write_text(json.dumps({"fx": 500.0, "fy": 500.0, "cx": 300.0, "cy": 200.0, "width": 600}))
    assert _run("import", "openpose", frames, "--out", tmp_path / "o.mcap", "--calibration", calibration) == 2
    assert "lacks height" in capsys.readouterr().err
    calibration.write_text(json.dumps({"fx": -1, "fy": 500.0, "cx": 300.0, "cy": 200.0, "width": 600, "height": 2}))
    assert _run("import", "openpose", frames, "--out", tmp_path / "o.mcap", "--calibration", calibration) == 2
    assert "positive" in capsys.readouterr().err
    out = tmp_path / "o.mcap"
    assert _run("import", "openpose", frames, "--out", out) == 0
    before = out.read_bytes()
    assert _run("import", "openpose", frames, "--out", out, "--fps", 5) == 2
    assert "--force" in capsys.readouterr().err and out.read_bytes() == before
    assert _run("import", "openpose", frames, "--out", out, "--force") == 0
    assert out.read_bytes() == before  # same input, same bytes


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"people": [{"hand_right_keypoints_2d": [' + "1" * 400 + ", 0" * 62 + "]}]}", "too large"),
        ('{"people": [{"hand_right_keypoints_2d": [1e300' + ", 0" * 62 + "]}]}", "beyond +-1e+07 px"),
        ('{"people": [{"hand_right_keypoints_2d": [1e400' + ", 0" * 62 + "]}]}", "infinite"),
        ('{"version": ' + "9" * 5000 + ', "people": []}', None),  # beyond int's 4300-digit limit; unused
    ],
)
def test_huge_numbers_exit_2_or_are_ignored(tmp_path: Path, capsys, content: str, message: str | None) -> None:
    frames = tmp_path / "json"
    _frame(frames, "a.json", [{"hand_right_keypoints_2d": _hand(5)}])
    (frames / "b.json").write_text(content)
    out = tmp_path / "x.mcap"
    if message is None:
        assert _run("import", "openpose", frames, "--out", out) == 0
        assert read_recording(out).n_frames == 2
        return
    assert _run("import", "openpose", frames, "--out", out) == 2
    err = one_line_error(capsys)
    assert "b.json" in err and message in err
    assert not out.exists()


def test_huge_calibration_numbers_exit_2(tmp_path: Path, capsys) -> None:
    frames = tmp_path / "json"
    _frame(frames, "a.json", [{"hand_right_keypoints_2d": _hand(6)}])
    calibration = tmp_path / "cam.json"
    calibration.write_text('{"fx": ' + "1" * 400 + ', "fy": 500, "cx": 300, "cy": 200, "width": 600, "height": 400}')
    assert _run("import", "openpose", frames, "--out", tmp_path / "o.mcap", "--calibration", calibration) == 2
    assert "cam.json: fx must be a finite number" in one_line_error(capsys)
    calibration.write_text('{"fx": 500, "fy": 500, "cx": 300, "cy": 200, "width": ' + "1" * 400 + ', "height": 400}')
    assert _run("import", "openpose", frames, "--out", tmp_path / "o.mcap", "--calibration", calibration) == 2
    assert "width must be a positive integer" in one_line_error(capsys)
    assert not (tmp_path / "o.mcap").exists()


@pytest.mark.parametrize("fps", ["inf", "1e-300", "nan", "-1"])
def test_bad_fps_exits_2_before_reading(tmp_path: Path, capsys, fps: str) -> None:
    frames = tmp_path / "json"
    _frame(frames, "a.json", [{"hand_right_keypoints_2d": _hand(6)}])
    assert _run("import", "openpose", frames, "--out", tmp_path / "o.mcap", "--fps", fps) == 2
    assert "--fps must be a finite frame rate in 0.001..10000" in one_line_error(capsys)
    assert not (tmp_path / "o.mcap").exists()


def test_output_in_a_missing_folder_is_refused_before_reading(tmp_path: Path, capsys) -> None:
    frames = tmp_path / "json"
    _frame(frames, "a.json", [{"hand_right_keypoints_2d": _hand(6)}])
    assert _run("import", "openpose", frames, "--out", tmp_path / "no" / "o.mcap") == 2
    assert "does not exist" in one_line_error(capsys) and not (tmp_path / "no").exists()


DEEP = "[" * 100_000 + "]" * 100_000


@pytest.mark.parametrize("target", ["frame", "calibration"])
@pytest.mark.parametrize("content, message", [
    (DEEP, "nested 100000 levels deep"),
    ('{"people": [], "x": ' + "[" * 65 + "]" * 65 + "}", "nested 66 levels deep"),
    (None, "above the cap of 64 MiB"),  # a sparse file one byte over the cap: refused before it is read
])
def test_deep_or_huge_json_is_refused_by_the_caps(tmp_path: Path, capsys, target: str, content: str | None,
                                                  message: str) -> None:
    """Issue 23: the importers' JSON goes through common.json_limits as every other reader's does (before,
    a deep file was a RecursionError traceback and a huge one was read whole into memory)."""
    frames = tmp_path / "json"
    _frame(frames, "a.json", [{"hand_right_keypoints_2d": _hand(5)}])
    bad = frames / "b.json" if target == "frame" else tmp_path / "cam.json"
    if content is None:
        with open(bad, "wb") as f:
            f.truncate((64 << 20) + 1)
    else:
        bad.write_text(content)
    out = tmp_path / "x.mcap"
    argv = ["import", "openpose", frames, "--out", out] + (["--calibration", bad] if target == "calibration" else [])
    assert _run(*argv) == 2
    err = one_line_error(capsys)
    assert str(bad) in err and message in err, err
    assert not out.exists()
