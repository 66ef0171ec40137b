"""Payloads -> Arrow record batches, a channel at a time, without per-vehicle Python work.

The indexer's decoders work on whole batches and read the protobuf wire format of ``docs/telemetry.md``
directly where it pays (:mod:`~drivelog.store.wire`), several times faster than building one
:mod:`~drivelog.store.codec` record per message:

- ``ego``: protobuf's C parser and one ``attrgetter`` per tick, columns transposed per batch; the
  observation vector sliced out of the payload as packed float32;
- ``actors`` (:mod:`~drivelog.store.actor_columns`): the packed float32 columns cut out of the payloads
  with numpy; the id strings parsed only when they differ from the previous tick's (vehicles come and go
  far less often than every tick); ``episode``/``step``/``sim_time_ns`` ``np.repeat``-ed;
- ``tls``: a tick whose lights are byte-identical to the previous tick's reuses its columns;
- ``events``: a few per episode, decoded with :func:`codec.decode`.

Anything unexpected (another encoder's field order, packed fields split in pieces) falls back to
:func:`codec.decode` for that message, so the result is the same for every valid payload.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np
import pyarrow as pa

from drivelog.errors import FormatError
from drivelog.store import codec
from drivelog.store.actor_columns import ActorColumns, StringDictionary
from drivelog.store.channels import Channel
from drivelog.store.tables import CHANNEL_SCHEMAS, constant_strings, tick_keys
from drivelog.store.wire import FLOAT, HeaderCache, message_class, varint_bytes


class EgoColumns:
    """Accumulates ``ego`` payloads; :meth:`take` returns them as one record batch.

    Each payload goes through protobuf's C parser and one ``attrgetter`` call (all fields at once), so a tick
    costs a few microseconds of Python; the columns are built per batch. The observation vector is sliced out
    of the payload as packed float32 bytes (found by its tag and length, checked against the parsed values),
    since converting 39 floats per tick through Python objects would cost more than the rest of the tick.
    """

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.schema = CHANNEL_SCHEMAS[Channel.EGO]
        names = codec.field_names(Channel.EGO)
        if names != self.schema.names[1:]:
            raise FormatError("ego schema of the store does not match the telemetry schema")
        self._types = [self.schema.field(n).type for n in names]
        self._parse = message_class(Channel.EGO).FromString
        self._fields = operator.attrgetter(*names)
        self._obs = names.index("obs")
        self._obs_tag = varint_bytes((self._obs + 1) << 3 | 2)  # field number = position + 1
        self._markers: dict[int, bytes] = {}
        self._rows: list[tuple[Any, ...]] = []
        self._obs_bytes: list[Any] = []
        self._blocks: list[_RawBlock | list[pa.Array]] = []
        """Columns of ticks taken before those in ``_rows`` (by :meth:`add_chunk`), a block of ticks each."""
        self._kinds = bytes(_EGO_KINDS[kind] for _name, kind in codec.field_kinds(Channel.EGO))

    def __len__(self) -> int:
        return len(self._rows) + sum(b.rows if isinstance(b, _RawBlock) else len(b[0]) for b in self._blocks)

    def add(self, data: bytes) -> None:
        try:
            row = self._fields(self._parse(data))
        except codec.DecodeError as exc:
            raise FormatError("ego: payload is not a valid drivelog.v1.Ego message") from exc
        self._rows.append(row)
        obs = row[self._obs]
        n = len(obs)
        if not n:
            self._obs_bytes.append(b"")
            return
        marker = self._markers.get(n) or self._markers.setdefault(n, self._obs_tag + varint_bytes(4 * n))
        begin = data.find(marker) + len(marker)
        end = begin + 4 * n
        if (begin >= len(marker) and end <= len(data) and FLOAT(data, begin)[0] == obs[0]
                and FLOAT(data, end - 4)[0] == obs[-1]):
            self._obs_bytes.append(memoryview(data)[begin:end])
        else:  # packed in pieces, NaNs, another layout: through Python floats
            self._obs_bytes.append(np.array(obs, dtype="<f4").tobytes())

    def add_chunk(self, records: bytes, spans: np.ndarray, decode: Callable[..., Any]) -> None:
        """:meth:`add` of every payload ``records[start:end]`` of ``spans`` (int64 (n, 2)), in order, with
        ``decode`` (``drivelog.store._chunkwalk.decode_ego``) decoding the payloads it takes into one block of
        raw columns; from the first one it does not take, :meth:`add` goes on."""
        spans = np.ascontiguousarray(spans, dtype=np.int64)
        taken, raw = decode(records, spans, self._kinds)
        if taken:
            self._block_from_rows()
            self._blocks.append(_RawBlock(taken, raw))
        for start, end in spans[taken:].tolist():
            self.add(records[start:end])

    def _row_columns(self) -> list[pa.Array]:
        columns = list(zip(*self._rows)) if self._rows else [()] * len(self._types)
        arrays = [_obs_column(self._obs_bytes) if pa.types.is_list(kind) else pa.array(values, kind)
                  for values, kind in zip(columns, self._types)]
        self._rows, self._obs_bytes = [], []
        return arrays

    def _block_from_rows(self) -> None:
        if self._rows:
            self._blocks.append(self._row_columns())

    def take(self) -> pa.RecordBatch:
        if self._blocks:
            self._block_from_rows()
            blocks, self._blocks = self._blocks, []
            if all(isinstance(b, _RawBlock) for b in blocks):
                columns = _merge_raw(blocks, self._types)  # type: ignore[arg-type]
            else:
                arrays = [b.arrays(self._types) if isinstance(b, _RawBlock) else b for b in blocks]
                columns = [pa.concat_arrays(list(c)) for c in zip(*arrays)]
        else:
            columns = self._row_columns()
        arrays = [constant_strings(self.run_id, len(columns[0]))] + columns
        return pa.RecordBatch.from_arrays(arrays, schema=self.schema)


@dataclass(frozen=True, slots=True)
class _RawBlock:
    """``decode_ego``'s output for ``rows`` ticks: per field, bytes (8 per row: float64 or int64; 1: bool) or
    (int32 offsets, data) for strings and float lists."""

    rows: int
    columns: list[Any]

    def arrays(self, types: list[pa.DataType]) -> list[pa.Array]:
        return _merge_raw([self], types)


def _merge_raw(blocks: list[_RawBlock], types: list[pa.DataType]) -> list[pa.Array]:
    """The store's columns from consecutive raw blocks (one Arrow array per field)."""
    rows = sum(b.rows for b in blocks)
    out = []
    for k, kind in enumerate(types):
        items = [b.columns[k] for b in blocks]
        if pa.types.is_string(kind) or pa.types.is_list(kind):
            offsets, data = _join_offsets(items)
            if pa.types.is_string(kind):
                out.append(pa.StringArray.from_buffers(rows, pa.py_buffer(offsets), pa.py_buffer(data)))
            else:
                out.append(pa.ListArray.from_arrays(pa.array(offsets),
                                                    pa.array(np.frombuffer(data, dtype="<f4"), pa.float32())))
            continue
        values = np.frombuffer(b"".join(items), dtype=_NUMPY_OF[kind])
        out.append(pa.array(values.astype(np.int32) if kind == pa.int32() else values, kind))
    return out


