"""Unit tests of the indexer's fast paths on hand-made records: columns decoding and the MCAP scan."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivelog.errors import FormatError
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.columns import make_columns
from drivelog.store.mcap_io import RunFile, RunWriter, WriterConfig
from drivelog.store.mcap_scan import scan_messages


def _actors(step: int, ids: list[str], seed: int) -> codec.Actors:
    rng = np.random.default_rng(seed)
    cols = [rng.normal(size=len(ids)).astype(np.float32) for _ in range(7)]
    return codec.Actors(1, step, 50_000_000 * step, list(ids), *cols)


def _generic(record: codec.Record) -> bytes:
    """The same record serialized by protobuf itself (fields in number order: ids before the floats)."""
    channel = codec.channel_of(record)
    cls = codec.message_class(channel)
    values = {n: getattr(record, n) for n in codec.field_names(channel)}
    values = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in values.items()}
    return cls(**values).SerializeToString()


def _expected(channel: Channel, records: list[codec.Record]) -> dict[str, list[object]]:
    out: dict[str, list[object]] = {}
    for rec in records:
        n = len(rec.id)
        for name in codec.field_names(channel):
            value = getattr(rec, name)
            out.setdefault(name, []).extend([value] * n if np.isscalar(value) else list(value))
    return out


@pytest.mark.parametrize("channel", [Channel.ACTORS, Channel.TLS])
def test_tick_columns_match_codec_for_any_encoder(channel: Channel) -> None:
    ids = [f"veh{i}" for i in range(40)]
    records: list[codec.Record] = []
    for step in range(12):
        if step in (3, 7):
            ids = ids[2:] + [f"new{step}"]  # vehicles leave and enter
        if step == 9:
            ids = []  # an empty tick (the ego vanished)
        if channel is Channel.ACTORS:
            records.append(_actors(step, ids, step))
        else:
            states = ["GrGr" if step < 5 else "rGrG"] * len(ids)
            xy = np.arange(len(ids), dtype=np.float32)
            records.append(codec.Tls(1, step, 50_000_000 * step, list(ids), states, xy, xy + 1))
    payloads = [codec.encode(r) if i % 3 else _generic(r) for i, r in enumerate(records)]  # mixed encoders
    cols = make_columns(channel, "r1")
    for p in payloads:
        cols.add(p)
    batch = cols.take().to_pydict()
    want = _expected(channel, records)
    assert set(batch["run_id"]) <= {"r1"} and len(batch["run_id"]) == len(want["id"])
    for name, values in want.items():
        if isinstance(values[0] if values else 0, float) or name in codec.column_fields(channel):
            assert np.array_equal(np.array(batch[name], np.float32), np.array(values, np.float32)), name
        else:
            assert batch[name] == values, name


def test_ego_columns_match_codec_including_negative_and_missing_fields() -> None:
    records = [codec.Ego(0, k, 50_000_000 * k, x_m=1.5 * k, speed_mps=0.0, action=-1 if k % 2 else 3,
                         policy_version=-1 if k < 2 else k, leader_id="" if k % 2 else "bg3",
                         obs=[float(k), -0.5], collision=k == 3, behaviour_logprob=math.nan if k else -1.25)
               for k in range(5)]
    cols = make_columns(Channel.EGO, "r1")
    for i, rec in enumerate(records):
        cols.add(codec.encode(rec) if i % 2 else _generic(rec))
    rows = cols.take().to_pylist()
    for row, rec in zip(rows, records):
        for name in codec.field_names(Channel.EGO):
            want = getattr(rec, name)
            if isinstance(want, float) and math.isnan(want):
                assert math.isnan(row[name])
            elif name == "obs":
                assert row[name] == pytest.approx(want)
            else:
                assert row[name] == want, name


def test_bad_payloads_raise_format_error() -> None:
    with pytest.raises(FormatError):
        make_columns(Channel.EGO, "r").add(b"\xff\xff\xff")
    with pytest.raises(FormatError):
        make_columns(Channel.ACTORS, "r").add(b"\x08\x01\x22\x05ab")


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_scan_reads_what_the_library_reads(tmp_path: Path, compression: str) -> None:
    path = tmp_path / f"{compression}.mcap"
    with RunWriter(path, WriterConfig(compression=compression, chunk_size=4096)) as w:
        w.add_metadata("drivelog.run", {"run_id": "x"})
        for step in range(200):
            w.write_record(codec.Ego(0, step, 50_000_000 * step, speed_mps=step / 10))
            w.write_record(_actors(step, [f"v{i}" for i in range(step % 30)], step))
            if step % 50 == 0:
                w.flush()
                w.add_attachment(f"a{step}.txt", b"x" * 100)
    with RunFile(path) as rf:
        library = [(m.channel.topic, m.log_time_ns, m.data) for m in rf.messages()]
    assert list(scan_messages(path)) == library


def test_scan_detects_a_damaged_chunk(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with RunWriter(path, WriterConfig(compression="none", chunk_size=4096)) as w:
        for step in range(100):
            w.write_record(codec.Ego(0, step, 50_000_000 * step, speed_mps=1.0))
    with RunFile(path) as rf:
        first = rf.summary.chunk_indexes[0]
    data = bytearray(path.read_bytes())
    data[first.chunk_start_offset + first.chunk_length // 2] ^= 0xFF  # inside the first chunk's records
    path.write_bytes(bytes(data))
    with pytest.raises(FormatError):
        list(scan_messages(path))
