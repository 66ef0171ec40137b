"""Payloads -> Arrow record batches, a channel at a time, without per-vehicle Python work.

The indexer's decoders read the protobuf wire format of ``docs/telemetry.md`` directly (it is
self-describing: every field says whether it is a varint, a double, or length-delimited), which is several
times faster than building one :mod:`~drivelog.store.codec` record per message:

- ``ego``: one row per tick, scanned field by field into a row list, then transposed into columns;
- ``actors``: the packed float32 columns are sliced out of each payload and concatenated once per batch
  (``np.frombuffer``); the id strings are parsed only when they differ from the previous tick's
  (vehicles come and go far less often than every tick); ``episode``/``step``/``sim_time_ns`` are
  ``np.repeat``-ed;
- ``tls``: a tick whose lights are byte-identical to the previous tick's reuses its columns;
- ``events``: a few per episode, decoded with :func:`codec.decode`.

Anything unexpected (another encoder's field order, packed fields split in pieces) falls back to
:func:`codec.decode` for that message, so the result is the same for every valid payload.
"""

from __future__ import annotations

import itertools
import operator
import struct
from typing import Any

import numpy as np
import pyarrow as pa

from drivelog.errors import FormatError
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.tables import CHANNEL_SCHEMAS, constant_strings

_HEADER_FIELDS = 3  # episode, step, sim_time_ns are field numbers 1..3 of every message


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7


def _header(data: bytes) -> tuple[int, int, int, int]:
    """(episode, step, sim_time_ns, position after them) from the leading varint fields 1..3."""
    values = [0, 0, 0]
    pos, end = 0, len(data)
    while pos < end:
        key = data[pos]
        if key & 7 or not 1 <= key >> 3 <= _HEADER_FIELDS:
            break
        pos += 1
        result = shift = 0
        while True:  # the varint, inline (a call per field would cost as much as the rest)
            byte = data[pos]
            pos += 1
            result |= (byte & 0x7F) << shift
            if byte < 0x80:
                break
            shift += 7
        values[(key >> 3) - 1] = result
    return values[0], values[1], values[2], pos


def _message_class(channel: Channel) -> Any:
    """The protobuf class :mod:`codec` generated for ``channel``.

    codec keeps protobuf to itself and offers one record per call; a batch decoder needs the C parser without
    the per-field Python wrapping, so we borrow its class here (the one place outside codec that touches it).
    """
    return codec._CLASSES[channel]


class EgoColumns:
    """Accumulates ``ego`` payloads; :meth:`take` returns them as one record batch.

    Each payload goes through protobuf's C parser and one ``attrgetter`` call (all fields at once), so a tick
    costs a few microseconds of Python; the columns are built per batch.
    """

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.schema = CHANNEL_SCHEMAS[Channel.EGO]
        names = codec.field_names(Channel.EGO)
        if names != self.schema.names[1:]:
            raise FormatError("ego schema of the store does not match the telemetry schema")
        self._types = [self.schema.field(n).type for n in names]
        self._parse = _message_class(Channel.EGO).FromString
        self._fields = operator.attrgetter(*names)
        self._rows: list[tuple[Any, ...]] = []

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, data: bytes) -> None:
        try:
            self._rows.append(self._fields(self._parse(data)))
        except codec.DecodeError as exc:
            raise FormatError("ego: payload is not a valid drivelog.v1.Ego message") from exc

    def take(self) -> pa.RecordBatch:
        columns = list(zip(*self._rows)) if self._rows else [()] * len(self._types)
        n = len(self._rows)
        self._rows = []
        arrays = [constant_strings(self.run_id, n)]
        arrays += [_column(values, kind) for values, kind in zip(columns, self._types)]
        return pa.RecordBatch.from_arrays(arrays, schema=self.schema)


def _column(values: tuple[Any, ...], kind: pa.DataType) -> pa.Array:
    if pa.types.is_list(kind):  # obs: repeated float containers
        lengths = np.fromiter((len(v) for v in values), dtype=np.int32, count=len(values))
        offsets = np.zeros(len(values) + 1, dtype=np.int32)
        np.cumsum(lengths, out=offsets[1:])
        flat = np.fromiter(itertools.chain.from_iterable(values), dtype=np.float32, count=int(offsets[-1]))
        return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, pa.float32()))
    return pa.array(values, kind)


