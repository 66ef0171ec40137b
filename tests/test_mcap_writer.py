"""drivelog's MCAP writer against the ``mcap`` library's reader: every record, index and count where the spec says."""

from __future__ import annotations

import io
import struct

import pytest
import zstandard
from mcap.reader import make_reader
from mcap.records import Chunk, ChunkIndex, MessageIndex, Statistics
from mcap.stream_reader import StreamReader

from drivelog.store.mcap_writer import FastWriter


def _write(compression: str) -> tuple[bytes, list[tuple[int, int, bytes]]]:
    out = io.BytesIO()
    writer = FastWriter(out, chunk_size=4096, compression=compression)
    writer.start(profile="drivelog", library="test")
    schema = writer.register_schema("S", "protobuf", b"\x01")
    channels = [writer.register_channel(f"/c{i}", "protobuf", schema) for i in range(3)]
    sent = []
    for k in range(600):
        channel = channels[k % 3] if k % 7 else channels[0]
        payload = bytes([k % 251]) * (k % 40)
        log_time = 1_000 * (k // 3) + (5 if k % 11 == 0 else 0)  # not always increasing within a chunk
        writer.add_message(channel, log_time, payload, publish_time=k, sequence=k + 1)
        sent.append((channel, log_time, payload))
    writer.finish()
    return out.getvalue(), sent


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_message_indexes_point_at_each_chunks_messages(compression: str) -> None:
    data, sent = _write(compression)
    records = list(StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    indexes = [r for r in records if isinstance(r, MessageIndex)]
    assert len(chunks) > 3
    seen = []
    position = 0
    for chunk in chunks:  # the message indexes follow their chunk, one per channel in it
        raw = chunk.data if compression == "none" else zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size)
        channel_count = len({struct.unpack_from("<H", raw, o + 9)[0] for o in _offsets(raw)})
        for index in indexes[position:position + channel_count]:
            for log_time, offset in index.records:
                assert raw[offset] == 0x05
                channel_id, _seq, stored_time = struct.unpack_from("<HIQ", raw, offset + 9)
                assert (channel_id, stored_time) == (index.channel_id, log_time)
                seen.append((offset, chunk.message_start_time, index.channel_id, log_time))
        position += channel_count
    assert position == len(indexes) and len(seen) == len(sent)

    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None and isinstance(summary.statistics, Statistics)
    assert summary.statistics.message_count == len(sent)
    assert dict(summary.statistics.channel_message_counts) == {c: sum(1 for s in sent if s[0] == c)
                                                               for c in {s[0] for s in sent}}
    chunk_indexes: list[ChunkIndex] = summary.chunk_indexes
    for ci in chunk_indexes:  # each chunk index names where its message indexes start
        for channel_id, offset in ci.message_index_offsets.items():
            head = data[offset:offset + 11]
            assert head[0] == 0x07 and struct.unpack_from("<H", head, 9)[0] == channel_id
    got = [(m.channel_id, m.log_time, m.data) for _s, _c, m in reader.iter_messages(log_time_order=False)]
    assert got == sent
    ordered = [m.log_time for _s, _c, m in make_reader(io.BytesIO(data)).iter_messages(log_time_order=True)]
    assert ordered == sorted(s[1] for s in sent)  # the reader's time-ordered path reads the indexes


def _offsets(raw: bytes) -> list[int]:
    """Offsets of the message records in a decompressed chunk."""
    out, pos = [], 0
    while pos < len(raw):
        length = struct.unpack_from("<Q", raw, pos + 1)[0]
        if raw[pos] == 0x05:
            out.append(pos)
        pos += 9 + length
    return out


def test_message_index_records_parse_as_the_library_writes_them() -> None:
    """One message index, packed by the writer, equals the library's own serialisation of the same entries."""
    from mcap.data_stream import RecordBuilder

    data, _sent = _write("none")
    records = list(StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True).records)
    first = next(r for r in records if isinstance(r, MessageIndex))
    builder = RecordBuilder()
    MessageIndex(channel_id=first.channel_id, records=list(first.records)).write(builder)
    expected = builder.end()
    assert expected in data
