"""``actors`` payloads -> Arrow record batches: per-tick work independent of the number of vehicles."""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from drivelog.errors import FormatError
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.tables import CHANNEL_SCHEMAS, constant_strings, tick_keys
from drivelog.store.wire import HeaderCache, message_class, varint, varint_bytes


class _Layout:
    """Our encoder's float section for ``count`` actors: 7 × (tag, varint(4 × count), 4 × count bytes)."""

    def __init__(self, tags: list[int], count: int) -> None:
        length = varint_bytes(4 * count)
        self.prefix = len(length) + 1
        self.stride = self.prefix + 4 * count
        self.size = self.stride * len(tags) if count else 0
        self.check = struct.Struct("<" + "".join(f"{self.prefix}s{4 * count}x" for _ in tags))
        self.expected = tuple(bytes([tag]) + length for tag in tags)


_Cut = Callable[[bytes, np.ndarray, bytes], tuple[bytes, bytes]]
"""``drivelog.store._chunkwalk.cut_actors``: (records, int64 spans, the 7 float tags) -> (int64 meta per
payload: episode, step, sim_time_ns, count, tail offset, taken, tail same as the previous one's; the float32
columns of the payloads taken, one after the other)."""


@dataclass(frozen=True, slots=True)
class _Block:
    """Consecutive ticks, decoded: header (ticks, 3), actor counts, the float columns and the id indices."""

    header: np.ndarray
    counts: np.ndarray
    floats: list[np.ndarray]
    ids: np.ndarray


class StringDictionary:
    """A per-run dictionary of strings (vehicle ids, light ids and states): columns of indices into it are
    cheap to build, and Parquet writes them without hashing every value again."""

    def __init__(self) -> None:
        self._index: dict[str, int] = {}
        self.values: list[str] = []

    def indices(self, texts: list[str]) -> np.ndarray:
        """Indices of ``texts`` (new ones appended in sorted order, so the output is deterministic)."""
        for new in sorted(set(texts).difference(self._index)):
            self._index[new] = len(self.values)
            self.values.append(new)
        return np.fromiter(map(self._index.__getitem__, texts), dtype=np.int32, count=len(texts))

    def column(self, indices: np.ndarray) -> pa.Array:
        values = pa.array(self.values, pa.string())
        return pa.DictionaryArray.from_arrays(pa.array(indices, pa.int32()), values)


