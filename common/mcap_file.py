"""The MCAP layer: every byte of an MCAP file that handreplay reads goes through here.

MCAP is the container of recordings (``schemas/TOPICS.md``) and runs (``schemas/RUNS.md``);
this module knows the container and nothing of what the topics mean. It holds the magic, the
record framing, the footer, the summary, the three CRCs (chunk, data section, summary), chunk
decompression, the metadata reader (strict or salvaging) and the linear walk that recovery and
the byte-level salvage (``formats/salvage.py``) share.

Records are framed here, with every declared length checked against the bytes that are really
there, and only then handed to the mcap library's record classes, as a bounded body: a forged
length can make a read fail, never allocate. What a damaged file gives is one of the typed
errors of ``common/errors.py`` (``DamagedFileError`` and its kinds), never a library error.

Two ways in:

- :class:`McapFile` (strict): a complete file read through its summary. Opening it checks the
  magic at both ends, the footer and the data-section and summary CRCs in one pass over the
  bytes, which may also hash them (sha256: ``replay run`` reads a recording twice, this pass
  and the frames); every chunk, message and metadata record is then found through the summary's
  indexes, and only the chunks that hold the channels asked for are decompressed.
- :func:`walk` (salvaging): the data section record by record from the start, noting where the
  framing breaks; ``recover_recording``, ``replay recover`` and ``read_metadata(salvage=True)``
  use it on damaged files.

Sizes that a file declares are checked before anything is allocated: a chunk's uncompressed
size against ``MAX_CHUNK_BYTES`` (and decompression stops there whatever the codec says), the
summary against ``MAX_SUMMARY_BYTES``, a channel's message count against what the file's
chunks can hold (``message_bound``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import mmap
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.summary import Summary

from handreplay.common.errors import (
    ChecksumError,
    CorruptRecordError,
    DamagedFileError,
    DeclaredSizeError,
    NotMcapError,
    TruncatedError,
)
from handreplay.common.inputs import open_input

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEAD = 1 + 8
"""Opcode and record length, before every record."""
FOOTER_BYTES = RECORD_HEAD + 8 + 8 + 4
"""The footer record: summary start, summary offset start, summary CRC."""
DATA_END_BYTES = RECORD_HEAD + 4
MESSAGE_HEAD = 2 + 4 + 8 + 8
"""A message record's fixed fields: channel id, sequence, log time, publish time."""
MIN_MESSAGE_RECORD = RECORD_HEAD + MESSAGE_HEAD
"""The fewest bytes one message takes inside a chunk: the bound behind ``message_bound``."""
CHUNK_FIXED = 8 + 8 + 8 + 4 + 4
"""A chunk's fields before its compression name: start and end time, uncompressed size and CRC, name length."""
MAX_CHUNK_BYTES = 256 << 20
"""Most uncompressed bytes of one chunk that we decompress (256 MiB). handreplay writes 1 MiB
(recordings) and 4 MiB (runs) chunks; a chunk declaring more is refused before decompression,
and decompression stops here whatever the compressed data says (a zstd or lz4 bomb)."""
MAX_SUMMARY_BYTES = 256 << 20
"""Most bytes of a summary section that we read into memory (a 100 GB file of 1 MiB chunks has ~10 MB)."""
READ_BLOCK = 1 << 18
"""Bytes per read in the checking pass (256 KiB): the syscalls cost nothing next to sha256, and a streaming reader stays small."""
USER_OPCODES = range(0x80, 0x100)
"""Opcodes the MCAP spec leaves to users: skipped. Anything else unknown is damage."""
KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
COMPRESSIONS = ("", "zstd", "lz4")

_READERS: dict[int, Callable[[ReadDataStream], McapRecord]] = {
    Opcode.HEADER: Header.read,
    Opcode.FOOTER: Footer.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.DATA_END: DataEnd.read,
}


def opcode_name(opcode: int) -> str:
    """``chunk``, ``metadata index``, ... or ``record 0xNN`` for an opcode the spec does not name."""
    if opcode in KNOWN_OPCODES:
        return Opcode(opcode).name.lower().replace("_", " ")
    return f"record 0x{opcode:02x}"


# --- bounded record bodies -------------------------------------------------------------------


class _Short(Exception):
    """A field runs past the end of its record (internal: becomes a ``CorruptRecordError``)."""