class _TickColumns:
    """Shared bookkeeping of the per-tick column channels (actors, tls): header lists and counts."""

    channel: Channel

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.schema = CHANNEL_SCHEMAS[self.channel]
        self._floats = [n for n in codec.column_fields(self.channel)]
        self._numbers = {n: i for i, n in enumerate(codec.field_names(self.channel), start=1)}
        self._reset()

    def _reset(self) -> None:
        self._episode: list[int] = []
        self._step: list[int] = []
        self._time: list[int] = []
        self._counts: list[int] = []
        self._strings: dict[str, list[pa.Array]] = {}
        self._columns: dict[str, list[Any]] = {n: [] for n in self._floats}

    def __len__(self) -> int:
        return len(self._counts)

    def _append(self, header: tuple[int, int, int], count: int, strings: dict[str, pa.Array],
                floats: dict[str, Any]) -> None:
        self._episode.append(header[0])
        self._step.append(header[1])
        self._time.append(header[2])
        self._counts.append(count)
        for name, array in strings.items():
            self._strings.setdefault(name, []).append(array)
        for name in self._floats:
            self._columns[name].append(floats[name])

    def _slow(self, data: bytes) -> tuple[tuple[int, int, int], int, dict[str, pa.Array], dict[str, Any]]:
        rec = codec.decode(self.channel, data)
        strings = {f.name: pa.array(getattr(rec, f.name), pa.string()) for f in self.schema
                   if f.name not in ("run_id", "episode", "step", "sim_time_ns") and f.name not in self._floats}
        floats = {n: np.ascontiguousarray(getattr(rec, n), dtype="<f4") for n in self._floats}
        count = len(next(iter(strings.values())))
        if any(len(v) != count for v in [*floats.values(), *strings.values()]):
            raise FormatError(f"{self.channel.value}: columns of unequal length at step {rec.step}")
        return (rec.episode, rec.step, rec.sim_time_ns), count, strings, floats

    def take(self) -> pa.RecordBatch:
        counts = np.array(self._counts, dtype=np.int64)
        total = int(counts.sum())
        arrays: dict[str, pa.Array] = {
            "run_id": constant_strings(self.run_id, total),
            "episode": pa.array(np.repeat(np.array(self._episode, dtype=np.int32), counts)),
            "step": pa.array(np.repeat(np.array(self._step, dtype=np.int32), counts)),
            "sim_time_ns": pa.array(np.repeat(np.array(self._time, dtype=np.int64), counts)),
        }
        for name in (f.name for f in self.schema):
            if name in self._columns:
                flat = np.frombuffer(b"".join(self._columns[name]), dtype="<f4")
                arrays[name] = pa.array(flat, pa.float32())
            elif name not in arrays:
                parts = self._strings.get(name, [])
                arrays[name] = pa.concat_arrays(parts) if parts else pa.array([], pa.string())
        self._reset()
        return pa.RecordBatch.from_arrays([arrays[f.name] for f in self.schema], schema=self.schema)


