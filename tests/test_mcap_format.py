"""The MCAP layer (``common/mcap_file.py``): one pass that checks and hashes, typed damage errors,
bounded parsing, and the strict and salvaging metadata reader."""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path
from typing import Any

import pytest
from support import make_recording

import handreplay.schemas as S
from handreplay.common import hashing
from handreplay.common import mcap_file as mcap_format
from handreplay.common.errors import (
    ChecksumError,
    CorruptRecordError,
    DamagedFileError,
    DeclaredSizeError,
    InputError,
    NotMcapError,
    TruncatedError,
)
from handreplay.common.mcap_file import McapFile, read_metadata
from handreplay.formats.recording_io import RecordingReader, read_recording, write_recording
from handreplay.replay.cli import main as replay_main


@pytest.fixture(scope="module")
def recording_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fmt") / "rec.mcap"
    write_recording(path, make_recording(40), chunk_size=4096)
    return path


class _Counting:
    """A file object that counts the bytes read through it."""

    def __init__(self, f: Any, counts: dict[str, int], key: str) -> None:
        self._f, self._counts, self._key = f, counts, key

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self._counts[self._key] += len(data)
        return data

    def readinto(self, buffer: Any) -> int:
        n = self._f.readinto(buffer)
        self._counts[self._key] += n or 0
        return n

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)

    def __enter__(self) -> _Counting:
        return self

    def __exit__(self, *exc: object) -> None:
        self._f.close()


