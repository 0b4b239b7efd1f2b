"""``replay recover BROKEN.mcap OUT.mcap``: salvage the complete chunks of a damaged MCAP file.

Works on any MCAP file (recordings, runs, foreign files). The file is read record by record
from the start: every chunk whose CRC checks out is copied (its schemas, channels and
messages, in order, with their times and sequence numbers), and so are the metadata
records and the attachments whose CRC checks out. A corrupt chunk is skipped and reading
goes on after it; where the record framing itself is broken (a damaged length, a cut
file), reading resumes at the next intact chunk, if any. Channel definitions lost with a
corrupt chunk come from the file's summary when that survived.

The output is a fresh, complete MCAP file with the input's header, compression and chunk
boundaries, so an undamaged input comes out byte for byte as it went in (when it was
written by the mcap library with data CRCs, as handreplay writes). A damaged handreplay
*recording* is then rewritten as a valid recording of its complete frames before the
damage (``recorder.mcap_io.recover_recording``; ``--raw`` keeps the byte-level salvage).

Exit codes, as ``mcap recover``: 0 nothing was lost, 3 lossy (something was damaged or
cut off), 1 failed (nothing could be salvaged; no output is written); 2 for user errors.
After a crash, the partial output of a handreplay writer is the hidden temporary file
``.NAME.PID.HEX.tmp`` beside the output it was writing: recover that.
"""

from __future__ import annotations

import argparse
import io
import json
import mmap
import os
import struct
import sys
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from handreplay.recorder.atomic import atomic_path
from handreplay.recorder.errors import InputError
from handreplay.recorder.mcap_reader import (
    _open,  # the one place that opens an .mcap input with user errors
)

EXIT_COMPLETE = 0
EXIT_FAILED = 1
EXIT_LOSSY = 3
MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = 1 + 8  # opcode, length
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4  # start, end, uncompressed size, crc, compression length
_MAX_UNCOMPRESSED = 1 << 31
"""A chunk that claims more is corrupt: decompressing it would only exhaust memory."""
_USER_OPCODES = range(0x80, 0x100)
"""Opcodes the MCAP spec leaves to users: skipped. Anything else unknown is damage."""
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}
_RECORDING_METADATA = "handreplay.recording"
_ERRORS: tuple[type[BaseException], ...] = (
    ValueError, KeyError, IndexError, OverflowError, struct.error, EOFError, MemoryError, RuntimeError, zlib.error,
)
try:  # the libraries' own error types, so that garbage never escapes as a traceback
    from mcap.exceptions import McapError
    from zstandard import ZstdError

    _ERRORS += (McapError, ZstdError)
except ImportError:  # pragma: no cover
    pass


class _Failed(Exception):
    """Nothing could be salvaged."""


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
        self._schemas: dict[int, Schema] = {}
        self._schema_ids: dict[int, int] = {}
        self._channels: dict[int, Channel] = {}
        self._channel_ids: dict[int, int] = {}

    def header(self, header: Header) -> None:
        self._header = header

    def _out(self, compression: str = "zstd") -> Writer:
        if self._writer is None:
            # Chunks are cut where the input's were (flush after each), never by size.
            self._writer = Writer(self._output, chunk_size=1 << 62, compression=_COMPRESSION.get(compression,
                                  CompressionType.ZSTD), enable_crcs=True, enable_data_crcs=True)
            self._writer.start(profile=self._header.profile, library=self._header.library)
        return self._writer

    def metadata(self, record: Metadata) -> None:
        self._out().add_metadata(record.name, dict(record.metadata))
        self._salvage.metadata += 1

    def attachment(self, record: Attachment) -> None:
        self._out().add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        self._salvage.attachments += 1

    def chunk(self, chunk: Chunk, records: list[Any]) -> None:
        """The records of one intact chunk, as one chunk of the output."""
        writer = self._out(chunk.compression)
        self.records(records)
        writer.flush()
        self._salvage.chunks_ok += 1

    def records(self, records: list[Any]) -> None:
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
            self._schemas[schema.id] = schema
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


