"""Byte-level salvage of a damaged MCAP file (``replay recover``): copy what is intact into a new file.

Works on any MCAP file (recordings, runs, foreign files). The file is walked record by record
from the start (``common.mcap_file.walk``): every chunk whose CRC checks out is copied (its
schemas, channels and messages, in order, with their times and sequence numbers), and so are
the metadata records and the attachments whose CRC checks out. A corrupt chunk is skipped and
reading goes on after it; where the record framing itself is broken (a damaged length, a cut
file), reading resumes at the next intact chunk, if any. Channel definitions lost with a
corrupt chunk come from the file's summary when that survived (its CRC checked).

The output is a fresh, complete MCAP file with the input's header, compression and chunk
boundaries, so an undamaged input comes out byte for byte as it went in (when it was written
by the mcap library with data CRCs, as handreplay writes).

``recover_file`` is what ``replay recover`` does: the salvage, written atomically, then for a
handreplay *recording* a check that its frames decode and, when they do not all, a rebuild as
a valid recording of its complete frames before the damage (``recover_recording``). Exit codes
as ``mcap recover``: ``EXIT_COMPLETE`` nothing was lost, ``EXIT_LOSSY`` something was damaged
or cut off, ``EXIT_FAILED`` nothing could be salvaged (no output is written).
"""

from __future__ import annotations

import mmap
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, McapRecord, Message, Metadata, Schema
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

from handreplay.common.atomic import atomic_path, write_errors
from handreplay.common.errors import DamagedFileError, InputError
from handreplay.common.mcap_file import (
    DATA_END_BYTES,
    FOOTER_BYTES,
    MAGIC,
    Damage,
    attachment_crc_ok,
    chunk_records,
    data_crc,
    mapped,
    opcode_name,
    parse_footer,
    parse_record,
    parse_summary,
    read_chunk_record,
    summary_crc,
    walk,
)

EXIT_COMPLETE = 0
EXIT_FAILED = 1
EXIT_LOSSY = 3
_RECORDING_METADATA = "handreplay.recording"
_ANNOTATIONS = "/hand/keypoints/annotations"
_COPIED = frozenset({Opcode.HEADER, Opcode.METADATA, Opcode.ATTACHMENT, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE})
"""Top-level records that the salvage copies (indexes are rebuilt by the writer)."""
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}


class NothingSalvagedError(DamagedFileError):
    """Not one intact record after the header: there is nothing to write (``replay recover`` exits 1)."""


@dataclass
class Salvage:
    """What was read out of a damaged file."""

    size: int
    recovered: Counter[str] = field(default_factory=Counter)
    """Messages copied, per topic."""
    expected: dict[str, int] | None = None
    """Messages per topic that the file's summary announces (None without a readable summary)."""
    chunks_ok: int = 0
    chunks_corrupt: int = 0
    metadata: int = 0
    attachments: int = 0
    orphans: int = 0
    """Messages of intact chunks whose channel definition was lost."""
    damage: list[str] = field(default_factory=list)
    """What was wrong, in file order, each with its byte offset."""
    first_damage: int | None = None
    skipped_bytes: int = 0
    data_end: bool = False
    """Whether reading reached the end of the data section."""
    metadata_records: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        lost = self.expected is not None and any(self.recovered[t] < n for t, n in self.expected.items())
        return self.data_end and not self.damage and not lost and not self.orphans

    def note(self, offset: int, what: str) -> None:
        self.damage.append(f"byte {offset}: {what}")
        if self.first_damage is None:
            self.first_damage = offset