def test_replay_run_reads_the_recording_at_most_twice(tmp_path: Path, recording_file: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    # Every reader of a recording opens it through open_input: count the bytes read through it.
    counts: dict[str, int] = {}
    real = mcap_format.open_input

    def counting_open(path: Any, what: str = "file") -> Any:
        key = str(Path(path).resolve())
        counts.setdefault(key, 0)
        return _Counting(real(path, what), counts, key)

    for module in (mcap_format, hashing):
        monkeypatch.setattr(module, "open_input", counting_open)
    out = tmp_path / "run.mcap"
    assert replay_main(["run", str(recording_file), "--tracker", "lm-free", "--out", str(out), "--no-rrd",
                        "--no-timings"]) == 0
    size = recording_file.stat().st_size
    read = counts[str(recording_file.resolve())]
    assert size < read <= 2 * size  # the checking pass (CRCs and sha256), then the frames
    # and the hash it recorded is the file's
    from handreplay.formats.run_file import read_lineage

    assert read_lineage(out)["input"]["sha256"] == hashlib.sha256(recording_file.read_bytes()).hexdigest()


def test_one_pass_hash_equals_sha256_and_follows_progress(recording_file: Path) -> None:
    seen: list[int] = []
    with RecordingReader(recording_file, sha256=True, progress=seen.append) as reader:
        assert reader.sha256 == hashlib.sha256(recording_file.read_bytes()).hexdigest()
        assert sum(seen) == reader.size == recording_file.stat().st_size
    with RecordingReader(recording_file) as reader:
        assert reader.sha256 is None


def _damaged(tmp_path: Path, data: bytes, name: str = "bad.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_each_kind_of_damage_has_its_type(tmp_path: Path, recording_file: Path) -> None:
    data = recording_file.read_bytes()
    with McapFile(recording_file) as mcap:
        first = min(mcap.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        summary_start = mcap.footer.summary_start
    flipped = bytearray(data)
    flipped[first.chunk_start_offset + first.chunk_length - 10] ^= 0xFF  # inside the first chunk's data
    summary_flip = bytearray(data)
    summary_flip[summary_start + 20] ^= 0x01
    cases = [
        (b"PK\x03\x04 not mcap", NotMcapError, "not an MCAP file"),
        (data[: len(data) // 2], TruncatedError, "truncated"),
        (bytes(flipped), ChecksumError, "data section CRC"),
        (bytes(summary_flip), ChecksumError, "summary CRC"),
    ]
    for content, kind, message in cases:
        path = _damaged(tmp_path, content)
        with pytest.raises(kind, match=message) as info:
            read_recording(path)
        assert isinstance(info.value, DamagedFileError) and isinstance(info.value, InputError)
        assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


def test_a_bug_of_ours_is_not_reported_as_a_corrupt_file(recording_file: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The layer catches only the parse errors of bounded records: a KeyError, IndexError or
    # MemoryError raised by our own code keeps its type (and its traceback).
    for error in (KeyError("bug"), IndexError("bug"), MemoryError()):
        def broken(*args: object, **kwargs: object) -> None:
            raise error

        with monkeypatch.context() as m:
            m.setattr(mcap_format, "parse_summary", broken)
            with pytest.raises(type(error)):
                read_recording(recording_file)


def _record(opcode: int, body: bytes) -> bytes:
    return bytes([opcode]) + struct.pack("<Q", len(body)) + body


def test_forged_lengths_never_allocate() -> None:
    # A message record declaring 2**60 bytes of data, a string declaring 4 GiB: short, typed errors.
    with pytest.raises(CorruptRecordError, match=f"message declares {2**60} bytes, 3 remain"):
        list(mcap_format.iter_framed(bytes([0x05]) + struct.pack("<Q", 2**60) + b"abc", "x"))
    header = struct.pack("<I", 0xFFFFFFFF) + b"abc"
    with pytest.raises(CorruptRecordError, match="runs past the record"):
        mcap_format.parse_record(0x01, header, "x")
    with pytest.raises(CorruptRecordError, match="fewer than its 22"):
        mcap_format.parse_record(0x05, b"\x00" * 10, "x")  # BytesIO would read(-12) as "everything"
    with pytest.raises(CorruptRecordError, match="not UTF-8"):
        mcap_format.parse_record(0x01, struct.pack("<I", 2) + b"\xff\xfe" + struct.pack("<I", 0), "x")


def _unknown_topic_bomb(path: Path, *, declared: int, content_size: bool) -> None:
    """A valid recording plus a chunk on a topic we do not read whose zstd data expands to 300 MB."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("handreplay_fuzz", Path(__file__).resolve().parents[1] /
                                                  "benchmarks" / "fuzz.py")
    assert spec is not None and spec.loader is not None
    fuzz = sys.modules.get("handreplay_fuzz") or importlib.util.module_from_spec(spec)
    if "handreplay_fuzz" not in sys.modules:
        sys.modules["handreplay_fuzz"] = fuzz
        spec.loader.exec_module(fuzz)
    fuzz.bomb_recording(path, make_recording(20), expands_to=300 << 20, declared=declared, content_size=content_size)


@pytest.mark.parametrize("content_size", [True, False])
def test_chunks_of_topics_we_do_not_read_are_never_decompressed(tmp_path: Path, content_size: bool) -> None:
    path = tmp_path / "bomb.mcap"
    _unknown_topic_bomb(path, declared=(300 << 20) + 31, content_size=content_size)
    assert path.stat().st_size < 1 << 20
    rec = read_recording(path)  # the foreign chunk (300 MB declared, above the cap) is skipped
    assert rec.n_frames == 20
    with McapFile(path) as mcap:
        foreign = next(c for c in mcap.summary.channels.values() if c.topic == "/foreign/blob")
        with pytest.raises(DeclaredSizeError, match="above the cap"):
            list(mcap.messages([foreign.id]))


def test_a_bomb_that_declares_a_small_size_stops_at_it(tmp_path: Path) -> None:
    path = tmp_path / "bomb.mcap"
    _unknown_topic_bomb(path, declared=1000, content_size=False)
    with McapFile(path) as mcap:
        foreign = next(c for c in mcap.summary.channels.values() if c.topic == "/foreign/blob")
        with pytest.raises(CorruptRecordError, match="decompresses to more than 1000 bytes"):
            list(mcap.messages([foreign.id]))


def test_metadata_strict_and_salvaging(tmp_path: Path, recording_file: Path) -> None:
    data = recording_file.read_bytes()
    whole = read_metadata(recording_file)
    assert S.METADATA_RECORDING in whole and whole[S.METADATA_RECORDING]["n_frames"] == "40"
    cut = _damaged(tmp_path, data[: len(data) * 2 // 3])
    with pytest.raises(TruncatedError):
        read_metadata(cut)
    assert read_metadata(cut, salvage=True) == whole
    with pytest.raises(NotMcapError):
        read_metadata(_damaged(tmp_path, b"nope" * 10, "x.mcap"), salvage=True)


def test_schema_content_check_accepts_evolution_and_refuses_renumbering() -> None:
    from google.protobuf.descriptor_pb2 import FieldDescriptorProto, FileDescriptorSet
    from mcap_protobuf.schema import build_file_descriptor_set

    from handreplay.formats.schema_check import schema_mismatch
    from handreplay.schemas.messages import MESSAGE_TYPES

    name = S.SCHEMA_CAMERA_CALIBRATION
    ours = build_file_descriptor_set(MESSAGE_TYPES[name])
    assert schema_mismatch(name, ours.SerializeToString()) is None

    def edited(edit: object) -> bytes:
        fds = FileDescriptorSet.FromString(ours.SerializeToString())
        message = next(m for f in fds.file for m in f.message_type if m.name == "CameraCalibration")
        edit(message)  # type: ignore[operator]
        return fds.SerializeToString()

    def add(m: object) -> None:  # a field we do not know: a newer producer
        m.field.add(name="exposure", number=99, type=FieldDescriptorProto.TYPE_DOUBLE,  # type: ignore[attr-defined]
                    label=FieldDescriptorProto.LABEL_OPTIONAL)

    def drop(m: object) -> None:  # a field it lacks: decoded as unset, which the readers check
        del m.field[-1]  # type: ignore[attr-defined]

    def retype(m: object) -> None:
        next(f for f in m.field if f.name == "width").type = FieldDescriptorProto.TYPE_DOUBLE  # type: ignore[attr-defined]

    def renumber(m: object) -> None:
        next(f for f in m.field if f.name == "frame_id").number = 77  # type: ignore[attr-defined]

    assert schema_mismatch(name, edited(add)) is None
    assert schema_mismatch(name, edited(drop)) is None
    assert "width as field" in str(schema_mismatch(name, edited(retype)))
    assert "frame_id as field 77" in str(schema_mismatch(name, edited(renumber)))
    fds = FileDescriptorSet.FromString(ours.SerializeToString())
    stamp = next(m for f in fds.file for m in f.message_type if m.name == "Timestamp")
    stamp.field[0].number, stamp.field[1].number = stamp.field[1].number, stamp.field[0].number
    assert "google.protobuf.Timestamp" in str(schema_mismatch(name, fds.SerializeToString()))
    assert "not a protobuf FileDescriptorSet" in str(schema_mismatch(name, b"\xff\xff\xff"))