class _Body(ReadDataStream):
    """A record body for the mcap library's ``Record.read``: reads never go past its end.

    The library's stream accepts short reads and a negative length (which ``BytesIO`` takes
    for "everything"); here both are damage, and nothing is allocated for a forged length.
    """

    def __init__(self, data: bytes | memoryview) -> None:
        super().__init__(None)  # type: ignore[arg-type]
        self._data = memoryview(data)

    def read(self, length: int) -> bytes:
        start = self._count
        if length < 0 or start + length > len(self._data):
            raise _Short(f"a field of {length} bytes at {start} runs past the record's {len(self._data)} bytes")
        self._count = start + length
        return bytes(self._data[start : self._count])


def parse_record(opcode: int, body: bytes | memoryview, path: str | os.PathLike[str] | None,
                 offset: int | None = None) -> McapRecord | None:
    """The record ``body`` holds (None for an opcode we do not read); ``CorruptRecordError`` if it does not parse."""
    if opcode == Opcode.MESSAGE:
        return _message(body, path, offset)
    reader = _READERS.get(opcode)
    if reader is None:
        return None
    try:
        return reader(_Body(body))
    except _Short as error:
        raise CorruptRecordError(f"corrupt {opcode_name(opcode)} record ({error})", path, offset=offset) from None
    except UnicodeDecodeError:
        raise CorruptRecordError(f"corrupt {opcode_name(opcode)} record (a name is not UTF-8)", path,
                                 offset=offset) from None


def _message(body: bytes | memoryview, path: str | os.PathLike[str] | None, offset: int | None) -> Message:
    if len(body) < MESSAGE_HEAD:
        raise CorruptRecordError(f"corrupt message record ({len(body)} bytes, fewer than its {MESSAGE_HEAD} "
                                 "bytes of fixed fields)", path, offset=offset)
    channel_id, sequence, log_time, publish_time = struct.unpack_from("<HIQQ", body, 0)
    return Message(channel_id=channel_id, log_time=log_time, data=bytes(body[MESSAGE_HEAD:]),
                   publish_time=publish_time, sequence=sequence)


def iter_framed(data: bytes | memoryview, path: str | os.PathLike[str] | None, base: int = 0,
                where: str = "") -> Iterator[tuple[int, int, memoryview]]:
    """``(offset, opcode, body)`` of the records packed in ``data`` (a summary section, a chunk's content).

    ``base`` is the offset of ``data[0]`` in the file (for error messages). A record whose length
    runs past the end of ``data`` is a ``CorruptRecordError``.
    """
    view = memoryview(data)
    pos, end = 0, len(view)
    while pos < end:
        if end - pos < RECORD_HEAD:
            raise CorruptRecordError(f"{where}ends inside a record header ({end - pos} bytes left)", path,
                                     offset=base + pos)
        opcode = view[pos]
        (length,) = struct.unpack_from("<Q", view, pos + 1)
        start = pos + RECORD_HEAD
        if length > end - start:
            raise CorruptRecordError(f"{where}{opcode_name(opcode)} declares {length} bytes, {end - start} remain",
                                     path, offset=base + pos)
        yield base + pos, opcode, view[start : start + length]
        pos = start + length


# --- chunks ----------------------------------------------------------------------------------


def decompress(compression: str, data: bytes | memoryview, size: int, path: str | os.PathLike[str] | None,
               offset: int | None = None) -> bytes:
    """A chunk's content: exactly ``size`` bytes, or a typed error; never more than ``MAX_CHUNK_BYTES``.

    The declared size is checked before decompressing, and the codecs are read through a bounded
    stream, so a small chunk that expands without end (a zstd frame without a content size, an
    lz4 bomb) stops at ``size`` + 1 bytes.
    """
    if size > MAX_CHUNK_BYTES:
        raise DeclaredSizeError(f"a chunk declares {size} uncompressed bytes, above the cap of {MAX_CHUNK_BYTES} "
                                "(common.mcap_file.MAX_CHUNK_BYTES)", path, offset=offset)
    if compression == "":
        out = bytes(data)
    elif compression == "zstd":
        out = _zstd(data, size, path, offset)
    elif compression == "lz4":
        out = _lz4(data, size, path, offset)
    else:
        raise CorruptRecordError(f"a chunk has unknown compression {compression[:20]!r} (MCAP knows zstd, lz4, none)",
                                 path, offset=offset)
    if len(out) != size:
        got = f"more than {size}" if len(out) > size else str(len(out))
        raise CorruptRecordError(f"a chunk decompresses to {got} bytes, it declares {size}", path, offset=offset)
    return out