def salvage(path: Path, output: IO[bytes]) -> Salvage:
    """Copy what is intact in ``path`` to ``output`` as a new MCAP file; ``_Failed`` if nothing is."""
    with _open(path) as f:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC):
            raise _Failed(f"{size} bytes: not even an MCAP header")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            if buf[: len(MAGIC)] != MAGIC:
                raise _Failed("not an MCAP file (bad magic bytes)")
            result = Salvage(size=size)
            fallback = _summary_channels(f, result)
            copier = _Copier(output, result, fallback)
            _lex(buf, result, copier)
            if not copier.finish() or not (sum(result.recovered.values()) or result.metadata or result.attachments):
                raise _Failed("no intact record after the header" + (f" ({result.damage[0]})" if result.damage else ""))
    return result


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """The metadata records (first of each name) of an MCAP file, however damaged what follows them is.

    Uses the summary's index when the file is complete, else walks the records from the start,
    without decompressing chunks. ``InputError`` when the file is missing or not MCAP.
    """
    with _open(path) as f:
        size = os.fstat(f.fileno()).st_size
        try:
            records: dict[str, dict[str, str]] = {}
            for record in SeekingReader(f, validate_crcs=True).iter_metadata():
                records.setdefault(record.name, dict(record.metadata))
            return records
        except _ERRORS:
            pass
        if size < len(MAGIC):
            raise InputError("not an MCAP file (too short)", path)
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            if buf[: len(MAGIC)] != MAGIC:
                raise InputError("not an MCAP file (bad magic bytes)", path)
            result = Salvage(size=size)
            _lex(buf, result, None)
    return result.metadata_records


def _summary_channels(f: IO[bytes], result: Salvage) -> dict[int, tuple[Channel, Schema | None]]:
    """Channels (with schemas) and message counts of the summary, when it is intact."""
    try:
        f.seek(0)
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    except _ERRORS:
        return {}
    if summary is None:
        return {}
    channels = {cid: (c, summary.schemas.get(c.schema_id)) for cid, c in summary.channels.items()}
    if summary.statistics is not None:
        expected: Counter[str] = Counter()
        for cid, count in summary.statistics.channel_message_counts.items():
            if cid in summary.channels:
                expected[summary.channels[cid].topic] += count
        result.expected = dict(expected)
    return channels


def _lex(buf: mmap.mmap, result: Salvage, copier: _Copier | None) -> None:
    """Walk the data section record by record, copying what is intact (metadata only without a
    ``copier``) and resyncing after damage."""
    size = result.size
    pos = len(MAGIC)
    while True:
        if pos >= size:
            result.note(size, "the file ends before the end of the data section (the writer stopped)")
            return
        if size - pos < _RECORD_HEAD:
            result.note(pos, f"the file ends inside a record ({size - pos} bytes after the last complete one)")
            return
        opcode = buf[pos]
        (length,) = struct.unpack_from("<Q", buf, pos + 1)
        end = pos + _RECORD_HEAD + length
        known = opcode in Opcode._value2member_map_ or opcode in _USER_OPCODES
        if end > size or not known:
            what = "runs past the end of the file" if known else "has an unknown opcode"
            result.note(pos, f"record (opcode 0x{opcode:02x}) {what}")
            nxt = _next_chunk(buf, pos + 1, size)
            result.skipped_bytes += (size if nxt is None else nxt) - pos
            if nxt is None:
                return
            pos = nxt
            continue
        body = buf[pos + _RECORD_HEAD : end]
        if opcode == Opcode.DATA_END:
            _check_data_crc(buf, body, pos, result)
            result.data_end = True
            return
        _record(opcode, body, pos, result, copier)
        pos = end


