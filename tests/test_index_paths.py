"""The indexer's two paths write the same parts: the compiled chunk walk (store/_chunkwalk.cpp) and pure Python.

Each test indexes the same file twice, with ``IndexConfig(compiled=True)`` and ``compiled=False``, and compares
every part: the Parquet bytes, and the tables read back with pyarrow's ``equals`` (floats compared by their
bits, so NaNs count as equal to themselves). The hand-made file mixes our encoder's payloads with protobuf's own
(another field order: every compiled fast path must hand those to Python), empty ticks, vehicles coming and
going, lights changing, NaNs and negative ints, a non-ASCII string, an unknown field, and uses small chunks and batches, so batches end inside chunks.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from drivelog.ingest.recorder import RunSummary
from drivelog.store import codec
from drivelog.store.home import Home
from drivelog.store.indexer import IndexConfig, index_runs
from drivelog.store.mcap_io import RunWriter, WriterConfig
from drivelog.store.mcap_scan import compiled

pytestmark = pytest.mark.skipif(compiled() is None, reason="drivelog.store._chunkwalk is not built")


def _bits(table: pa.Table) -> pa.Table:
    """``table`` with float columns viewed as integers of the same width (NaN == NaN, -0.0 != 0.0)."""
    columns = []
    for column in table.columns:
        kind, to = column.type, None
        if pa.types.is_float64(kind):
            to = pa.int64()
        elif pa.types.is_float32(kind):
            to = pa.int32()
        elif pa.types.is_list(kind) and pa.types.is_float32(kind.value_type):
            to = pa.list_(pa.int32())
        columns.append(pa.chunked_array([c.view(to) for c in column.chunks], to) if to else column)
    return pa.table(columns, names=table.column_names)


def _decoded(table: pa.Table) -> pa.Table:
    """``table`` with dictionary columns as plain strings."""
    columns = [c.cast(c.type.value_type) if pa.types.is_dictionary(c.type) else c for c in table.columns]
    return pa.table(columns, names=table.column_names)


def _parts(root: Path) -> dict[str, Path]:
    return {p.relative_to(root).as_posix(): p for p in (root / "tables").rglob("*.parquet")
            if "_catalog" not in p.parts}


def _index_both_ways(tmp_path: Path, path: Path, batch_ticks: int) -> dict[str, tuple[Path, Path]]:
    homes = {}
    for flag in (True, False):
        home = Home(tmp_path / f"compiled-{flag}")
        report = index_runs(home, [path], IndexConfig(compiled=flag, batch_ticks=batch_ticks))
        assert report.exit_code == 0, [r.message for r in report.results]
        homes[flag] = _parts(home.root)
    assert homes[True].keys() == homes[False].keys() and len(homes[True]) == 4
    return {rel: (homes[True][rel], homes[False][rel]) for rel in homes[True]}


def _assert_same_parts(parts: dict[str, tuple[Path, Path]]) -> dict[str, pa.Table]:
    tables = {}
    for rel, (fast, slow) in parts.items():
        ours, python = pq.read_table(fast), pq.read_table(slow)
        assert ours.schema.equals(python.schema, check_metadata=True), rel
        assert _bits(ours).equals(_bits(python)), rel
        assert fast.read_bytes() == slow.read_bytes(), rel
        tables[rel.split("/")[1]] = ours
    return tables


def test_a_recording_indexes_the_same_both_ways(tmp_path: Path, make_run) -> None:
    summary: RunSummary = make_run(episodes=2, max_steps=120, seed=5)
    tables = _assert_same_parts(_index_both_ways(tmp_path, summary.path, batch_ticks=37))
    assert tables["actors"].num_rows > 1000 and tables["ego"].num_rows == 240
    assert tables["tls"].num_rows > 0


def _generic(record: codec.Record) -> bytes:
    """The record serialized by protobuf itself (fields in number order: ids before the float columns)."""
    channel = codec.channel_of(record)
    values = {n: getattr(record, n) for n in codec.field_names(channel)}
    values = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in values.items()}
    return codec.message_class(channel)(**values).SerializeToString()


class _Later:
    """Collects a writer's calls per episode, to play them in another order (:func:`_write_odd_run`)."""

    def __init__(self, w: RunWriter) -> None:
        self.calls: dict[int, list[tuple[str, tuple[object, ...]]]] = {}
        self.episode = 0

    def __getattr__(self, name: str) -> object:
        return lambda *args: self.calls.setdefault(self.episode, []).append((name, args))