def _zstd(data: bytes | memoryview, size: int, path: str | os.PathLike[str] | None, offset: int | None) -> bytes:
    import io

    import zstandard

    try:
        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=True) as reader:
            parts, got = [], 0
            while got <= size:
                part = reader.read(size + 1 - got)
                if not part:
                    break
                parts.append(part)
                got += len(part)
            return b"".join(parts)
    except zstandard.ZstdError as error:
        raise CorruptRecordError(f"a zstd chunk does not decompress ({error})", path, offset=offset) from None


def _lz4(data: bytes | memoryview, size: int, path: str | os.PathLike[str] | None, offset: int | None) -> bytes:
    try:
        import lz4.frame
    except ImportError:  # pragma: no cover - lz4 comes with mcap's extras
        raise CorruptRecordError("an lz4 chunk, and the lz4 package is not installed", path, offset=offset) from None
    try:
        return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=size + 1)
    except RuntimeError as error:  # lz4.frame reports bad data as RuntimeError
        raise CorruptRecordError(f"an lz4 chunk does not decompress ({error})", path, offset=offset) from None


def chunk_content(chunk: Chunk, path: str | os.PathLike[str] | None, offset: int | None = None, *,
                  validate_crc: bool = True) -> bytes:
    """The decompressed records of ``chunk``, its CRC checked (when it has one and ``validate_crc``)."""
    data = decompress(chunk.compression, chunk.data, chunk.uncompressed_size, path, offset)
    if validate_crc and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ChecksumError("a chunk's CRC does not match its content", path, offset=offset)
    return data


def chunk_records(chunk: Chunk, path: str | os.PathLike[str] | None, offset: int | None = None, *,
                  validate_crc: bool = True, channels: Iterable[int] | None = None) -> list[McapRecord]:
    """Schemas, channels and messages of ``chunk`` in order; with ``channels``, only their messages."""
    data = chunk_content(chunk, path, offset, validate_crc=validate_crc)
    wanted = None if channels is None else frozenset(channels)
    records: list[McapRecord] = []
    where = f"the chunk at byte {offset} " if offset is not None else "a chunk "
    for _at, opcode, body in iter_framed(data, path, where=where):
        if opcode == Opcode.MESSAGE:
            if wanted is not None and len(body) >= 2 and struct.unpack_from("<H", body)[0] not in wanted:
                continue
            records.append(_message(body, path, offset))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            record = parse_record(opcode, body, path, offset)
            assert record is not None
            records.append(record)
    return records


def read_chunk_record(body: bytes | memoryview, path: str | os.PathLike[str] | None, offset: int | None) -> Chunk:
    """A chunk record's fields, with its inner lengths checked against the record's length."""
    chunk = parse_record(Opcode.CHUNK, body, path, offset)
    assert isinstance(chunk, Chunk)
    if CHUNK_FIXED + len(chunk.compression.encode()) + 8 + len(chunk.data) != len(body):
        raise CorruptRecordError("a chunk's length fields disagree", path, offset=offset)
    return chunk


# --- the strict reader -----------------------------------------------------------------------


@dataclass(frozen=True)
class FooterInfo:
    """Where the footer says the summary is, and its CRC."""

    summary_start: int
    summary_offset_start: int
    summary_crc: int
    footer_start: int
    data_end: int
    """Offset of the DataEnd record: the data section is ``[0, data_end)``."""
    data_crc: int