class ActorColumns:
    """Accumulates ``actors`` payloads; :meth:`take` returns them as one record batch.

    Per tick: the header, one ``struct`` call that checks the float section has our encoder's layout for the
    tick's actor count, a comparison of the id list with the previous tick's, and one slice. In :meth:`take`
    the sections of ticks with the same actor count are stacked into a 2-D byte array and each float column
    is cut out of it at once. Ids become indices into a per-run dictionary (the id list of a tick is mapped
    only when it changed; Parquet then writes the dictionary as it is). A payload in any other layout is
    decoded with :func:`codec.decode` and laid out like ours, so every tick takes the same path.
    """

    channel = Channel.ACTORS

    def __init__(self, run_id: str, headers: HeaderCache | None = None) -> None:
        self.run_id = run_id
        self._headers = headers or HeaderCache()
        self.schema = CHANNEL_SCHEMAS[Channel.ACTORS]
        self._floats = codec.column_fields(Channel.ACTORS)
        numbers = {n: i for i, n in enumerate(codec.field_names(Channel.ACTORS), start=1)}
        self._tags = [numbers[n] << 3 | 2 for n in self._floats]
        self._tag_bytes = bytes(self._tags)
        self._ids_class = message_class(Channel.ACTORS)
        self._layouts: dict[int, _Layout] = {}
        self._ids = StringDictionary()
        self._last_tail: bytes | None = None
        self._last_ids = np.zeros(0, dtype=np.int32)
        self.taken_keys = np.zeros(0, np.int64)
        self._reset()

    def _reset(self) -> None:
        self._ticks: list[tuple[int, int, int]] = []
        self._counts: list[int] = []
        self._sections: list[Any] = []
        self._id_indices: list[np.ndarray] = []
        self._blocks: list[_Block] = []
        """Ticks taken before the ones in the lists above, a block of consecutive ticks each."""

    def __len__(self) -> int:
        return len(self._counts) + sum(len(b.counts) for b in self._blocks)

    def _layout(self, count: int) -> _Layout:
        layout = self._layouts.get(count)
        if layout is None:
            layout = self._layouts[count] = _Layout(self._tags, count)
        return layout

    def add(self, data: bytes) -> None:
        episode, step, time_ns, pos = self._headers.parse(data)
        count = 0
        if pos + 2 < len(data) and data[pos] == self._tags[0]:
            length = data[pos + 1]
            if length >= 0x80:
                low = data[pos + 2]
                length = (length & 0x7F) | low << 7 if low < 0x80 else varint(data, pos + 1)[0]
            count = length // 4
        layout = self._layout(count)
        try:
            if count and layout.check.unpack_from(data, pos) != layout.expected:
                return self._add_slow(data)
        except struct.error:
            return self._add_slow(data)
        end = pos + layout.size
        tail = data[end:]
        if tail != self._last_tail and not self._parse_ids(tail, count):
            return self._add_slow(data)
        if len(self._last_ids) != count:
            return self._add_slow(data)
        self._ticks.append((episode, step, time_ns))
        self._counts.append(count)
        self._sections.append(memoryview(data)[pos:end])
        self._id_indices.append(self._last_ids)

    def _parse_ids(self, tail: bytes, count: int) -> bool:
        """Cache the id list of ``tail`` if it holds nothing but ``count`` ids (our encoder's layout)."""
        try:
            msg = self._ids_class.FromString(tail)
        except codec.DecodeError:  # not an id list
            return False
        fields = msg.ListFields()
        if (fields and (len(fields) != 1 or fields[0][0].name != "id")) or len(msg.id) != count:
            return False
        self._last_tail, self._last_ids = tail, self._ids.indices(list(msg.id))
        return True

    def _add_slow(self, data: bytes) -> None:
        rec = codec.decode(Channel.ACTORS, data)
        assert isinstance(rec, codec.Actors)
        count = len(rec.id)
        columns = [np.ascontiguousarray(getattr(rec, n), dtype="<f4") for n in self._floats]
        if any(len(c) != count for c in columns):
            raise FormatError(f"actors: columns of unequal length at episode {rec.episode} step {rec.step}")
        expected = self._layout(count).expected if count else ()
        self._ticks.append((rec.episode, rec.step, rec.sim_time_ns))
        self._counts.append(count)
        self._sections.append(b"".join(p for e, c in zip(expected, columns) for p in (e, c.tobytes())))
        self._id_indices.append(self._ids.indices(list(rec.id)))

    def add_chunk(self, records: bytes, spans: np.ndarray, cut: _Cut) -> None:
        """:meth:`add` of every payload ``records[start:end]`` of ``spans`` (int64 (n, 2)), in order, with
        ``cut`` (``drivelog.store._chunkwalk.cut_actors``) doing the per-tick work: the ticks it takes become
        one block; from the first tick it does not take (or whose ids do not fit), :meth:`add` goes on."""
        spans = np.ascontiguousarray(spans, dtype=np.int64)
        raw_meta, raw_floats = cut(records, spans, self._tag_bytes)
        meta = np.frombuffer(raw_meta, dtype=np.int64).reshape(-1, 7)
        n = len(meta)
        taken = n if bool(meta[:, 5].all()) else int(np.argmin(meta[:, 5]))
        counts = meta[:taken, 3]
        segments: list[tuple[int, np.ndarray]] = []  # (first tick, ids) of each run of equal id tails
        changed = np.flatnonzero(meta[:taken, 6] == 0)
        bounds = [*changed.tolist(), taken]
        for k, first in enumerate(bounds[:-1]):
            count = int(counts[first])
            tail = records[spans[first, 0] + meta[first, 4]:spans[first, 1]]
            if tail != self._last_tail and not self._parse_ids(tail, count):
                taken = first
                break
            ids = self._last_ids
            wrong = np.flatnonzero(counts[first:bounds[k + 1]] != len(ids))
            if len(wrong):
                taken = first + int(wrong[0])
                if taken > first:
                    segments.append((first, ids))
                break
            segments.append((first, ids))
        if taken:
            self._block_from_lists()
            total = int(counts[:taken].sum())
            floats = np.frombuffer(raw_floats, dtype="<f4").reshape(len(self._floats), -1)[:, :total]
            lengths = np.diff([s[0] for s in segments] + [taken])
            indices = [np.broadcast_to(ids, (int(m), len(ids))).reshape(-1) for (_, ids), m in zip(segments, lengths)]
            self._blocks.append(_Block(meta[:taken, :3], counts[:taken].copy(), list(floats),
                                       np.concatenate(indices) if indices else np.zeros(0, np.int32)))
        for start, end in spans[taken:].tolist():
            self.add(records[start:end])

    def _block_from_lists(self) -> None:
        """Move the ticks :meth:`add` appended into a block (so a block that follows keeps tick order)."""
        if not self._counts:
            return
        counts = np.array(self._counts, dtype=np.int64)
        header = np.array(self._ticks, dtype=np.int64).reshape(-1, 3)
        indices = np.concatenate(self._id_indices) if self._id_indices else np.zeros(0, dtype=np.int32)
        floats = self._float_columns(counts, int(counts.sum()))
        blocks = self._blocks
        self._reset()
        self._blocks = blocks + [_Block(header, counts, floats, indices)]

    def take(self) -> pa.RecordBatch:
        if self._blocks:
            self._block_from_lists()
            blocks = self._blocks
            counts = np.concatenate([b.counts for b in blocks])
            header = np.concatenate([b.header for b in blocks])
            indices = np.concatenate([b.ids for b in blocks])
            floats = [np.concatenate([b.floats[k] for b in blocks]) for k in range(len(self._floats))]
            return self._batch(counts, header, indices, floats)
        counts = np.array(self._counts, dtype=np.int64)
        header = np.array(self._ticks, dtype=np.int64).reshape(-1, 3)
        indices = np.concatenate(self._id_indices) if self._id_indices else np.zeros(0, dtype=np.int32)
        return self._batch(counts, header, indices, self._float_columns(counts, int(counts.sum())))

    def _batch(self, counts: np.ndarray, header: np.ndarray, indices: np.ndarray,
               floats: list[np.ndarray]) -> pa.RecordBatch:
        """The batch of the ticks taken; :attr:`taken_keys` holds their (episode << 32 | step) keys, one per
        tick with actors (``PartWriter.write`` checks the order on them)."""
        self.taken_keys = tick_keys(header[:, 0], header[:, 1])[counts > 0]
        total = int(counts.sum())
        arrays: dict[str, pa.Array] = {
            "run_id": constant_strings(self.run_id, total),
            "episode": pa.array(np.repeat(header[:, 0].astype(np.int32), counts)),
            "step": pa.array(np.repeat(header[:, 1].astype(np.int32), counts)),
            "sim_time_ns": pa.array(np.repeat(header[:, 2], counts)),
            "id": self._ids.column(indices),
        }
        for name, column in zip(self._floats, floats):
            arrays[name] = pa.array(column, pa.float32())
        self._reset()
        return pa.RecordBatch.from_arrays([arrays[f.name] for f in self.schema], schema=self.schema)

    def _float_columns(self, counts: np.ndarray, total: int) -> list[np.ndarray]:
        """Each float column in tick order, cut from the sections grouped by actor count."""
        grouped: list[list[np.ndarray]] = [[] for _ in self._floats]
        order: list[np.ndarray] = []
        for count in np.unique(counts[counts > 0]):
            ticks = np.flatnonzero(counts == count)
            layout = self._layout(int(count))
            block = np.frombuffer(b"".join([self._sections[i] for i in ticks]), dtype=np.uint8)
            block = block.reshape(len(ticks), layout.size)
            for k in range(len(self._floats)):
                start = k * layout.stride + layout.prefix
                grouped[k].append(np.ascontiguousarray(block[:, start:start + 4 * count]).view("<f4").ravel())
            order.append(ticks)
        if not order:
            return [np.zeros(0, dtype=np.float32) for _ in self._floats]
        # Rows are grouped by count; put them back in tick order with one gather.
        tick_order = np.concatenate(order)
        start_grouped = np.zeros(len(counts), dtype=np.int64)
        start_grouped[tick_order] = np.concatenate([[0], np.cumsum(counts[tick_order])[:-1]])
        first_row = np.concatenate([[0], np.cumsum(counts)[:-1]])
        perm = np.repeat(start_grouped - first_row, counts) + np.arange(total, dtype=np.int64)
        return [np.concatenate(parts)[perm] for parts in grouped]