class _Copier:
    """Copies intact records into a fresh MCAP writer, mapping schema and channel ids."""

    def __init__(self, output: IO[bytes], salvage: Salvage, fallback: dict[int, tuple[Channel, Schema | None]]) -> None:
        self._output = output
        self._salvage = salvage
        self._fallback = fallback
        self._writer: Writer | None = None
        self._header = Header(profile="", library="")
        self._schema_ids: dict[int, int] = {}
        self._channels: dict[int, Channel] = {}
        self._channel_ids: dict[int, int] = {}

    def header(self, header: Header) -> None:
        self._header = header

    def _out(self, compression: str = "zstd") -> Writer:
        if self._writer is None:
            # Chunks are cut where the input's were (flush after each), never by size.
            self._writer = Writer(self._output, chunk_size=1 << 62,
                                  compression=_COMPRESSION.get(compression, CompressionType.ZSTD),
                                  enable_crcs=True, enable_data_crcs=True)
            self._writer.start(profile=self._header.profile, library=self._header.library)
        return self._writer

    def metadata(self, record: Metadata) -> None:
        self._out().add_metadata(record.name, dict(record.metadata))
        self._salvage.metadata += 1

    def attachment(self, record: Attachment) -> None:
        self._out().add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        self._salvage.attachments += 1

    def chunk(self, records: list[McapRecord]) -> None:
        """The records of one intact chunk, as one chunk of the output."""
        writer = self._out()
        self.records(records)
        writer.flush()
        self._salvage.chunks_ok += 1

    def records(self, records: list[McapRecord]) -> None:
        """Schemas, channels and messages, into the output's current chunk."""
        writer = self._out()
        for record in records:
            if isinstance(record, Schema):
                self._schema(record)
            elif isinstance(record, Channel):
                self._channel(record)
            elif isinstance(record, Message):
                channel_id = self._channel_id(record.channel_id)
                if channel_id is None:
                    self._salvage.orphans += 1
                    continue
                writer.add_message(channel_id=channel_id, log_time=record.log_time, data=record.data,
                                   publish_time=record.publish_time, sequence=record.sequence)
                self._salvage.recovered[self._channels[record.channel_id].topic] += 1

    def _schema(self, schema: Schema) -> None:
        if schema.id not in self._schema_ids:
            self._schema_ids[schema.id] = self._out().register_schema(schema.name, schema.encoding, schema.data)

    def _channel(self, channel: Channel) -> None:
        if channel.id in self._channel_ids:
            return
        schema_id = 0
        if channel.schema_id:
            if channel.schema_id not in self._schema_ids:
                return  # its schema went with a lost chunk: the summary may still hold both
            schema_id = self._schema_ids[channel.schema_id]
        self._channels[channel.id] = channel
        self._channel_ids[channel.id] = self._out().register_channel(
            channel.topic, channel.message_encoding, schema_id, dict(channel.metadata))

    def _channel_id(self, input_id: int) -> int | None:
        if input_id not in self._channel_ids and input_id in self._fallback:
            channel, schema = self._fallback[input_id]
            if schema is not None:
                self._schema(schema)
            self._channel(channel)
        return self._channel_ids.get(input_id)

    def finish(self) -> bool:
        """Write the summary; False when nothing at all was copied."""
        if self._writer is None:
            return False
        self._writer.finish()
        return True


def salvage(path: str | Path, output: IO[bytes]) -> Salvage:
    """Copy what is intact in ``path`` to ``output`` as a new MCAP file.

    ``NothingSalvagedError`` when not one record after the header is intact (or the file is not
    MCAP); the input's own errors (missing, not a regular file) are ``InputError``s.
    """
    path = Path(path)
    with mapped(path) as buf:
        size = len(buf)
        if size < len(MAGIC):
            raise NothingSalvagedError(f"nothing salvageable: {size} bytes, not even an MCAP header", path)
        if buf[: len(MAGIC)] != MAGIC:
            raise NothingSalvagedError("nothing salvageable: not an MCAP file (bad magic bytes)", path)
        result = Salvage(size=size)
        fallback = _summary_channels(buf, path, result)
        copier = _Copier(output, result, fallback)
        for item in walk(buf, path, resync=True):
            if isinstance(item, Damage):
                result.note(item.offset, item.what)
                result.skipped_bytes += (size if item.resume is None else item.resume) - item.offset
                continue
            offset, opcode, body = item
            if opcode == Opcode.DATA_END:
                _check_data_crc(buf, body, offset, result)
                result.data_end = True
                break
            _record(opcode, body, offset, path, result, copier)
        if not copier.finish() or not (sum(result.recovered.values()) or result.metadata or result.attachments):
            first = f" ({result.damage[0]})" if result.damage else ""
            raise NothingSalvagedError(f"nothing salvageable: no intact record after the header{first}", path)
    return result