def parse_footer(head: bytes, tail: bytes, size: int, path: str | os.PathLike[str] | None) -> FooterInfo:
    """The footer of a file of ``size`` bytes from its first 8 and last 37 bytes (``tail``; short if the file is)."""
    if head != MAGIC:
        raise NotMcapError("not an MCAP file (bad magic bytes)", path)
    if size < 2 * len(MAGIC) + FOOTER_BYTES or len(tail) != FOOTER_BYTES + len(MAGIC):
        raise TruncatedError(f"truncated MCAP file ({size} bytes, no footer)", path)
    footer_start = size - len(MAGIC) - FOOTER_BYTES
    if tail[-len(MAGIC):] != MAGIC or tail[0] != Opcode.FOOTER or struct.unpack_from("<Q", tail, 1)[0] != 20:
        raise TruncatedError("truncated MCAP file (no footer at the end; `replay recover FILE OUT.mcap` salvages "
                             "the complete chunks)", path)
    summary_start, summary_offset_start, summary_crc = struct.unpack_from("<QQI", tail, RECORD_HEAD)
    if summary_start == 0:  # the MCAP spec's "no summary section"
        raise TruncatedError("no summary section (not written by a complete writer; try `replay recover FILE "
                             "OUT.mcap`)", path)
    if not len(MAGIC) + DATA_END_BYTES <= summary_start <= footer_start:
        raise CorruptRecordError("corrupt MCAP file (footer points outside the file)", path)
    if summary_offset_start and not summary_start <= summary_offset_start <= footer_start:
        raise CorruptRecordError("corrupt MCAP file (footer's summary offsets point outside the summary)", path)
    if footer_start - summary_start > MAX_SUMMARY_BYTES:
        raise DeclaredSizeError(f"summary section of {footer_start - summary_start} bytes, above the cap of "
                                f"{MAX_SUMMARY_BYTES} (common.mcap_file.MAX_SUMMARY_BYTES)", path)
    return FooterInfo(summary_start, summary_offset_start, summary_crc, footer_start,
                      summary_start - DATA_END_BYTES, 0)


def check_data_end(record: bytes, path: str | os.PathLike[str] | None) -> int:
    """The data-section CRC from the DataEnd record that must precede the summary."""
    if len(record) != DATA_END_BYTES or record[0] != Opcode.DATA_END or struct.unpack_from("<Q", record, 1)[0] != 4:
        raise CorruptRecordError("corrupt MCAP file (no DataEnd record before the summary)", path)
    return int(struct.unpack_from("<I", record, RECORD_HEAD)[0])


def summary_crc(data: bytes | memoryview | mmap.mmap, foot: FooterInfo) -> int:
    """CRC-32 of what the footer's summary CRC covers: the summary section and the footer up to the CRC."""
    return zlib.crc32(data[foot.summary_start : foot.footer_start + RECORD_HEAD + 8 + 8])


def parse_summary(data: bytes | memoryview, foot: FooterInfo, path: str | os.PathLike[str] | None) -> Summary:
    """The summary section's records, checked: channels name schemas it holds, indexes point inside the
    data section, chunks do not overlap, statistics count only its channels."""
    summary = Summary()
    for offset, opcode, body in iter_framed(data, path, base=foot.summary_start, where="the summary section "):
        record = parse_record(opcode, body, path, offset)
        if isinstance(record, Schema):
            summary.schemas[record.id] = record
        elif isinstance(record, Channel):
            summary.channels[record.id] = record
        elif isinstance(record, ChunkIndex):
            summary.chunk_indexes.append(record)
        elif isinstance(record, MetadataIndex):
            summary.metadata_indexes.append(record)
        elif isinstance(record, AttachmentIndex):
            summary.attachment_indexes.append(record)
        elif isinstance(record, Statistics):
            summary.statistics = record
    for channel in summary.channels.values():
        if channel.schema_id and channel.schema_id not in summary.schemas:
            raise CorruptRecordError(f"channel {channel.id} ({channel.topic[:80]}) names schema {channel.schema_id}, "
                                     "which the summary does not hold", path)
    end = len(MAGIC)
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start = index.chunk_start_offset
        if start < end or index.chunk_length < RECORD_HEAD + CHUNK_FIXED or start + index.chunk_length > foot.data_end:
            raise CorruptRecordError(f"a chunk index points at bytes {start}..{start + index.chunk_length}, outside "
                                     "the data section or over another chunk", path)
        end = start + index.chunk_length
    for meta in summary.metadata_indexes:
        if meta.offset < len(MAGIC) or meta.length < RECORD_HEAD or meta.offset + meta.length > foot.data_end:
            raise CorruptRecordError(f"a metadata index points at bytes {meta.offset}..{meta.offset + meta.length}"
                                     ", outside the data section", path)
    if summary.statistics is not None:
        for channel_id in summary.statistics.channel_message_counts:
            if channel_id not in summary.channels:
                raise CorruptRecordError(f"the statistics count messages of channel {channel_id}, which the "
                                         "summary does not hold", path)
    return summary


