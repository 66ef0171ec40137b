"""A fast MCAP writer for drivelog's hot path, built on the ``mcap`` library's record classes.

The ``mcap`` library's ``Writer`` spends ~13 µs of Python per message; at 3–4 messages per 50 ms tick with
100+ vehicles that is a measurable share of a recording's cost. This writer packs Message records with one
``struct.pack`` into the open chunk and keeps each channel's message index as a ``uint64`` array of (log time,
offset) pairs, written as a MessageIndex record in the spec's layout in one pass (tests/test_mcap_writer.py
reads them back with the library); every other record (header, schemas, channels, chunks, attachments,
metadata, statistics, summary, footer) is written with the library's own record classes, so the file layout is
the library's. Schemas and channels are written in the data section at registration, outside chunks, so a
crashed file always names its channels.
"""

from __future__ import annotations

import struct
import sys
import zlib
from array import array
from collections import defaultdict
from typing import Protocol

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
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
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, byte length of the entries
_OP_MESSAGE, _OP_MESSAGE_INDEX = int(Opcode.MESSAGE), int(Opcode.MESSAGE_INDEX)
ZSTD_LEVEL = 1
"""zstd level of the chunks. On recorded telemetry (the index bench's first run, 102 chunks, 37.8 MB) level 1
compresses ~1.4x faster than zstandard's default 3 (490 vs 350 MB/s, CPU time) to the same size (9.99 vs
10.00 MB), and decompresses as fast (~800 MB/s): the recorder's writer spends ~26 us a tick compressing."""
assert sys.byteorder == "little", "message indexes are written as native uint64 arrays"


class Stream(Protocol):
    def write(self, data: bytes | bytearray | memoryview) -> int: ...

    def tell(self) -> int: ...


class FastWriter:
    """Chunked, indexed MCAP writer. ``compression`` is ``zstd``, ``lz4`` or ``none``."""

    def __init__(self, stream: Stream, *, chunk_size: int = 1 << 20, compression: str = "zstd") -> None:
        self._out = stream
        self._chunk_size = chunk_size
        self._compression = "" if compression == "none" else compression
        self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL) if compression == "zstd" else None
        self._chunk = bytearray()
        self._chunk_index: dict[int, array[int]] = {}
        self._chunk_start = self._chunk_end = -1
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._stats = Statistics(message_count=0, schema_count=0, channel_count=0, attachment_count=0,
                                 metadata_count=0, chunk_count=0, message_start_time=0, message_end_time=0,
                                 channel_message_counts=defaultdict(int))
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._data_crc = 0
        """CRC-32 of every byte written so far (the magic included): the data end record's data section CRC."""

    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._data_crc = zlib.crc32(data, self._data_crc)
        self._out.write(data)

    def _emit(self, *records: object) -> tuple[int, int]:
        """Write records outside chunks; returns (offset, length)."""
        builder = RecordBuilder()
        for record in records:
            record.write(builder)  # type: ignore[attr-defined]
        data = builder.end()
        offset = self._out.tell()
        self._write(data)
        return offset, len(data)

    def start(self, profile: str, library: str) -> None:
        self._write(MAGIC)
        self._emit(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._stats.schema_count += 1
        self._emit(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._stats.channel_count += 1
        self._emit(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        """Append one message (times in integer nanoseconds) to the open chunk."""
        chunk = self._chunk
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = array("Q")
        index.append(log_time)
        index.append(len(chunk))
        chunk += _MESSAGE_HEAD.pack(_OP_MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence,
                                    log_time, publish_time)
        chunk += data
        if self._chunk_start < 0 or log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        if len(chunk) >= self._chunk_size:
            self.flush()

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        self.flush()
        offset, length = self._emit(Metadata(name=name, metadata=values))
        self._stats.metadata_count += 1
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self.flush()
        offset, length = self._emit(Attachment(create_time=create_time, log_time=log_time, name=name,
                                               media_type=media_type, data=data))
        self._stats.attachment_count += 1
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=length, create_time=create_time, log_time=log_time, data_size=len(data),
            name=name, media_type=media_type))

    def _compress(self, raw: bytes) -> bytes:
        if self._zstd is not None:
            return self._zstd.compress(raw)
        if self._compression == "lz4":
            return lz4.frame.compress(raw)
        return raw

    def flush(self) -> None:
        """Finish the open chunk (if any): write it and its message indexes."""
        if not self._chunk:
            return
        raw = bytes(self._chunk)
        chunk = Chunk(message_start_time=self._chunk_start, message_end_time=self._chunk_end,
                      uncompressed_size=len(raw), uncompressed_crc=zlib.crc32(raw),
                      compression=self._compression, data=self._compress(raw))
        chunk_offset, chunk_length = self._emit(chunk)
        offsets: dict[int, int] = {}
        base = self._out.tell()
        parts: list[bytes] = []
        size = 0
        stats = self._stats
        for channel_id, entries in self._chunk_index.items():  # MessageIndex records, packed as the spec has them
            offsets[channel_id] = base + size
            pairs = entries.tobytes()  # (log time, offset in the chunk) pairs, uint64 little-endian
            parts += (_INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 2 + 4 + len(pairs), channel_id, len(pairs)), pairs)
            size += _INDEX_HEAD.size + len(pairs)
            stats.channel_message_counts[channel_id] += len(entries) // 2
            stats.message_count += len(entries) // 2
        index_data = b"".join(parts)
        self._write(index_data)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
            chunk_start_offset=chunk_offset, chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=len(index_data), compression=chunk.compression,
            compressed_size=len(chunk.data), uncompressed_size=len(raw)))
        if stats.chunk_count == 0 or chunk.message_start_time < stats.message_start_time:
            stats.message_start_time = chunk.message_start_time
        stats.message_end_time = max(stats.message_end_time, chunk.message_end_time)
        stats.chunk_count += 1
        self._chunk = bytearray()
        self._chunk_index = {}
        self._chunk_start = self._chunk_end = -1

    def finish(self) -> None:
        """Write the last chunk, the summary section (with offsets and CRC) and the footer."""
        self.flush()
        self._emit(DataEnd(data_section_crc=self._data_crc))
        summary_start = self._out.tell()
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []
        groups: list[tuple[Opcode, list[object]]] = [
            (Opcode.SCHEMA, list(self._schemas)), (Opcode.CHANNEL, list(self._channels)),
            (Opcode.STATISTICS, [self._stats]), (Opcode.CHUNK_INDEX, list(self._chunk_indexes)),
            (Opcode.ATTACHMENT_INDEX, list(self._attachment_indexes)),
            (Opcode.METADATA_INDEX, list(self._metadata_indexes)),
        ]
        for opcode, records in groups:
            if not records:
                continue
            start = builder.count
            for record in records:
                record.write(builder)  # type: ignore[attr-defined]
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=builder.count - start))
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._out.write(summary)
        self._emit(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc))
        self._out.write(MAGIC)