def _write_odd_run(path: Path, order: tuple[int, ...] = (0, 1)) -> None:
    """The hand-made run (module docstring); ``order``: the order its episodes are written in."""
    rng = np.random.default_rng(3)
    ids = [f"veh{i}" for i in range(30)]
    with RunWriter(path, WriterConfig(chunk_size=4096)) as writer:
        writer.add_metadata("drivelog.run", {"run_id": "odd", "scenario": "urban"})
        writer.write_record(codec.Event(0, 0, 0, "run_start", detail_json="{}"))
        w = _Later(writer)
        t = 0
        for episode in range(2):
            w.episode = episode
            w.write_record(codec.Event(episode, 0, t, "episode_start", detail_json=json.dumps({"seed": episode})))
            for step in range(60):
                t += 50_000_000
                if step % 9 == 4:
                    ids = ids[3:] + [f"new{episode}-{step}-{k}" for k in range(2)]
                tick_ids = [] if step == 20 else ids
                cols = [rng.normal(size=len(tick_ids)).astype(np.float32) for _ in range(7)]
                if step == 11:
                    cols[2][:] = np.nan
                ego = codec.Ego(episode, step, t, x_m=step * 1.5, speed_mps=0.0 if step == 7 else 3.0,
                                action=-1 if step % 4 else 2, policy_version=-1 if step < 5 else step,
                                leader_id="" if step % 3 else f"veh{step}", lane_id="É0_0" if step == 33 else "E0_0",
                                behaviour_logprob=math.nan if step % 2 else -0.5,
                                obs=list(rng.normal(size=0 if step == 30 else 6)), collision=step == 50)
                actors = codec.Actors(episode, step, t, list(tick_ids), *cols)
                lights = ["GrGr" if (step // 13) % 2 else "rGrG", "yy"]
                tls = codec.Tls(episode, step, t, ["J1", "J2"], lights, np.array([1.0, 2.0], np.float32),
                                np.array([3.0, 4.0], np.float32))
                for k, record in enumerate((ego, actors, tls)):
                    if (step + k) % 7 == 3:  # another encoder's bytes, now and then on each channel
                        w.write(codec.channel_of(record), t, _generic(record))
                    elif step == 40:  # an unknown field (number 99), which every reader skips
                        w.write(codec.channel_of(record), t, codec.encode(record) + b"\x98\x06\x01")
                    else:
                        w.write_record(record)
            w.write_record(codec.Event(episode, 59, t, "episode_end", outcome="timeout", detail_json="{}"))
        for episode in order:
            for name, args in w.calls[episode]:
                getattr(writer, name)(*args)
        writer.write_record(codec.Event(1, 59, t, "run_end", detail_json="{}"))


@pytest.mark.parametrize("batch_ticks", [1, 16])
def test_odd_payloads_index_the_same_both_ways(tmp_path: Path, batch_ticks: int) -> None:
    path = tmp_path / "odd.mcap"
    _write_odd_run(path)
    tables = _assert_same_parts(_index_both_ways(tmp_path, path, batch_ticks=batch_ticks))
    assert tables["ego"].num_rows == 120
    assert tables["ego"].column("obs").to_pylist()[30] == []
    assert sum(len(v) == 0 for v in tables["ego"].column("leader_id").to_pylist()) > 0
    assert tables["ego"].column("lane_id").to_pylist()[33] == "É0_0"


def test_episodes_written_out_of_order_index_as_in_order(tmp_path: Path) -> None:
    """The parts are in (episode, step) order whatever order the file holds the ticks in: the order check (made
    on whole ticks for actors and lights) finds the second episode first and the parts are rewritten sorted."""
    _write_odd_run(tmp_path / "in-order.mcap")
    _write_odd_run(tmp_path / "reversed.mcap", order=(1, 0))
    tables = {}
    for name in ("in-order", "reversed"):
        parts = _index_both_ways(tmp_path / name, tmp_path / f"{name}.mcap", batch_ticks=16)
        tables[name] = {rel.split("/")[1]: pq.read_table(fast) for rel, (fast, _slow) in parts.items()}
        for rel, (fast, slow) in parts.items():
            assert _bits(pq.read_table(fast)).equals(_bits(pq.read_table(slow))), rel
    for channel in ("ego", "actors", "tls"):  # ids: the same strings, in dictionaries of another order
        reversed_, in_order = (_bits(_decoded(tables[name][channel])) for name in ("reversed", "in-order"))
        assert reversed_.equals(in_order), channel
    events = [tables[name]["events"].to_pylist() for name in ("reversed", "in-order")]
    assert [e["sim_time_ns"] for e in events[0]] == sorted(e["sim_time_ns"] for e in events[0])
    # episode 0's end and episode 1's start share a sim time: among equal times the file's order stays
    assert sorted(events[0], key=repr) == sorted(events[1], key=repr)
    steps = tables["reversed"]["actors"].select(["episode", "step"]).to_pylist()
    assert steps == sorted(steps, key=lambda r: (r["episode"], r["step"])) and steps[0]["episode"] == 0


def test_a_hostile_float_length_is_handed_to_python_not_read_out_of_bounds() -> None:
    """An actors payload whose first float field claims ~2^63 bytes: 7 x the field stride wraps around 64 bits
    to a few dozen bytes, which once passed the bounds check (a read far outside the chunk). It must be
    refused by the compiled cut (the Python path then raises FormatError for it), never read."""
    from drivelog.store.actor_columns import ActorColumns
    from drivelog.store.wire import varint_bytes

    walk = compiled()
    assert walk is not None
    tags = bytes(ActorColumns("r")._tags)
    count = (3 * 2**62 + 2) // 7  # 28 x count = 3 x 2^64 + 8: the stride check wraps to 15 + 7 x 9 bytes
    payload = bytes([tags[0]]) + varint_bytes(4 * count) + bytes(200)
    spans = np.array([0, len(payload)], dtype=np.int64).tobytes()
    meta, floats = walk.cut_actors(payload, spans, tags)
    assert np.frombuffer(meta, dtype=np.int64)[5] == 0 and floats == b""  # not taken