class McapFile:
    """A complete MCAP file, read through its summary (strict: any damage is a ``DamagedFileError``).

    ``validate_crcs`` checks the data-section and summary CRCs at open, in one pass over the file
    that with ``sha256`` also hashes every byte (``self.sha256``, hex); ``progress(n)`` is called
    after each block of that pass. Chunk CRCs are checked as chunks are read (``validate_crcs``).
    The file is opened once (``common.inputs.open_input``: regular files only) and every later
    read uses that descriptor, so the bytes that were hashed are the bytes that are read.

    Attributes: ``path``, ``size``, ``header`` (mcap ``Header``), ``summary`` (mcap ``Summary``,
    validated: channels name schemas it holds, indexes point inside the data section, chunks do
    not overlap, message counts fit the chunks), ``footer`` (``FooterInfo``), ``sha256``.
    """

    def __init__(self, path: str | os.PathLike[str], *, validate_crcs: bool = True, sha256: bool = False,
                 progress: Callable[[int], object] | None = None, what: str = ".mcap file") -> None:
        self.path = Path(path)
        self.validate_crcs = validate_crcs
        self._file = open_input(self.path, what)
        self._last_chunk: tuple[int, Chunk] | None = None
        """The chunk read last: a reader that takes the calibration from the first chunk and then
        streams the frames from it reads that chunk once, not twice (one chunk in memory)."""
        try:
            self.size = os.fstat(self._file.fileno()).st_size
            self.footer = self._footer()
            self.sha256, summary_bytes = self._check_pass(sha256, progress)
            self.summary = self._summary(summary_bytes)
            self.header = self._header()
        except BaseException:
            self._file.close()
            raise

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    # -- reading bytes
    def read_at(self, offset: int, length: int, what: str = "record") -> bytes:
        """``length`` bytes at ``offset``, which must lie inside the file."""
        if offset < 0 or length < 0 or offset + length > self.size:
            raise CorruptRecordError(f"a {what} of {length} bytes at byte {offset} lies outside the file "
                                     f"({self.size} bytes)", self.path)
        self._file.seek(offset)
        data = self._file.read(length)
        if len(data) != length:
            raise TruncatedError(f"the file shrank while being read ({what} at byte {offset})", self.path)
        return data

    def record_at(self, offset: int, opcode: int, length: int | None = None) -> tuple[McapRecord, memoryview]:
        """The record of kind ``opcode`` at ``offset`` (``length``: the whole record's, when an index gives it)."""
        head = self.read_at(offset, RECORD_HEAD, opcode_name(opcode))
        (body_length,) = struct.unpack_from("<Q", head, 1)
        if head[0] != opcode:
            raise CorruptRecordError(f"expected a {opcode_name(opcode)} record, found {opcode_name(head[0])}",
                                     self.path, offset=offset)
        if length is not None and body_length != length - RECORD_HEAD:
            raise CorruptRecordError(f"a {opcode_name(opcode)} record's length disagrees with its index",
                                     self.path, offset=offset)
        if body_length > self.footer.data_end - offset - RECORD_HEAD:
            raise CorruptRecordError(f"a {opcode_name(opcode)} record runs past the data section", self.path,
                                     offset=offset)
        body = memoryview(self.read_at(offset + RECORD_HEAD, body_length, opcode_name(opcode)))
        record = parse_record(opcode, body, self.path, offset)
        assert record is not None
        return record, body

    # -- loading
    def _footer(self) -> FooterInfo:
        f = self._file
        f.seek(0)
        head = f.read(len(MAGIC))
        tail = b""
        if self.size >= 2 * len(MAGIC) + FOOTER_BYTES:
            f.seek(self.size - len(MAGIC) - FOOTER_BYTES)
            tail = f.read(FOOTER_BYTES + len(MAGIC))
        foot = parse_footer(head, tail, self.size, self.path)
        f.seek(foot.data_end)
        return dataclasses.replace(foot, data_crc=check_data_end(f.read(DATA_END_BYTES), self.path))

    def _check_pass(self, sha256: bool, progress: Callable[[int], object] | None) -> tuple[str | None, bytes]:
        """(sha256 or None, the summary section's bytes): one read of the file when it must be checked or hashed."""
        foot = self.footer
        if not (self.validate_crcs or sha256):
            return None, self.read_at(foot.summary_start, foot.footer_start - foot.summary_start, "summary section")
        # The summary CRC covers the summary section and the footer up to the CRC itself.
        crc_end = foot.footer_start + RECORD_HEAD + 8 + 8
        digest = hashlib.sha256() if sha256 else None
        data_crc = 0
        region = bytearray()
        buffer = bytearray(READ_BLOCK)
        view = memoryview(buffer)
        f = self._file
        f.seek(0)
        pos = 0
        while pos < self.size:
            n = f.readinto(view[: min(READ_BLOCK, self.size - pos)])  # type: ignore[attr-defined]
            if not n:
                raise TruncatedError("the file shrank while being read", self.path)
            block = view[:n]
            if digest is not None:
                digest.update(block)
            if pos < foot.data_end:
                data_crc = zlib.crc32(block[: foot.data_end - pos], data_crc)
            lo, hi = max(pos, foot.summary_start), min(pos + n, crc_end)
            if lo < hi:
                region += block[lo - pos : hi - pos]
            if progress is not None:
                progress(n)
            pos += n
        if self.validate_crcs:
            if foot.summary_crc and zlib.crc32(region) != foot.summary_crc:  # == summary_crc(file bytes, foot)
                raise ChecksumError("corrupt MCAP file (summary CRC mismatch)", self.path)
            if foot.data_crc and data_crc != foot.data_crc:
                raise ChecksumError("corrupt MCAP file (data section CRC mismatch)", self.path)
        return (digest.hexdigest() if digest is not None else None), bytes(region[: foot.footer_start - foot.summary_start])

    def _summary(self, data: bytes) -> Summary:
        summary = parse_summary(data, self.footer, self.path)
        if summary.statistics is not None:
            for channel_id, count in summary.statistics.channel_message_counts.items():
                bound = self._message_bound(summary, channel_id)
                if count > bound:
                    topic = summary.channels[channel_id].topic[:80]
                    raise DeclaredSizeError(f"the statistics declare {count} messages on {topic}, more than the "
                                            f"file's chunks can hold (at most {bound})", self.path)
        return summary

    def _header(self) -> Header:
        offset = len(MAGIC)
        record, _ = self.record_at(offset, Opcode.HEADER)
        assert isinstance(record, Header)
        return record

    def _message_bound(self, summary: Summary, channel_id: int) -> int:
        """Most messages of a channel the file can hold: its chunks' uncompressed bytes over the smallest message."""
        if not summary.chunk_indexes:
            return max(0, self.footer.data_end - len(MAGIC)) // MIN_MESSAGE_RECORD
        indexed = any(c.message_index_offsets for c in summary.chunk_indexes)
        return sum(min(c.uncompressed_size, MAX_CHUNK_BYTES) // MIN_MESSAGE_RECORD for c in summary.chunk_indexes
                   if not indexed or channel_id in c.message_index_offsets)

    def message_bound(self, channel_id: int) -> int:
        """Most messages of ``channel_id`` this file can hold, from the sizes of the chunks that hold it."""
        return self._message_bound(self.summary, channel_id)

    # -- content
    def metadata(self) -> list[tuple[str, dict[str, str]]]:
        """Every metadata record, in file order, found through the summary's metadata index."""
        out = []
        for index in sorted(self.summary.metadata_indexes, key=lambda m: m.offset):
            record, _ = self.record_at(index.offset, Opcode.METADATA, index.length)
            assert isinstance(record, Metadata)
            if record.name != index.name:
                raise CorruptRecordError(f"metadata record {record.name[:80]!r} is indexed as {index.name[:80]!r}",
                                         self.path, offset=index.offset)
            out.append((record.name, dict(record.metadata)))
        return out

    def chunk(self, index: ChunkIndex) -> Chunk:
        """The chunk record an index points at."""
        if self._last_chunk is not None and self._last_chunk[0] == index.chunk_start_offset:
            return self._last_chunk[1]
        _, body = self.record_at(index.chunk_start_offset, Opcode.CHUNK, index.chunk_length)
        chunk = read_chunk_record(body, self.path, index.chunk_start_offset)
        self._last_chunk = (index.chunk_start_offset, chunk)
        return chunk

    def messages(self, channel_ids: Iterable[int]) -> Iterator[Message]:
        """Messages of ``channel_ids`` in log-time order (ties: file order); only their chunks are decompressed.

        Chunks are read one at a time in order of their first log time; chunks whose time ranges
        overlap are merged in memory (files we write never overlap: one chunk in memory).
        """
        wanted = frozenset(channel_ids)
        if not wanted:
            return
        if not self.summary.chunk_indexes:
            yield from self._unchunked_messages(wanted)
            return
        indexed = any(c.message_index_offsets for c in self.summary.chunk_indexes)
        chunks = sorted((c for c in self.summary.chunk_indexes if not indexed or wanted & c.message_index_offsets.keys()),
                        key=lambda c: (c.message_start_time, c.chunk_start_offset))
        group: list[Message] = []
        group_end = -1
        for index in chunks:
            if group and index.message_start_time >= group_end:
                group.sort(key=lambda m: m.log_time)  # stable: keeps file order within a time
                yield from group
                group = []
            group.extend(r for r in chunk_records(self.chunk(index), self.path, index.chunk_start_offset,
                                                  validate_crc=self.validate_crcs, channels=wanted)
                         if isinstance(r, Message))
            group_end = max(group_end, index.message_end_time) if group else index.message_end_time
        group.sort(key=lambda m: m.log_time)
        yield from group

    def _unchunked_messages(self, wanted: frozenset[int]) -> Iterator[Message]:
        """Messages of a file whose summary indexes no chunk: the data section walked once, then sorted."""
        found: list[Message] = []
        data = self.read_at(0, self.footer.data_end + DATA_END_BYTES, "data section")
        for item in walk(data, self.path, resync=False):
            if isinstance(item, Damage):
                raise item.error(self.path)
            offset, opcode, body = item
            if opcode == Opcode.MESSAGE:
                message = _message(body, self.path, offset)
                if message.channel_id in wanted:
                    found.append(message)
            elif opcode == Opcode.CHUNK:
                chunk = read_chunk_record(body, self.path, offset)
                found += [r for r in chunk_records(chunk, self.path, offset, validate_crc=self.validate_crcs,
                                                   channels=wanted) if isinstance(r, Message)]
        found.sort(key=lambda m: m.log_time)
        yield from found


