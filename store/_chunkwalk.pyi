"""Stub of ``drivelog.store._chunkwalk`` (store/_chunkwalk.cpp): the indexer's per-message work on a
decompressed MCAP chunk. Every argument is a buffer (bytes, a memoryview, a C-contiguous numpy array)."""

from typing_extensions import Buffer

def walk(records: Buffer, /) -> bytes | None:
    """int64 (channel id, start, end) per message record, or None (read the chunk in Python)."""

def cut_actors(records: Buffer, spans: Buffer, tags: Buffer, /) -> tuple[bytes, bytes]:
    """(int64 meta per payload: episode, step, time, count, tail, fast, same tail; the float32 columns)."""

def heads(records: Buffer, spans: Buffer, /) -> bytes:
    """int64 per payload: episode, step, time, body offset, read, body same as the previous payload's."""

def decode_ego(records: Buffer, spans: Buffer, kinds: Buffer, /) -> tuple[int, list[bytes | tuple[bytes, bytes]]]:
    """(payloads taken, one column per field: bytes, or (int32 offsets, data) for strings and float lists)."""