def _varint_bytes(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


class _Layout:
    """Our encoder's float section for ``count`` actors: 7 × (tag, varint(4 × count), 4 × count bytes)."""

    def __init__(self, tags: list[int], count: int) -> None:
        length = _varint_bytes(4 * count)
        self.prefix = len(length) + 1
        self.stride = self.prefix + 4 * count
        self.size = self.stride * len(tags) if count else 0
        self.check = struct.Struct("<" + "".join(f"{self.prefix}s{4 * count}x" for _ in tags))
        self.expected = tuple(bytes([tag]) + length for tag in tags)


class ActorColumns:
    """Accumulates ``actors`` payloads; :meth:`take` returns them as one record batch.

    Per tick: the header, one ``struct`` call that checks the float section has our encoder's layout for the
    tick's actor count, and a comparison of the id list with the previous tick's. The float columns are cut
    out of all ticks' sections at once in :meth:`take` (one numpy gather per column). A payload in any other
    layout is decoded with :func:`codec.decode` and re-laid out, so every tick takes the same path.
    """

    channel = Channel.ACTORS

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.schema = CHANNEL_SCHEMAS[Channel.ACTORS]
        self._floats = codec.column_fields(Channel.ACTORS)
        numbers = {n: i for i, n in enumerate(codec.field_names(Channel.ACTORS), start=1)}
        self._tags = [numbers[n] << 3 | 2 for n in self._floats]
        self._ids_class = _message_class(Channel.ACTORS)
        self._layouts: dict[int, _Layout] = {}
        self._empty = [b""] * len(self._floats)
        self._last_tail: bytes | None = None
        self._last_ids = pa.array([], pa.string())
        self._reset()

    def _reset(self) -> None:
        self._header: list[tuple[int, int, int]] = []
        self._counts: list[int] = []
        self._sections: list[list[Any]] = []
        self._ids: list[pa.Array] = []

    def __len__(self) -> int:
        return len(self._counts)

    def _layout(self, count: int) -> _Layout:
        layout = self._layouts.get(count)
        if layout is None:
            layout = self._layouts[count] = _Layout(self._tags, count)
        return layout

    def add(self, data: bytes) -> None:
        episode, step, time_ns, pos = _header(data)
        count = 0
        if pos + 1 < len(data) and data[pos] == self._tags[0]:
            length, _ = _varint(data, pos + 1)
            count = length // 4
        layout = self._layout(count)
        try:
            if count and layout.check.unpack_from(data, pos) != layout.expected:
                return self._add_slow(data)
        except struct.error:
            return self._add_slow(data)
        tail = data[pos + layout.size:]
        if tail != self._last_tail and not self._parse_ids(tail, count):
            return self._add_slow(data)
        if len(self._last_ids) != count:
            return self._add_slow(data)
        self._header.append((episode, step, time_ns))
        self._counts.append(count)
        view, base, size = memoryview(data), pos + layout.prefix, 4 * count
        self._sections.append([view[b:b + size] for b in range(base, base + layout.size, layout.stride)]
                              if count else self._empty)
        self._ids.append(self._last_ids)

    def _parse_ids(self, tail: bytes, count: int) -> bool:
        """Cache the id list of ``tail`` if it holds nothing but ``count`` ids (our encoder's layout)."""
        try:
            msg = self._ids_class.FromString(tail)
        except codec.DecodeError:  # not an id list
            return False
        fields = msg.ListFields()
        if (fields and (len(fields) != 1 or fields[0][0].name != "id")) or len(msg.id) != count:
            return False
        self._last_tail, self._last_ids = tail, pa.array(list(msg.id), pa.string())
        return True

    def _add_slow(self, data: bytes) -> None:
        rec = codec.decode(Channel.ACTORS, data)
        count = len(rec.id)
        columns = [np.ascontiguousarray(getattr(rec, n), dtype="<f4") for n in self._floats]
        if any(len(c) != count for c in columns):
            raise FormatError(f"actors: columns of unequal length at episode {rec.episode} step {rec.step}")
        section = [c.tobytes() for c in columns]
        self._header.append((rec.episode, rec.step, rec.sim_time_ns))
        self._counts.append(count)
        self._sections.append(section)
        self._ids.append(pa.array(rec.id, pa.string()))

    def take(self) -> pa.RecordBatch:
        counts = np.array(self._counts, dtype=np.int64)
        header = np.array(self._header, dtype=np.int64).reshape(-1, 3)
        total = int(counts.sum())
        arrays: dict[str, pa.Array] = {
            "run_id": constant_strings(self.run_id, total),
            "episode": pa.array(np.repeat(header[:, 0].astype(np.int32), counts)),
            "step": pa.array(np.repeat(header[:, 1].astype(np.int32), counts)),
            "sim_time_ns": pa.array(np.repeat(header[:, 2], counts)),
            "id": pa.concat_arrays(self._ids) if self._ids else pa.array([], pa.string()),
        }
        columns = zip(*self._sections) if self._sections else [()] * len(self._floats)
        for name, pieces in zip(self._floats, columns):
            arrays[name] = pa.array(np.frombuffer(b"".join(pieces), dtype="<f4"), pa.float32())
        self._reset()
        return pa.RecordBatch.from_arrays([arrays[f.name] for f in self.schema], schema=self.schema)


class TlsColumns(_TickColumns):
    """Accumulates ``tls`` payloads; a tick whose lights equal the previous tick's reuses its columns."""

    channel = Channel.TLS

    def __init__(self, run_id: str) -> None:
        super().__init__(run_id)
        self._last_body: bytes | None = None
        self._last: tuple[int, dict[str, pa.Array], dict[str, Any]] | None = None

    def add(self, data: bytes) -> None:
        episode, step, time_ns, pos = _header(data)
        body = data[pos:]
        if body != self._last_body or self._last is None:
            header, count, strings, floats = self._slow(data)
            if header != (episode, step, time_ns):  # header fields elsewhere: never reuse such a body
                self._append(header, count, strings, floats)
                self._last_body = None
                return
            self._last_body, self._last = body, (count, strings, floats)
        count, strings, floats = self._last
        self._append((episode, step, time_ns), count, strings, floats)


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


Columns = EgoColumns | ActorColumns | TlsColumns | EventColumns


def make_columns(channel: Channel, run_id: str) -> Columns:
    """The accumulator of one channel of one run."""
    kinds: dict[Channel, type[Columns]] = {Channel.EGO: EgoColumns, Channel.ACTORS: ActorColumns,
                                           Channel.TLS: TlsColumns, Channel.EVENTS: EventColumns}
    return kinds[channel](run_id)
