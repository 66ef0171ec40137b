"""A fast sequential scan of an MCAP file's messages, in file order, for the indexer.

The ``mcap`` library's reader spends ~10–20 µs of Python per message (record objects, index bookkeeping,
log-time ordering), more than the indexer spends decoding a tick into columns. The indexer does not need
log-time order (it checks the (episode, step) order of every part and sorts when needed) nor record
objects, so this module walks the records itself: chunk records are decompressed (zstd, lz4 or none), their
CRC checked, and their message records sliced with one ``struct.unpack_from`` each. Everything else (the
summary, metadata, truncated files) stays with :mod:`drivelog.store.mcap_io`; a file is scanned here only
after :class:`~drivelog.store.mcap_io.RunFile` has opened it. The record layout is MCAP's published
specification (https://mcap.dev/spec), which the ``mcap`` library writes and reads.

:func:`scan_chunks` gives the same messages a chunk at a time: each chunk's decompressed records with the
(channel id, start, end) of its messages, walked by the optional compiled ``drivelog.store._chunkwalk``
(store/_chunkwalk.cpp) when it is installed, so a batch decoder does no Python per message; without it, or for
a chunk it does not walk (channel records inside it, a damaged record), the messages come one by one from the
Python walk, as :func:`scan_messages` gives them.

:func:`crc_problems` checks every CRC the format has (each chunk's, each attachment's, the data section's and
the summary section's): the ``mcap`` reader checks only chunks and the data section, and only when it streams
the file, so ``drivelog doctor`` walks the records here.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from drivelog.errors import FormatError

MAGIC = b"\x89MCAP0\r\n"
_OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END, _OP_FOOTER = 0x04, 0x05, 0x06, 0x0F, 0x02
_OP_ATTACHMENT = 0x09
_RECORD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQII")  # start, end time, uncompressed size and crc, compression name length
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_FOOTER = struct.Struct("<BQQQI")  # opcode, record length, summary start, summary offset start, summary crc


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(data))
    raise FormatError(f"unsupported chunk compression {compression!r}")


def _channel_topic(body: bytes) -> tuple[int, str]:
    channel_id = _U16.unpack_from(body, 0)[0]
    length = _U32.unpack_from(body, 4)[0]  # after the schema id (u16)
    return channel_id, body[8:8 + length].decode()


def _chunk_records(body: bytes) -> bytes:
    """The decompressed records of a chunk record's body, their size and CRC checked."""
    _start, _end, size, crc, clen = _CHUNK.unpack_from(body, 0)
    compression = body[32:32 + clen].decode()
    pos = 32 + clen
    rlen = struct.unpack_from("<Q", body, pos)[0]
    records = _decompress(compression, body[pos + 8:pos + 8 + rlen], size)
    if len(records) != size or (crc and zlib.crc32(records) != crc):
        raise FormatError("a chunk's CRC or size does not match its records")
    return records


def _chunk_messages(body: bytes, topics: dict[int, str]) -> Iterator[tuple[str, int, bytes]]:
    yield from _record_messages(_chunk_records(body), topics)


def _record_messages(records: bytes, topics: dict[int, str]) -> Iterator[tuple[str, int, bytes]]:
    size = len(records)
    unpack, record = _MESSAGE.unpack_from, _RECORD.unpack_from
    pos = 0
    while pos < size:
        opcode, length = record(records, pos)
        start, pos = pos + 9, pos + 9 + length
        if opcode == _OP_MESSAGE:
            channel_id, _seq, log_time, _pub = unpack(records, start)
            yield topics[channel_id], log_time, records[start + 22:pos]
        elif opcode == _OP_CHANNEL:
            cid, topic = _channel_topic(records[start:pos])
            topics[cid] = topic
    if pos != size:
        raise FormatError("a record runs past the end of its chunk")