# --- the salvaging walk ----------------------------------------------------------------------


@dataclass(frozen=True)
class Damage:
    """Where ``walk`` found the framing broken, what it saw there, and where reading went on."""

    offset: int
    what: str
    kind: type[DamagedFileError] = CorruptRecordError
    resume: int | None = None
    """Offset of the next record laid out as a chunk, where the walk went on (None: it stopped)."""

    def error(self, path: str | os.PathLike[str] | None) -> DamagedFileError:
        return self.kind(self.what, path, offset=self.offset)


def walk(buf: bytes | mmap.mmap, path: str | os.PathLike[str] | None, *, resync: bool,
         start: int = len(MAGIC)) -> Iterator[tuple[int, int, memoryview] | Damage]:
    """The data section's top-level records in file order: ``(offset, opcode, body)``, up to and with DataEnd.

    Where the framing breaks (a length past the end of the file, an opcode the spec does not
    know), yields a :class:`Damage`; then, with ``resync``, goes on at the next record that is
    laid out as a chunk (``Damage.resume``), else stops. A file that ends before its DataEnd
    record ends with a ``Damage`` of kind ``TruncatedError``. Record bodies are not parsed here.
    """
    # Bodies are copied out (bytes), never views: an mmap cannot close while a view of it lives.
    size = len(buf)
    pos = start
    while True:
        if pos >= size:
            yield Damage(size, "the file ends before the end of the data section (the writer stopped)", TruncatedError)
            return
        if size - pos < RECORD_HEAD:
            yield Damage(pos, f"the file ends inside a record ({size - pos} bytes after the last complete one)",
                         TruncatedError)
            return
        opcode = buf[pos]
        (length,) = struct.unpack_from("<Q", buf, pos + 1)
        known = opcode in KNOWN_OPCODES or opcode in USER_OPCODES
        if length > size - pos - RECORD_HEAD or not known:
            what = "runs past the end of the file" if known else "has an unknown opcode"
            resume = next_chunk(buf, pos + 1) if resync else None
            yield Damage(pos, f"record (opcode 0x{opcode:02x}) {what}", TruncatedError if known else CorruptRecordError,
                         resume)
            if resume is None:
                return
            pos = resume
            continue
        yield pos, opcode, memoryview(buf[pos + RECORD_HEAD : pos + RECORD_HEAD + length])
        if opcode == Opcode.DATA_END:
            return
        pos += RECORD_HEAD + length


