"""The MCAP writer of run files and recordings: mcap's ``Writer`` with a message appended in two writes.

``mcap.writer.Writer.add_message`` builds a ``Message`` record object and writes its six fields
one ``struct.pack`` and ``BytesIO.write`` at a time, seeking back to fill in the record's length:
about 8 us a message, and a run writes six to nine messages a frame (issue 26). ``Writer.add_message``
here writes the same record, byte for byte, as one packed head and the data::

    opcode 0x05 | length = 22 + len(data) (u64) | channel id (u16) | sequence (u32) | log time (u64)
    | publish time (u64) | data

and keeps the same account (the message index of the chunk, its start and end times, the file's
statistics) in the same order, so that the chunks, their indexes and the summary, hence every byte
of the file, are those of mcap's writer (``tests/test_mcap_writer.py`` compares the two). Without
chunking it is mcap's own path. The attributes it updates are mcap's private ones (``mcap<2`` is
pinned in ``pyproject.toml``); were they to move, the first message fails loudly, never silently.
"""

from __future__ import annotations

import struct

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer as _McapWriter

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""Opcode, record length, channel id, sequence, log time, publish time."""
_MESSAGE_FIELDS = 2 + 4 + 8 + 8
"""The record length of a message without its data."""


class Writer(_McapWriter):
    """``mcap.writer.Writer`` whose ``add_message`` writes the same bytes faster (module docstring)."""

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        builder = self._Writer__chunk_builder  # type: ignore[attr-defined]
        if not builder:
            super().add_message(channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time,
                                sequence=sequence)
            return
        stats = self._Writer__statistics  # type: ignore[attr-defined]
        if stats.message_count == 0:
            stats.message_start_time = log_time
        else:
            stats.message_start_time = min(log_time, stats.message_start_time)
        stats.message_end_time = max(log_time, stats.message_end_time)
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        # ChunkBuilder.add_message
        if builder.num_messages == 0:
            builder.message_start_time = log_time
        else:
            builder.message_start_time = min(builder.message_start_time, log_time)
        builder.message_end_time = max(builder.message_end_time, log_time)
        index = builder.message_indices.get(channel_id)
        if not index:
            index = builder.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        buffer = builder.record_writer._buffer
        index.records.append((log_time, buffer.tell()))
        builder.num_messages += 1
        buffer.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, sequence, log_time,
                                        publish_time))
        buffer.write(data)
        self._Writer__maybe_finalize_chunk()  # type: ignore[attr-defined]


__all__ = ["Writer"]
