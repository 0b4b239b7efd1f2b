"""``replay recover``: salvage of truncated, corrupt and killed-mid-write MCAP files; exit 0 / 3 / 1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer
from support import make_recording, one_line_error

from handreplay.formats.recording_io import read_recording, recording_equal, write_recording
from handreplay.replay.cli import main

ROOT = Path(__file__).resolve().parents[1]
CHUNK = 4096

# A writer that a test can kill mid-file: our own write_recording (temporary file, then rename),
# with its output stream slowed down and flushed after every write so the bytes reach the disk.
_SLOW_WRITER = """
import builtins, sys, time
from handreplay.formats import recording_writer as mcap_writer
from handreplay.formats.recording_io import write_recording
from support import make_recording

class Slow:
    def __init__(self, f):
        self.f = f
        self.written = 0
    def __enter__(self):
        return self
    def __exit__(self, *exc):
        self.f.close()
    def write(self, data):
        n = self.f.write(data)
        self.f.flush()
        self.written += n
        if self.written > int(sys.argv[4]):
            time.sleep(600)  # stop mid-file until the test kills us: no race with a fast or slow machine
        return n
    def tell(self):
        return self.f.tell()
    def flush(self):
        self.f.flush()

mcap_writer.open = lambda path, mode: Slow(builtins.open(path, mode))
write_recording(sys.argv[1], make_recording(int(sys.argv[2])), chunk_size=int(sys.argv[3]))
"""


def _messages(path: Path) -> Counter[str]:
    with open(path, "rb") as f:
        return Counter(channel.topic for _s, channel, _m in make_reader(f, validate_crcs=True).iter_messages())


def _complete_chunks(reference: Path, size: int, skip: int | None = None) -> tuple[Counter[str], set[tuple[str, int]]]:
    """Per-topic counts and (topic, log time) of the messages in the chunks that lie wholly in the
    first ``size`` bytes of ``reference`` (leaving out the chunk that starts at ``skip``)."""
    with open(reference, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        counts: Counter[str] = Counter()
        seen: set[tuple[str, int]] = set()
        for index in summary.chunk_indexes:
            if index.chunk_start_offset + index.chunk_length > size or index.chunk_start_offset == skip:
                continue
            f.seek(index.chunk_start_offset + 9)
            from mcap.data_stream import ReadDataStream
            from mcap.records import Chunk

            for record in breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True):
                if hasattr(record, "log_time"):
                    topic = summary.channels[record.channel_id].topic
                    counts[topic] += 1
                    seen.add((topic, record.log_time))
    return counts, seen


def _complete_frames(reference: Path, seen: set[tuple[str, int]]) -> int:
    """Frames, from the first, whose every per-frame message is among ``seen``."""
    rec = read_recording(reference)
    topics = ("/hand/keypoints", "/camera/image", "/gt/pose", "/gt/joints", "/gt/label")
    count = 0
    for ts in rec.timestamps_ns:
        if not all((t, int(ts)) in seen for t in topics):
            break
        count += 1
    return count


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("recover") / "full.mcap"
    write_recording(path, make_recording(120), chunk_size=CHUNK)
    return path


def _recover(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    rc = main(["recover", *[str(a) for a in argv]])
    out, err = capsys.readouterr()
    return rc, out, err


def test_an_intact_file_comes_out_byte_for_byte(reference: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out.mcap"
    rc, text, _ = _recover(capsys, reference, out)
    assert rc == 0 and "complete (exit 0)" in text
    assert out.read_bytes() == reference.read_bytes()
    demo = ROOT / "recordings" / "demo.mcap"
    rc, _, _ = _recover(capsys, demo, tmp_path / "demo.mcap")
    assert rc == 0 and (tmp_path / "demo.mcap").read_bytes() == demo.read_bytes()


def test_any_mcap_file_not_only_recordings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=512, enable_data_crcs=True)
        writer.start(profile="x", library="someone else")
        writer.add_metadata("handreplay.run", {"lineage": "{}"})
        schema = writer.register_schema("raw", "", b"")
        channel = writer.register_channel("/tracker/state", "json", schema)
        for i in range(200):
            writer.add_message(channel, log_time=i, publish_time=i, data=json.dumps({"i": i}).encode(), sequence=i)
        writer.add_attachment(create_time=1, log_time=2, name="notes.txt", media_type="text/plain", data=b"hello")
        writer.finish()
    rc, _, _ = _recover(capsys, path, tmp_path / "copy.mcap")
    assert rc == 0 and (tmp_path / "copy.mcap").read_bytes() == path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    rc, text, _ = _recover(capsys, cut, tmp_path / "half.mcap", "--json")
    report = json.loads(text)
    assert rc == 3 and report["exit"] == 3 and not report["complete"]
    expected, _ = _complete_chunks(path, cut.stat().st_size)
    assert _messages(tmp_path / "half.mcap") == expected and 0 < expected["/tracker/state"] < 200
    assert report["messages"]["/tracker/state"]["recovered"] == expected["/tracker/state"]
    assert report["bytes_after_damage"] > 0 and report["metadata_records"] == 1


def test_a_cut_summary_loses_nothing(reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = reference.read_bytes()
    summary_start = int.from_bytes(data[-8 - 20 : -8 - 12], "little")  # footer: summary_start, offset, crc
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: summary_start + 30])
    rc, text, _ = _recover(capsys, cut, tmp_path / "out.mcap")
    assert rc == 0 and "complete" in text and (tmp_path / "out.mcap").read_bytes() == data


@pytest.mark.parametrize("fraction", [0.3, 0.61, 0.85])
def test_truncated_recording(reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                             fraction: float) -> None:
    data = reference.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    expected, seen = _complete_chunks(reference, cut.stat().st_size)
    rc, text, _ = _recover(capsys, cut, tmp_path / "raw.mcap", "--raw")
    assert rc == 3 and "LOSSY (exit 3)" in text
    assert _messages(tmp_path / "raw.mcap") == expected
    rc, text, _ = _recover(capsys, cut, tmp_path / "rec.mcap")
    assert rc == 3
    frames = _complete_frames(reference, seen)
    rec = read_recording(tmp_path / "rec.mcap")  # a valid recording of the complete frames
    assert rec.n_frames == frames and f"recording: {frames} of 120 frames kept" in text
    full = read_recording(reference)
    assert np.array_equal(rec.keypoints, full.keypoints[:frames], equal_nan=True) and rec.labels == full.labels[:frames]


def test_a_corrupt_chunk_is_skipped_and_the_rest_salvaged(reference: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    with open(reference, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = chunks[len(chunks) // 2]
    data = bytearray(reference.read_bytes())
    data[victim.chunk_start_offset + victim.chunk_length - 20] ^= 0x01
    broken = tmp_path / "flipped.mcap"
    broken.write_bytes(bytes(data))
    rc, text, _ = _recover(capsys, broken, tmp_path / "raw.mcap", "--raw", "--json")
    report = json.loads(text)
    assert rc == 3 and report["chunks"] == {"recovered": len(chunks) - 1, "corrupt": 1}
    assert report["first_damage"] == victim.chunk_start_offset
    expected, _ = _complete_chunks(reference, len(data), skip=victim.chunk_start_offset)
    assert _messages(tmp_path / "raw.mcap") == expected
    # a damaged length field breaks the framing: reading resumes at the next intact chunk
    data = bytearray(reference.read_bytes())
    data[victim.chunk_start_offset + 3] ^= 0x40
    broken.write_bytes(bytes(data))
    rc, text, _ = _recover(capsys, broken, tmp_path / "raw2.mcap", "--raw", "--json")
    assert rc == 3 and _messages(tmp_path / "raw2.mcap") == expected
    assert json.loads(text)["skipped_bytes"] > 0


def test_exit_1_when_nothing_is_salvageable_and_2_for_user_errors(reference: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    for name, data in (("empty.mcap", b""), ("junk.mcap", b"not an mcap file at all" * 10),
                       ("header.mcap", reference.read_bytes()[:60])):
        (tmp_path / name).write_bytes(data)
        rc = main(["recover", str(tmp_path / name), str(tmp_path / "out.mcap")])
        assert rc == 1 and "nothing salvageable" in one_line_error(capsys), name
        assert not (tmp_path / "out.mcap").exists()
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"keep me")
    for argv in ([tmp_path / "missing.mcap", tmp_path / "o.mcap"], [reference, existing], [reference, reference],
                 [reference, reference, "--force"], [reference, tmp_path / "no" / "dir.mcap"]):
        assert main(["recover", *map(str, argv)]) == 2, argv
        one_line_error(capsys)
    assert existing.read_bytes() == b"keep me" and reference.stat().st_size > 0
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_a_killed_writer_leaves_a_file_that_recover_salvages(reference: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    frames = 400
    full = tmp_path / "expected.mcap"
    write_recording(full, make_recording(frames), chunk_size=CHUNK)
    out = tmp_path / "killed" / "rec.mcap"
    out.parent.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    threshold = full.stat().st_size // 3
    child = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(out), str(frames), str(CHUNK), str(threshold)],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        partial: Path | None = None
        while time.monotonic() < deadline and child.poll() is None:
            temps = list(out.parent.glob(".rec.mcap.*.tmp"))
            if temps and temps[0].stat().st_size > threshold:  # the writer now waits there to be killed
                partial = temps[0]
                break
            time.sleep(0.01)
        assert partial is not None, child.stderr.read().decode() if child.stderr else "writer ended early"
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait(timeout=30)
    assert not out.exists()  # the writer died before its rename: the output was never half-written
    data = partial.read_bytes()
    assert 0 < len(data) < full.stat().st_size and full.read_bytes().startswith(data)
    expected, seen = _complete_chunks(full, len(data))
    assert sum(expected.values()) > 0
    rc, _, _ = _recover(capsys, partial, tmp_path / "raw.mcap", "--raw")
    assert rc == 3 and _messages(tmp_path / "raw.mcap") == expected  # every message of every complete chunk
    rc, _, _ = _recover(capsys, partial, tmp_path / "salvaged.mcap")
    assert rc == 3
    rec = read_recording(tmp_path / "salvaged.mcap")
    assert rec.n_frames == _complete_frames(full, seen) > 0
    whole = read_recording(full)
    assert recording_equal(rec, read_recording(tmp_path / "salvaged.mcap"))
    assert np.array_equal(rec.poses, whole.poses[: rec.n_frames])