def _join_offsets(items: list[tuple[bytes, bytes]]) -> tuple[np.ndarray, bytes]:
    """One (offsets, data) from consecutive ones: each block's offsets shifted by the data before it."""
    pieces, base = [np.zeros(1, dtype=np.int32)], 0
    for offsets, _data in items:
        shifted = np.frombuffer(offsets, dtype=np.int32)[1:]
        pieces.append(shifted + np.int32(base) if base else shifted)
        base += int(shifted[-1]) if len(shifted) else 0
    return np.concatenate(pieces), b"".join(d for _o, d in items)


_EGO_KINDS = {"double": 1, "string": 2, "uint32": 3, "uint64": 4, "int32": 5, "int64": 6, "bool": 7,
              "repeated float": 8}
"""How ``decode_ego`` stores each protobuf kind (store/_chunkwalk.cpp's ``Kind``)."""
_NUMPY_OF = {pa.float64(): "<f8", pa.int32(): "<i8", pa.int64(): "<i8", pa.bool_(): "?"}


def _obs_column(pieces: list[Any]) -> pa.Array:
    """A list<float32> column from each tick's packed float32 bytes."""
    lengths = np.fromiter((len(p) // 4 for p in pieces), dtype=np.int32, count=len(pieces))
    offsets = np.zeros(len(pieces) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = np.frombuffer(b"".join(pieces), dtype="<f4")
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, pa.float32()))


class TlsColumns:
    """Accumulates ``tls`` payloads as segments of ticks whose lights are byte-identical (decoded once)."""

    channel = Channel.TLS

    def __init__(self, run_id: str, headers: HeaderCache | None = None) -> None:
        self.run_id = run_id
        self.schema = CHANNEL_SCHEMAS[Channel.TLS]
        self._headers = headers or HeaderCache()
        self._floats = codec.column_fields(Channel.TLS)
        self._strings = [f.name for f in self.schema
                         if f.name not in {"run_id", "episode", "step", "sim_time_ns", *self._floats}]
        self._dictionaries = {n: StringDictionary() for n in self._strings}
        self._last_body: bytes | None = None
        self._last: list[Any] = []
        self.taken_keys = np.zeros(0, np.int64)
        self._reset()

    def _reset(self) -> None:
        self._ticks: list[tuple[int, int, int]] = []
        self._segments: list[list[Any]] = []  # [count, strings, floats, ticks]

    def __len__(self) -> int:
        return len(self._ticks)

    def add(self, data: bytes) -> None:
        episode, step, time_ns, pos = self._headers.parse(data)
        body = data[pos:]
        if body == self._last_body and self._segments:
            self._segments[-1][3] += 1
        elif body == self._last_body:  # the first tick after take(): same lights as the last one
            self._segments.append([*self._last, 1])
        else:
            rec = codec.decode(Channel.TLS, data)
            assert isinstance(rec, codec.Tls)
            strings = {n: self._dictionaries[n].indices(list(getattr(rec, n))) for n in self._strings}
            floats = {n: np.ascontiguousarray(getattr(rec, n), dtype="<f4") for n in self._floats}
            count = len(rec.id)
            if any(len(v) != count for v in [*floats.values(), *strings.values()]):
                raise FormatError(f"tls: columns of unequal length at episode {rec.episode} step {rec.step}")
            same_header = (rec.episode, rec.step, rec.sim_time_ns) == (episode, step, time_ns)
            self._last_body = body if same_header else None  # header fields elsewhere: never reuse
            episode, step, time_ns = rec.episode, rec.step, rec.sim_time_ns
            self._last = [count, strings, floats]
            self._segments.append([*self._last, 1])
        self._ticks.append((episode, step, time_ns))

    def add_chunk(self, records: bytes, spans: np.ndarray, heads: Callable[..., Any]) -> None:
        """:meth:`add` of every payload ``records[start:end]`` of ``spans`` (int64 (n, 2)), in order, with
        ``heads`` (``drivelog.store._chunkwalk.heads``) finding the ticks whose lights are byte-identical to the
        tick before: those extend the segment :meth:`add` left (when it may be extended), the rest go through
        :meth:`add`."""
        spans = np.ascontiguousarray(spans, dtype=np.int64)
        meta = np.frombuffer(heads(records, spans), dtype=np.int64).reshape(-1, 6)
        changes = [*np.flatnonzero(meta[:, 5] == 0).tolist(), len(meta)]
        for first, stop in zip(changes[:-1], changes[1:]):
            start, end = spans[first].tolist()
            self.add(records[start:end])
            if stop == first + 1:
                continue
            if self._last_body is not None:  # add() left this tick's lights as the ones to reuse
                self._segments[-1][3] += stop - first - 1
                self._ticks += meta[first + 1:stop, :3].tolist()
            else:
                for start, end in spans[first + 1:stop].tolist():
                    self.add(records[start:end])

    def take(self) -> pa.RecordBatch:
        """The ticks added since the last call; :attr:`taken_keys` then holds their (episode << 32 | step) keys,
        one per tick with lights."""
        counts = np.repeat([s[0] for s in self._segments], [s[3] for s in self._segments]).astype(np.int64)
        header = np.array(self._ticks, dtype=np.int64).reshape(-1, 3)
        self.taken_keys = tick_keys(header[:, 0], header[:, 1])[counts > 0]
        arrays: dict[str, pa.Array] = {
            "run_id": constant_strings(self.run_id, int(counts.sum())),
            "episode": pa.array(np.repeat(header[:, 0].astype(np.int32), counts)),
            "step": pa.array(np.repeat(header[:, 1].astype(np.int32), counts)),
            "sim_time_ns": pa.array(np.repeat(header[:, 2], counts)),
        }
        for name in self._strings:
            tiles = [np.tile(s[1][name], s[3]) for s in self._segments]
            indices = np.concatenate(tiles) if tiles else np.zeros(0, np.int32)
            arrays[name] = self._dictionaries[name].column(indices)
        for name in self._floats:
            tiles = [np.tile(s[2][name], s[3]) for s in self._segments]
            arrays[name] = pa.array(np.concatenate(tiles) if tiles else np.zeros(0, np.float32), pa.float32())
        self._reset()
        return pa.RecordBatch.from_arrays([arrays[f.name] for f in self.schema], schema=self.schema)


class EventColumns:
    """Accumulates ``events`` payloads (decoded one by one: there are a few per episode)."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.schema = CHANNEL_SCHEMAS[Channel.EVENTS]
        self.records: list[codec.Event] = []
        self._start = 0

    def __len__(self) -> int:
        return len(self.records) - self._start

    def add(self, data: bytes) -> codec.Event:
        event = codec.decode(Channel.EVENTS, data)
        assert isinstance(event, codec.Event)
        self.records.append(event)
        return event

    def take(self) -> pa.RecordBatch:
        batch = self.records[self._start:]
        self._start = len(self.records)
        columns = {name: [getattr(e, name) for e in batch] for name in self.schema.names[1:]}
        return pa.RecordBatch.from_arrays(
            [constant_strings(self.run_id, len(batch))]
            + [pa.array(columns[f.name], f.type) for f in list(self.schema)[1:]], schema=self.schema)


Columns: TypeAlias = "EgoColumns | ActorColumns | TlsColumns | EventColumns"


def make_columns(channel: Channel, run_id: str, headers: HeaderCache | None = None) -> Columns:
    """The accumulator of one channel of one run."""
    if channel is Channel.EGO:
        return EgoColumns(run_id)
    if channel is Channel.ACTORS:
        return ActorColumns(run_id, headers)
    if channel is Channel.TLS:
        return TlsColumns(run_id, headers)
    return EventColumns(run_id)


def column_set(run_id: str) -> dict[Channel, Columns]:
    """One accumulator per channel of a run, sharing a :class:`HeaderCache`."""
    headers = HeaderCache()
    return {channel: make_columns(channel, run_id, headers) for channel in Channel}
