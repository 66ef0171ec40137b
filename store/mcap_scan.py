"""A fast sequential scan of an MCAP file's messages, in file order, for the indexer.

The ``mcap`` library's reader spends ~10–20 µs of Python per message (record objects, index bookkeeping,
log-time ordering), more than the indexer spends decoding a tick into columns. The indexer does not need
log-time order (it checks the (episode, step) order of every part and sorts when needed) nor record
objects, so this module walks the records itself: chunk records are decompressed (zstd, lz4 or none), their
CRC checked, and their message records sliced with one ``struct.unpack_from`` each. Everything else (the
summary, metadata, truncated files) stays with :mod:`drivelog.store.mcap_io`; a file is scanned here only
after :class:`~drivelog.store.mcap_io.RunFile` has opened it. The record layout is MCAP's published
specification (https://mcap.dev/spec), which the ``mcap`` library writes and reads.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from drivelog.errors import FormatError

MAGIC = b"\x89MCAP0\r\n"
_OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END, _OP_FOOTER = 0x04, 0x05, 0x06, 0x0F, 0x02
_RECORD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQII")  # start, end time, uncompressed size and crc, compression name length
_U16, _U32 = struct.Struct("<H"), struct.Struct("<I")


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


def _chunk_messages(body: bytes, topics: dict[int, str]) -> Iterator[tuple[str, int, bytes]]:
    _start, _end, size, crc, clen = _CHUNK.unpack_from(body, 0)
    compression = body[32:32 + clen].decode()
    pos = 32 + clen
    rlen = struct.unpack_from("<Q", body, pos)[0]
    records = _decompress(compression, body[pos + 8:pos + 8 + rlen], size)
    if len(records) != size or (crc and zlib.crc32(records) != crc):
        raise FormatError("a chunk's CRC or size does not match its records")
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
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise FormatError(f"{path} is not an MCAP file")
        try:
            yield from _scan(f, topics)
        except (struct.error, KeyError, UnicodeDecodeError, zlib.error) as exc:
            raise FormatError(f"{path} is corrupt: {type(exc).__name__}: {exc}") from exc
        except Exception as exc:  # zstandard.ZstdError / lz4 RuntimeError (imported lazily)
            if isinstance(exc, FormatError):
                raise
            raise FormatError(f"{path} is corrupt: {exc}") from exc


def _scan(f: BinaryIO, topics: dict[int, str]) -> Iterator[tuple[str, int, bytes]]:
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
        if opcode == _OP_CHUNK:
            yield from _chunk_messages(body, topics)
        elif opcode == _OP_CHANNEL:
            cid, topic = _channel_topic(body)
            topics[cid] = topic
        else:
            channel_id, _seq, log_time, _pub = _MESSAGE.unpack_from(body, 0)
            yield topics[channel_id], log_time, body[22:]
