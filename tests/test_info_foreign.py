"""``recorder info`` on an MCAP file that is not ours: its topics, schemas, counts and time range, exit 0."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.writer import Writer
from support import make_recording, one_line_error, rewrite_mcap

import handreplay.schemas as S
from handreplay.formats.recording_io import write_recording
from handreplay.recorder.cli import main


def _foreign(path: Path) -> Path:
    """A ROS-style MCAP: 10 JSON IMU messages at 100 Hz from t = 1 s, one schemaless log line, a metadata record."""
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="someone else")
        schema = writer.register_schema(name="sensor_msgs/Imu", encoding="jsonschema", data=b"{}")
        imu = writer.register_channel(topic="/imu", message_encoding="json", schema_id=schema)
        log = writer.register_channel(topic="/log", message_encoding="json", schema_id=0)
        for i in range(10):
            writer.add_message(imu, log_time=1_000_000_000 + 10_000_000 * i, data=b'{"i": %d}' % i, publish_time=0)
        writer.add_message(log, log_time=1_050_000_000, data=b'{"m": "x"}', publish_time=0)
        writer.add_metadata("robot", {"name": "r1"})
        writer.finish()
    return path


def test_a_foreign_mcap_is_listed_with_a_note(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _foreign(tmp_path / "ros.mcap")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "not a handreplay recording or run" in out.splitlines()[0]
    assert "profile:      ros2    library: someone else" in out
    assert "messages:     11 over 0.090 s" in out
    lines = [line.split() for line in out.splitlines()]
    assert ["/imu", "sensor_msgs/Imu", "json", "10", "messages"] in lines
    assert ["/log", "(no", "schema)", "json", "1", "messages"] in lines
    assert main(["info", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["handreplay"] is False and summary["metadata"] == ["robot"]
    assert (summary["start_ns"], summary["end_ns"], summary["messages"]) == (1_000_000_000, 1_090_000_000, 11)
    assert [(t["topic"], t["messages"]) for t in summary["topics"]] == [("/imu", 10), ("/log", 1)]


def test_our_recording_missing_a_topic_is_still_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ours = tmp_path / "ours.mcap"
    write_recording(ours, make_recording(40))
    broken = tmp_path / "broken.mcap"
    rewrite_mcap(ours, broken, drop=(S.TOPIC_CALIBRATION,))
    assert main(["info", str(broken)]) == 2
    assert "/camera/calibration" in one_line_error(capsys)
    assert main(["info", str(ours)]) == 0
    assert "handreplay recording, schema version 1" in capsys.readouterr().out


def test_a_damaged_foreign_mcap_is_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = bytearray(_foreign(tmp_path / "ros.mcap").read_bytes())
    data[300] ^= 0xFF  # inside the one chunk's compressed records (bytes 76 to 329): its CRC no longer matches
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    assert main(["info", str(bad)]) == 2
    assert "bad.mcap" in one_line_error(capsys)