def _record(opcode: int, body: bytes, pos: int, result: Salvage, copier: _Copier | None) -> None:
    """Copy one top-level record, or note why it is damaged."""
    stream = ReadDataStream(io.BytesIO(body))
    try:
        if opcode == Opcode.METADATA:
            record = Metadata.read(stream)
            result.metadata_records.setdefault(record.name, dict(record.metadata))
            if copier is not None:
                copier.metadata(record)
        elif copier is None:
            return
        elif opcode == Opcode.HEADER:
            copier.header(Header.read(stream))
        elif opcode == Opcode.CHUNK:
            chunk = Chunk.read(stream)
            if len(chunk.data) != len(body) - _CHUNK_FIXED - len(chunk.compression.encode()) - 8:
                raise ValueError("chunk length fields disagree")
            if chunk.uncompressed_size > _MAX_UNCOMPRESSED:
                raise ValueError(f"claims {chunk.uncompressed_size} uncompressed bytes")
            records = breakup_chunk(chunk, validate_crc=True)
            copier.chunk(chunk, records)
        elif opcode == Opcode.ATTACHMENT:
            if zlib.crc32(body[:-4]) != struct.unpack_from("<I", body, len(body) - 4)[0]:
                raise ValueError("attachment CRC mismatch")
            copier.attachment(Attachment.read(stream))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            # Unchunked files hold these at the top level; copy them as a one-record chunk.
            read = {Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read}.get(opcode)
            copier.records([read(stream) if read else Message.read(stream, len(body))])
        elif opcode == Opcode.FOOTER:
            raise ValueError("a footer inside the data section")
    except _ERRORS as error:
        if opcode == Opcode.CHUNK:
            result.chunks_corrupt += 1
        name = Opcode(opcode).name.lower().replace("_", " ") if opcode in Opcode._value2member_map_ else "record"
        result.note(pos, f"corrupt {name} ({type(error).__name__}: {_first_line(error)})")


def _check_data_crc(buf: mmap.mmap, body: bytes, data_end: int, result: Salvage) -> None:
    """Records outside chunks (metadata, indexes) have no CRC of their own: the data-section one covers them."""
    try:
        (expected,) = struct.unpack_from("<I", body, 0)
    except struct.error:
        result.note(data_end, "corrupt data end record")
        return
    if expected == 0 or result.damage:
        return
    crc = 0
    for start in range(0, data_end, 1 << 20):
        crc = zlib.crc32(buf[start : min(data_end, start + (1 << 20))], crc)
    if crc != expected:
        result.note(data_end, "data-section CRC mismatch: a record without its own CRC (metadata, index) is altered")


def _next_chunk(buf: mmap.mmap, start: int, size: int) -> int | None:
    """Offset of the next record after ``start`` that is laid out as a chunk, or None."""
    pos = start
    while (pos := buf.find(b"\x06", pos, size)) >= 0:
        if _looks_like_chunk(buf, pos, size):
            return pos
        pos += 1
    return None


def _looks_like_chunk(buf: mmap.mmap, pos: int, size: int) -> bool:
    head = pos + _RECORD_HEAD
    if head + _CHUNK_FIXED > size:
        return False
    (length,) = struct.unpack_from("<Q", buf, pos + 1)
    (clen,) = struct.unpack_from("<I", buf, head + _CHUNK_FIXED - 4)
    if clen > 4 or head + length > size or head + _CHUNK_FIXED + clen + 8 > size:
        return False
    if bytes(buf[head + _CHUNK_FIXED : head + _CHUNK_FIXED + clen]) not in (b"", b"zstd", b"lz4"):
        return False
    (dlen,) = struct.unpack_from("<Q", buf, head + _CHUNK_FIXED + clen)
    return _CHUNK_FIXED + clen + 8 + dlen == length


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else "no detail"