def next_chunk(buf: bytes | mmap.mmap, start: int) -> int | None:
    """Offset of the next record after ``start`` that is laid out as a chunk, or None."""
    size = len(buf)
    pos = start
    while (pos := buf.find(b"\x06", pos, size)) >= 0:
        if _looks_like_chunk(buf, pos, size):
            return pos
        pos += 1
    return None


def _looks_like_chunk(buf: bytes | mmap.mmap, pos: int, size: int) -> bool:
    head = pos + RECORD_HEAD
    if head + CHUNK_FIXED > size:
        return False
    (length,) = struct.unpack_from("<Q", buf, pos + 1)
    (clen,) = struct.unpack_from("<I", buf, head + CHUNK_FIXED - 4)
    if clen > 4 or head + length > size or head + CHUNK_FIXED + clen + 8 > size:
        return False
    if bytes(buf[head + CHUNK_FIXED : head + CHUNK_FIXED + clen]) not in (b"", b"zstd", b"lz4"):
        return False
    (dlen,) = struct.unpack_from("<Q", buf, head + CHUNK_FIXED + clen)
    return CHUNK_FIXED + clen + 8 + dlen == length


def attachment_crc_ok(body: bytes | memoryview) -> bool:
    """Whether an attachment record's body matches its CRC (the last 4 bytes; 0 means none was written)."""
    if len(body) < 4:
        return False
    stored = int.from_bytes(body[-4:], "little")
    return stored == 0 or zlib.crc32(body[:-4]) == stored


