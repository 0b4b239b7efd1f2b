"""``recorder info``: what it prints for a recording, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from support import make_recording, rewrite_mcap, write_unvalidated

import handreplay.schemas as S
from handreplay.formats.recording_io import write_recording
from handreplay.recorder.cli import main

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def recording_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("info") / "demo.mcap"
    write_recording(path, make_recording(40), chunk_size=4096)
    return path


def test_info_prints_topics_frames_labels_and_metadata(recording_file: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["info", str(recording_file)]) == 0
    out = capsys.readouterr().out
    assert "frames:       40 over 1.300 s" in out  # 39 intervals of 33.333333 ms
    assert "fx 600.5, fy 601.25, cx 319.75, cy 241, 640 x 480 px" in out
    assert "ground truth: poses, joints, labels, phase, fit residual" in out
    assert "images:       40 (png)" in out
    for topic, spec in S.RECORDING_TOPICS.items():
        if topic == S.TOPIC_TF:  # rigs of 2 or more cameras only
            continue
        count = 1 if not spec.per_frame else 40
        assert any(
            line.split() == [topic, spec.schema, str(count), "messages"] for line in out.splitlines()
        ), topic
    label_lines = {line.split()[0]: line.split()[1:] for line in out.split("labels:")[1].strip().splitlines()}
    assert label_lines == {"free": ["20", "frames"], "pinch": ["20", "frames,", "1", "execution"]}
    assert "subject: s07" in out and "schema_version: 1" in out


def test_info_json(recording_file: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["info", str(recording_file), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 40
    assert summary["labels"] == {"free": 20, "pinch": 20}
    assert summary["executions"] == {"pinch": 1}
    assert summary["ground_truth"] == dict.fromkeys(("poses", "joints", "labels", "phase", "fit_residual"), True)
    assert summary["metadata"][S.METADATA_SEQUENCE]["subject"] == "s07"


def test_info_without_ground_truth(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "bare.mcap"
    write_recording(path, make_recording(5, full=False), annotations=False)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "ground truth: none" in out and "labels:       none" in out and "images:       none" in out


def _error_line(capsys: pytest.CaptureFixture, argv: list[str]) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and captured.out == ""
    return lines[0]


def test_info_errors_are_one_line(tmp_path: Path, recording_file: Path, capsys: pytest.CaptureFixture) -> None:
    missing = tmp_path / "missing.mcap"
    assert _error_line(capsys, ["info", str(missing)]) == f"recorder: error: {missing}: no such file"
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    assert "not an MCAP file" in _error_line(capsys, ["info", str(text)])
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording_file.read_bytes()[:3000])
    line = _error_line(capsys, ["info", str(cut)])
    assert line.startswith(f"recorder: error: {cut}: truncated") and "replay recover" in line
    flipped = bytearray(recording_file.read_bytes())
    flipped[len(flipped) // 2] ^= 0x10
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(flipped))
    assert "CRC" in _error_line(capsys, ["info", str(bad)])


def test_info_recover_reports_complete_frames(tmp_path: Path, recording_file: Path, capsys: pytest.CaptureFixture) -> None:
    cut = tmp_path / "cut.mcap"
    data = recording_file.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert main(["info", str(cut), "--recover", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    recovered = summary["recovered"]
    assert "truncated" in recovered["error"]
    assert 0 < recovered["frames"] == summary["frames"] < recovered["expected_frames"] == 40
    assert main(["info", str(cut), "--recover"]) == 0
    assert "of 40 frames" in capsys.readouterr().out


def test_cli_subprocess_prints_no_traceback(tmp_path: Path, recording_file: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording_file.read_bytes()[:500])
    result = subprocess.run(
        [sys.executable, "-m", "handreplay.recorder.cli", "info", str(cut)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert result.returncode == 2
    assert result.stderr.strip() == f"recorder: error: {cut}: truncated MCAP file (no footer at the end;" \
        " `replay recover FILE OUT.mcap` salvages the complete chunks)"
    assert "Traceback" not in result.stderr


def test_info_refuses_bad_keypoints(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture) -> None:
    rec = make_recording(12)  # 12: its execution (start 6, middle 11, end 11) lies within the frames
    rec.keypoints[4, 8] = [float("nan"), float("nan"), 1.0]
    path = tmp_path / "nan.mcap"
    write_unvalidated(path, rec, monkeypatch)
    line = _error_line(capsys, ["info", str(path)])
    assert line.startswith(f"recorder: error: {path}: ") and "frame 4: visible keypoint 8" in line
    rec.keypoints[4, 8] = [1.0, 2.0, 1.7]
    path = tmp_path / "conf.mcap"
    write_unvalidated(path, rec, monkeypatch)
    assert "frame 4: keypoint 8 has confidence 1.7" in _error_line(capsys, ["info", str(path)])


def test_info_recover_counts_cut_and_missing_executions(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import dataclasses

    from handreplay.formats.recording import Execution

    rec = make_recording(60)
    executions = [Execution("pinch", s, s + 2, s + 4) for s in range(30, 60, 5)]
    rec = dataclasses.replace(rec, info=dataclasses.replace(rec.info, executions=executions))
    full = tmp_path / "full.mcap"
    write_recording(full, rec, chunk_size=4096)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    assert main(["info", str(cut), "--recover", "--json"]) == 0
    recovered = json.loads(capsys.readouterr().out)["recovered"]
    n = recovered["frames"]
    n_cut = sum(ex.start < n <= ex.end for ex in executions)
    n_missing = sum(ex.start >= n for ex in executions)
    assert n_cut == 1 and n_missing >= 1  # the case the message used to lump together
    assert (recovered["cut_executions"], recovered["missing_executions"]) == (n_cut, n_missing)
    assert main(["info", str(cut), "--recover"]) == 0
    out = capsys.readouterr().out
    assert f"executions left out: 1 cut by the damage, {n_missing} wholly in the lost frames" in out


def test_info_without_summary_section_points_to_recover(tmp_path: Path, recording_file: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    from mcap.writer import IndexType

    path = tmp_path / "nosummary.mcap"
    rewrite_mcap(recording_file, path, use_chunking=False, index_types=IndexType.NONE, repeat_channels=False,
                 repeat_schemas=False, use_statistics=False, use_summary_offsets=False)
    line = _error_line(capsys, ["info", str(path)])
    assert line == f"recorder: error: {path}: no summary section (not written by a complete writer;" \
        " try `replay recover FILE OUT.mcap`)"
    assert main(["info", str(path), "--recover"]) == 0
    assert "recovered: 40 of 40 frames" in capsys.readouterr().out