# --- the command ---------------------------------------------------------------------------


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "recover",
        help="salvage the complete chunks of a truncated or corrupt MCAP file (recording or run)",
        description=(
            "Copy every intact chunk, metadata record and attachment of a damaged MCAP file (cut off by a "
            "crash, or with flipped bytes) into a fresh, valid file, and report what was lost. A damaged "
            "handreplay recording becomes a valid recording of its complete frames before the damage "
            "(--raw: keep every salvaged message instead). Exit 0: nothing lost; 3: lossy; 1: nothing "
            "salvageable. After a crash the partial output is the hidden .NAME.PID.HEX.tmp file beside "
            "the output the writer was making."
        ),
    )
    p.add_argument("broken", type=Path, metavar="BROKEN.mcap", help="damaged input (never modified)")
    p.add_argument("out", type=Path, metavar="OUT.mcap", help="where to write what was salvaged")
    p.add_argument("--raw", action="store_true",
                   help="for a recording: keep the byte-level salvage, do not rebuild a valid recording")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rebuilt: dict[str, Any] | None = None
    try:
        with atomic_path(args.out, overwrite=args.force, what=".mcap file", inputs=[args.broken]) as tmp:
            with open(tmp, "xb") as output:
                result = salvage(args.broken, output)
            if _RECORDING_METADATA in result.metadata_records and not result.complete and not args.raw:
                rebuilt = _rebuild_recording(tmp, result)
    except _Failed as error:
        print(f"replay recover: error: {args.broken}: nothing salvageable: {error}", file=sys.stderr)
        return EXIT_FAILED
    code = EXIT_COMPLETE if result.complete else EXIT_LOSSY
    report = _report(args.broken, args.out, result, rebuilt, code)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for line in _report_lines(report):
            print(line)
    return code


def _rebuild_recording(tmp: Path, result: Salvage) -> dict[str, Any]:
    """Rewrite the raw salvage at ``tmp`` as a valid recording of its complete frames."""
    from handreplay.recorder.mcap_io import recover_recording, write_recording

    try:
        recovered = recover_recording(tmp)
        write_recording(tmp, recovered.recording, overwrite=True,
                        annotations="/hand/keypoints/annotations" in result.recovered)
    except InputError as error:
        return {"frames": None, "error": error.message}
    return {"frames": recovered.recording.n_frames, "expected_frames": recovered.expected_frames,
            "dropped_executions": recovered.dropped_executions, "error": None}


def _report(broken: Path, out: Path, result: Salvage, rebuilt: dict[str, Any] | None, code: int) -> dict[str, Any]:
    topics = sorted(set(result.recovered) | set(result.expected or {}))
    return {
        "input": str(broken),
        "output": str(out),
        "exit": code,
        "complete": result.complete,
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
        "recording": rebuilt,
    }


def _report_lines(report: dict[str, Any]) -> Iterator[str]:
    verdict = "complete" if report["complete"] else "LOSSY"
    yield f"{report['input']} -> {report['output']}: {verdict} (exit {report['exit']})"
    if report["first_damage"] is not None:
        yield (f"  damage from byte {report['first_damage']} of {report['size_bytes']} "
               f"({report['bytes_after_damage']} bytes after it, {report['skipped_bytes']} skipped)")
    for line in report["damage"][:10]:
        yield f"    {line}"
    if len(report["damage"]) > 10:
        yield f"    ... {len(report['damage']) - 10} more"
    chunks = report["chunks"]
    yield (f"  chunks: {chunks['recovered']} recovered, {chunks['corrupt']} corrupt; "
           f"{report['metadata_records']} metadata records, {report['attachments']} attachments")
    if report["orphan_messages"]:
        yield f"  {report['orphan_messages']} messages of intact chunks lost with their channel definitions"
    width = max((len(t) for t in report["messages"]), default=0)
    for topic, counts in report["messages"].items():
        expected = "" if counts["expected"] is None else f" of {counts['expected']}"
        yield f"  {topic:<{width}}  {counts['recovered']}{expected} messages"
    rebuilt = report["recording"]
    if rebuilt is not None:
        if rebuilt["error"] is None:
            yield (f"  recording: {rebuilt['frames']} of {rebuilt['expected_frames']} frames kept (the complete frames "
                   f"before the damage), {rebuilt['dropped_executions']} execution(s) dropped")
        else:
            yield f"  recording could not be rebuilt ({rebuilt['error']}); wrote the raw salvage"