def _summary_channels(buf: bytes | mmap.mmap, path: Path, result: Salvage) -> dict[int, tuple[Channel, Schema | None]]:
    """Channels (with schemas) and message counts of the summary, when it survived intact (its CRC checked)."""
    size = len(buf)
    try:
        foot = parse_footer(bytes(buf[: len(MAGIC)]), bytes(buf[size - len(MAGIC) - FOOTER_BYTES :]), size, path)
        if foot.summary_crc and summary_crc(buf, foot) != foot.summary_crc:
            return {}
        summary: Summary = parse_summary(buf[foot.summary_start : foot.footer_start], foot, path)
    except DamagedFileError:
        return {}
    channels = {cid: (c, summary.schemas.get(c.schema_id)) for cid, c in summary.channels.items()}
    if summary.statistics is not None:
        expected: Counter[str] = Counter()
        for cid, count in summary.statistics.channel_message_counts.items():
            expected[summary.channels[cid].topic] += count
        result.expected = dict(expected)
    return channels


def _record(opcode: int, body: memoryview, pos: int, path: Path, result: Salvage, copier: _Copier) -> None:
    """Copy one top-level record, or note why it is damaged."""
    try:
        if opcode == Opcode.FOOTER:
            raise DamagedFileError("a footer inside the data section")
        if opcode == Opcode.CHUNK:
            try:  # offsets left out of the errors: the note names the chunk's
                chunk: Chunk = read_chunk_record(body, path, None)
                records = chunk_records(chunk, path, None, validate_crc=True)
            except DamagedFileError:
                result.chunks_corrupt += 1
                raise
            copier.chunk(records)
            return
        if opcode == Opcode.ATTACHMENT and not attachment_crc_ok(body):
            raise DamagedFileError("attachment CRC mismatch")
        if opcode not in _COPIED:
            return
        record = parse_record(opcode, body, path, None)
        if isinstance(record, Metadata):
            result.metadata_records.setdefault(record.name, dict(record.metadata))
            copier.metadata(record)
        elif isinstance(record, Header):
            copier.header(record)
        elif isinstance(record, Attachment):
            copier.attachment(record)
        elif isinstance(record, (Schema, Channel, Message)):
            # Unchunked files hold these at the top level; copy them as a one-record chunk.
            copier.records([record])
    except DamagedFileError as error:
        result.note(pos, f"corrupt {opcode_name(opcode)} ({type(error).__name__}: {error.message})")


def _check_data_crc(buf: bytes | mmap.mmap, body: memoryview, data_end: int, result: Salvage) -> None:
    """Records outside chunks (metadata, indexes) have no CRC of their own: the data-section one covers them."""
    if len(body) < DATA_END_BYTES - 9:
        result.note(data_end, "corrupt data end record")
        return
    expected = int.from_bytes(body[:4], "little")
    if expected == 0 or result.damage:
        return
    if data_crc(buf, data_end) != expected:
        result.note(data_end, "data-section CRC mismatch: a record without its own CRC (metadata, index) is altered")


