"""``common.mcap_writer.Writer`` writes the bytes of mcap's own writer, message for message (issue 26)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from handreplay.common.mcap_writer import Writer


def _write(cls: type, chunk_size: int, *, chunking: bool = True) -> bytes:
    """A file of three channels' messages of random sizes, times out of order and sequences large."""
    rng = np.random.default_rng(7)
    out = io.BytesIO()
    writer = cls(out, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_crcs=True,
                 enable_data_crcs=True, use_chunking=chunking)
    writer.start(profile="test", library="test")
    schema = writer.register_schema(name="s", encoding="protobuf", data=b"schema")
    channels = [writer.register_channel(topic=f"/t{i}", message_encoding="protobuf", schema_id=schema)
                for i in range(3)]
    writer.add_metadata("m", {"k": "v"})
    for i in range(400):
        data = rng.bytes(int(rng.integers(0, 3000)))
        ts = int(rng.integers(0, 10**12)) if i % 7 == 0 else 10**9 + 1000 * i
        writer.add_message(channel_id=channels[i % 3], log_time=ts, data=data, publish_time=ts + 1,
                           sequence=(i * 2654435761) % 2**32)
        if i == 200:
            writer.add_metadata("middle", {"a": "b"})
    writer.finish()
    return out.getvalue()


@pytest.mark.parametrize("chunk_size", [1 << 10, 1 << 14, 4 << 20])
def test_same_bytes_as_mcap(chunk_size: int) -> None:
    ours = _write(Writer, chunk_size)
    assert ours == _write(McapWriter, chunk_size)
    assert len(ours) > 10_000


def test_same_bytes_without_chunks() -> None:
    assert _write(Writer, 1 << 14, chunking=False) == _write(McapWriter, 1 << 14, chunking=False)