def data_crc(buf: bytes | memoryview | mmap.mmap, end: int) -> int:
    """CRC-32 of ``buf[:end]``, the data section's (magic to DataEnd), in 1 MiB steps."""
    crc = 0
    for start in range(0, end, READ_BLOCK):
        crc = zlib.crc32(buf[start : min(end, start + READ_BLOCK)], crc)
    return crc


@contextmanager
def mapped(path: str | os.PathLike[str], what: str = ".mcap file") -> Iterator[bytes | mmap.mmap]:
    """The file's bytes, memory-mapped (read-only); an empty file maps to ``b""``."""
    with open_input(path, what) as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            yield b""
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            yield buf


# --- metadata --------------------------------------------------------------------------------


def read_metadata(path: str | os.PathLike[str], *, salvage: bool = False,
                  what: str = ".mcap file") -> dict[str, dict[str, str]]:
    """The metadata records of an MCAP file by name (the first of each name).

    Strict (default): the file must be complete; records come through its summary's index, and
    any damage is a ``DamagedFileError``. With ``salvage``, a file that is not complete (cut by a
    crash, flipped bytes) gives the metadata records that precede its damage, read from the start
    without decompressing a chunk; ``NotMcapError`` when it is not MCAP at all.
    """
    try:
        with McapFile(path, validate_crcs=True, what=what) as mcap:
            records: dict[str, dict[str, str]] = {}
            for name, values in mcap.metadata():
                records.setdefault(name, values)
            return records
    except DamagedFileError:
        if not salvage:
            raise
    return salvaged_metadata(path, what=what)


def salvaged_metadata(path: str | os.PathLike[str], *, what: str = ".mcap file") -> dict[str, dict[str, str]]:
    """The metadata records (first of each name) before the first damage, walking from the start."""
    with mapped(path, what) as buf:
        if len(buf) < len(MAGIC) or buf[: len(MAGIC)] != MAGIC:
            raise NotMcapError("not an MCAP file (bad magic bytes)", path)
        records: dict[str, dict[str, str]] = {}
        # With resync: metadata written after a damaged chunk (a run's summary) is found too.
        for item in walk(buf, path, resync=True):
            if isinstance(item, Damage):
                continue
            offset, opcode, body = item
            if opcode == Opcode.METADATA:
                try:
                    record = parse_record(opcode, body, path, offset)
                except CorruptRecordError:
                    continue
                assert isinstance(record, Metadata)
                records.setdefault(record.name, dict(record.metadata))
        return records


def topics_of(summary: Summary, path: str | os.PathLike[str] | None) -> dict[str, tuple[Channel, Schema | None]]:
    """Topic -> (channel, schema) of a summary; ``CorruptRecordError`` if two channels share a topic."""
    out: dict[str, tuple[Channel, Schema | None]] = {}
    for _cid, channel in sorted(summary.channels.items()):
        if channel.topic in out:
            raise CorruptRecordError(f"topic {channel.topic[:80]} appears on two channels", path)
        out[channel.topic] = (channel, summary.schemas.get(channel.schema_id))
    return out