@dataclass(frozen=True)
class RecoverReport:
    """What ``recover_file`` did: the salvage, and for a recording, the rebuilt frames."""

    broken: Path
    out: Path
    salvage: Salvage
    recording: dict[str, Any] | None
    """For a handreplay recording: frames kept, frames expected, executions dropped, or the error."""
    complete: bool
    """Nothing was lost: every record intact and, for a recording, every frame decodes."""

    @property
    def exit_code(self) -> int:
        return EXIT_COMPLETE if self.complete else EXIT_LOSSY

    def to_dict(self) -> dict[str, Any]:
        result = self.salvage
        topics = sorted(set(result.recovered) | set(result.expected or {}))
        return {
            "input": str(self.broken),
            "output": str(self.out),
            "exit": self.exit_code,
            "complete": self.complete,
            "size_bytes": result.size,
            "first_damage": result.first_damage,
            "bytes_after_damage": None if result.first_damage is None else result.size - result.first_damage,
            "skipped_bytes": result.skipped_bytes,
            "damage": result.damage,
            "chunks": {"recovered": result.chunks_ok, "corrupt": result.chunks_corrupt},
            "metadata_records": result.metadata,
            "attachments": result.attachments,
            "orphan_messages": result.orphans,
            "messages": {t: {"recovered": result.recovered[t],
                             "expected": None if result.expected is None else result.expected.get(t)} for t in topics},
            "recording": self.recording,
        }


def recover_file(broken: str | Path, out: str | Path, *, raw: bool = False, overwrite: bool = False) -> RecoverReport:
    """Salvage ``broken`` into ``out`` (atomically; never over ``broken``); see the module docstring.

    ``NothingSalvagedError`` (and no output) when nothing can be salvaged: no intact record, no
    message of a damaged file, or for a recording not one complete frame. ``raw`` keeps the
    byte-level salvage of a recording instead of rebuilding it.
    """
    broken, out = Path(broken), Path(out)
    with atomic_path(out, overwrite=overwrite, what=".mcap file", inputs=[broken]) as tmp:
        with write_errors(out), open(tmp, "xb") as output:
            result = salvage(broken, output)
        if not result.complete and not sum(result.recovered.values()):
            first = f" ({result.damage[0]})" if result.damage else ""
            raise NothingSalvagedError(f"nothing salvageable: not one message is intact{first}", broken)
        rebuilt = None
        complete = result.complete
        if _RECORDING_METADATA in result.metadata_records and not raw:
            rebuilt, complete = _check_recording(tmp, broken, result)
    return RecoverReport(broken, out, result, rebuilt, complete)


def _check_recording(tmp: Path, broken: Path, result: Salvage) -> tuple[dict[str, Any], bool]:
    """For a recording: whether the salvage reads as one (every frame decodes), else its rebuild as a
    valid recording of its complete frames before the damage. (rebuilt facts, complete). Errors about
    what was salvaged name ``broken``, the input (the output is not written)."""
    from handreplay.formats.recording_reader import read_recording, recover_recording
    from handreplay.formats.recording_writer import write_recording

    problem = None
    if result.complete:
        try:
            recording = read_recording(tmp)
            return {"frames": recording.n_frames, "expected_frames": recording.n_frames, "dropped_executions": 0,
                    "error": None}, True
        except InputError as error:
            problem = error.message  # complete as MCAP, yet its frames do not all decode
    try:
        recovered = recover_recording(tmp)
    except InputError as error:
        raise NothingSalvagedError(f"nothing salvageable: no complete frame of the recording ({error.message})",
                                   broken) from None
    try:
        write_recording(tmp, recovered.recording, overwrite=True, annotations=_ANNOTATIONS in result.recovered)
    except InputError as error:
        if not error.message.startswith("invalid recording"):
            raise  # the output's disk, not the recording
        return {"frames": None, "error": error.message}, False
    if problem is not None:
        result.note(result.size, f"the frames do not all decode: {problem}")
    return {"frames": recovered.recording.n_frames, "expected_frames": recovered.expected_frames,
            "dropped_executions": recovered.dropped_executions, "error": None}, False