def scan_messages(path: Path) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time in integer nanoseconds, payload) of every message, in file order.

    Raises :class:`FormatError` for a damaged record; a file without its data end is the caller's to catch
    (open it with :class:`~drivelog.store.mcap_io.RunFile` first, which raises ``TruncatedError``).
    """
    yield from _guarded(path, lambda f: _scan(f, {}))


@dataclass(frozen=True, slots=True)
class ChunkSpans:
    """The messages of one decompressed chunk: ``records[spans[i, 0]:spans[i, 1]]`` is the payload of the
    i-th message (file order) and ``channel_ids[i]`` its channel; ``topics`` maps channel ids to topics."""

    records: bytes
    channel_ids: np.ndarray
    """int64, one per message."""
    spans: np.ndarray
    """int64 (messages, 2): start and end offset of each payload in ``records``."""
    topics: dict[int, str]


def compiled() -> Any | None:
    """The compiled ``drivelog.store._chunkwalk`` module (``walk``, ``cut_actors``, ``decode_ego``), or None when
    the extension is not installed."""
    try:
        from drivelog.store import _chunkwalk  # type: ignore[attr-defined]
    except ImportError:
        return None
    return _chunkwalk


def scan_chunks(path: Path, walk: Callable[[bytes], Any]) -> Iterator[ChunkSpans | tuple[str, int, bytes]]:
    """The messages of :func:`scan_messages`, in the same order: a :class:`ChunkSpans` per chunk that ``walk``
    (:func:`compiled`'s ``walk``) reads, else (topic, log time, payload) tuples."""
    yield from _guarded(path, lambda f: _scan(f, {}, walk))


def _guarded(path: Path, scan: Callable[[BinaryIO], Iterator[Any]]) -> Iterator[Any]:
    """``scan`` of the file after its magic, with damage reported as :class:`FormatError`."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise FormatError(f"{path} is not an MCAP file")
        try:
            yield from scan(f)
        except (struct.error, KeyError, UnicodeDecodeError, zlib.error) as exc:
            raise FormatError(f"{path} is corrupt: {type(exc).__name__}: {exc}") from exc
        except Exception as exc:  # zstandard.ZstdError / lz4 RuntimeError (imported lazily)
            if isinstance(exc, FormatError):
                raise
            raise FormatError(f"{path} is corrupt: {exc}") from exc


def _scan(f: BinaryIO, topics: dict[int, str], walk: Callable[[bytes], Any] | None = None) -> Iterator[Any]:
    while True:
        head = f.read(9)
        if len(head) < 9:
            raise FormatError("the data section ends without a data end record")
        opcode, length = _RECORD.unpack(head)
        if opcode in (_OP_DATA_END, _OP_FOOTER):
            return
        if opcode not in (_OP_CHUNK, _OP_CHANNEL, _OP_MESSAGE):
            f.seek(length, 1)  # attachments, metadata, indexes, schemas: not messages
            continue
        body = f.read(length)
        if len(body) < length:
            raise FormatError("a record runs past the end of the file")
        if opcode == _OP_CHUNK and walk is not None:
            records = _chunk_records(body)
            found = walk(records)
            if found is None:  # channel records inside, or damage: the Python walk reads (or rejects) it
                yield from _record_messages(records, topics)
                continue
            table = np.frombuffer(found, dtype=np.int64).reshape(-1, 3)
            yield ChunkSpans(records, table[:, 0], table[:, 1:], topics)
        elif opcode == _OP_CHUNK:
            yield from _chunk_messages(body, topics)
        elif opcode == _OP_CHANNEL:
            cid, topic = _channel_topic(body)
            topics[cid] = topic
        else:
            channel_id, _seq, log_time, _pub = _MESSAGE.unpack_from(body, 0)
            yield topics[channel_id], log_time, body[22:]


def crc_problems(path: Path) -> list[str]:
    """One line per CRC of ``path`` that does not match (a CRC stored as 0 means "not computed" and is skipped):
    each chunk's (of its decompressed records), each attachment's, the data section's and the summary
    section's. A file cut off before its data end gets one line saying so; the caller opens it first."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            return [f"{path} is not an MCAP file"]
        problems, data_ok = _data_section_crcs(f, size, zlib.crc32(magic))
        if data_ok:
            problems += _summary_crc(f, size)
    return problems


def _data_section_crcs(f: BinaryIO, size: int, crc: int) -> tuple[list[str], bool]:
    """The chunk, attachment and data section CRCs; ``crc`` is the running CRC of what was read. Returns the
    problems and whether the walk reached the data end record."""
    problems: list[str] = []
    chunks = 0
    while True:
        head = f.read(9)
        if len(head) < 9:
            return problems + ["the data section ends without a data end record"], False
        opcode, length = _RECORD.unpack(head)
        if length > size - f.tell():
            return problems + [f"a record (opcode {opcode:#04x}) runs past the end of the file"], False
        body = f.read(length)
        if opcode == _OP_DATA_END:
            stored = _U32.unpack_from(body, 0)[0] if length >= 4 else 0
            if stored and stored != crc:
                problems.append("the data section's CRC does not match its bytes")
            return problems, True
        crc = zlib.crc32(body, zlib.crc32(head, crc))
        if opcode == _OP_CHUNK:
            chunks += 1
            try:
                _chunk_records(body)
            except (FormatError, struct.error, zlib.error, ValueError, RuntimeError) as exc:
                problems.append(f"chunk {chunks}: {exc}")
            except Exception as exc:  # zstandard.ZstdError (imported lazily)
                problems.append(f"chunk {chunks} cannot be decompressed: {exc}")
        elif opcode == _OP_ATTACHMENT:
            problems += _attachment_crc(body)


def _attachment_crc(body: bytes) -> list[str]:
    try:
        name_len = _U32.unpack_from(body, 16)[0]  # after log time and create time
        name = body[20:20 + name_len].decode(errors="replace")
        stored = _U32.unpack_from(body, len(body) - 4)[0]
    except struct.error:
        return ["an attachment record is too short to hold its fields"]
    if stored and stored != zlib.crc32(memoryview(body)[:-4]):
        return [f"attachment {name!r}: its CRC does not match its bytes"]
    return []


def _summary_crc(f: BinaryIO, size: int) -> list[str]:
    """The footer's CRC, over the summary section and the footer's fields before it."""
    footer_at = size - len(MAGIC) - _FOOTER.size
    if footer_at < len(MAGIC):
        return ["the file has no footer"]
    f.seek(footer_at)
    footer = f.read(_FOOTER.size)
    opcode, _length, summary_start, _offsets, stored = _FOOTER.unpack(footer)
    if opcode != _OP_FOOTER or f.read(len(MAGIC)) != MAGIC:
        return ["the file has no footer"]
    start = summary_start or footer_at
    if not stored:
        return []
    if not len(MAGIC) <= start <= footer_at:
        return ["the footer's summary offset points outside the file"]
    f.seek(start)
    crc = zlib.crc32(f.read(footer_at - start))
    if zlib.crc32(footer[:-4], crc) != stored:
        return ["the summary section's CRC does not match its bytes (its indexes and statistics may be wrong)"]
    return []
