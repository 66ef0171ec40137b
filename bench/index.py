"""Store benchmark: indexing throughput next to the files' physical limit and a bare MCAP read, then queries.

(z) limit: zstandard's decompression of every chunk of the files, nothing else (the bytes every reader must
    produce; the rate no indexer of these files can beat on one core);
(a) bare: the ``mcap`` library's reader (file order, CRCs checked) and ``codec.decode`` of every message;
(b) drivelog: ``index_runs`` of the same files into a fresh data home (sha256, read, decode into Arrow
    columns, Parquet parts, episode metrics, catalog commit, manifest);
(c) drivelog's read-and-decode alone (``mcap_scan`` + the column decoders, no Parquet; the compiled chunk
    walk when it is built) to show where (b)'s time goes;
(d) ``index_runs`` with two worker processes (``drivelog index --jobs 2``), for the throughput on both cores;
(w) the library floor of (b): only the library calls every index of these files into this store's layout
    makes, on the same bytes: sha256 of each file, zstandard's decompression and zlib's CRC-32 of every chunk,
    and pyarrow's Parquet write of every part (b) wrote, with the store's options (the tables read first, not
    counted). (b) can go no faster than this however little its own code costs (``floor_*``,
    ``index_over_floor_cpu_ratio``: the share of (b)'s CPU time that is these calls).
Rounds (2, 1 in ``--quick``, or ``--rounds``) alternate z, a, b, c, d and w; the best round of each counts (the ratios compare the single-process b).
Then, on the indexed store: the episode-summary query over every episode (cold: a fresh ``open_store``;
warm: again) and a jerk window query over every actor row (lag over each vehicle's acceleration), with
rows/s. The last line is JSON: ``index_over_decompress_ratio`` = b's rate / z's rate, ``index_vs_bare_ratio``
= time per actor state of b / a, and issue 14's target: ``index_runs`` at >= 3M actor-states/s on one core
(``target_actor_states_per_s``, ``met``; measured per CPU second of this process, which another job's load
does not change, and in wall-clock time).
In ``--quick`` the fixed costs (catalog, first calls, worker start-up) dominate: it only proves the script
works.

The store is recorded once (urban, idm; runs of many short episodes, two recorder processes at a time) into
``--cache`` (default ``~/.cache/drivelog/bench-index``) and reused by later runs.

    python bench/index.py                 # 10 runs x 100 episodes x 100 ticks (~7.3M actor rows)
    python bench/index.py --quick         # CI: 2 runs x 10 episodes x 40 ticks
    python bench/index.py --record-only   # only make (or check) the cached recordings
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import zstandard
from mcap.reader import make_reader

from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.columns import column_set
from drivelog.store.home import Home
from drivelog.store.indexer import IndexConfig, index_runs
from drivelog.store.mcap_scan import ChunkSpans, compiled, scan_chunks, scan_messages
from drivelog.store.query import open_store

SUMMARY_QUERY = """
SELECT scenario, driver, outcome, ttc_class, count(*) AS episodes,
       avg(min_ttc_s) FILTER (WHERE isfinite(min_ttc_s)) AS mean_min_ttc_s,
       avg(mean_abs_jerk_mps3) AS mean_abs_jerk_mps3, quantile_cont(p95_abs_jerk_mps3, 0.95) AS p95_jerk_mps3,
       sum(emergency_brakes) AS emergency_brakes, sum(red_light_violations) AS red_lights,
       avg(route_completion) AS route_completion, avg(mean_speed_mps) AS mean_speed_mps,
       avg(reward_sum) AS reward
FROM episodes GROUP BY ALL ORDER BY ALL
"""
WINDOW_QUERY = """
WITH jerk AS (
  SELECT (accel_mps2 - lag(accel_mps2) OVER w) / 0.05 AS jerk_mps3
  FROM actors WINDOW w AS (PARTITION BY run_id, episode, id ORDER BY step))
SELECT count(*) AS rows, avg(abs(jerk_mps3)) AS mean_abs_jerk_mps3, max(abs(jerk_mps3)) AS max_abs_jerk_mps3,
       count(*) FILTER (WHERE abs(jerk_mps3) > 10) AS harsh
FROM jerk
"""


def record_one(cache: str, seed: int, episodes: int, max_steps: int) -> str:
    """One recorder process: a run of ``episodes`` short urban episodes (idm) into ``cache``."""
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.ingest.sim.drivers import make_driver
    from drivelog.ingest.sim.session import SessionConfig

    config = RunConfig(scenario="urban", driver="idm", seed=seed, episodes=episodes,
                       session=SessionConfig(max_steps=max_steps),
                       run_id=f"bench-s{seed}-{episodes}x{max_steps}")
    summary = Recorder(Home(Path(cache)), config, make_driver("idm")).record()
    return str(summary.path)


def ensure_store(cache: Path, runs: int, episodes: int, max_steps: int) -> list[Path]:
    """The benchmark's recordings, made once (at most two recorder processes at a time) and reused."""
    home = Home(cache)
    wanted = [home.run_file(f"bench-s{seed}-{episodes}x{max_steps}") for seed in range(1, runs + 1)]
    missing = [seed for seed, path in zip(range(1, runs + 1), wanted) if not path.exists()]
    if missing:
        print(f"recording {len(missing)} run(s) of {episodes} x {max_steps} ticks into {cache} (once)",
              flush=True)
        started = time.perf_counter()
        with ProcessPoolExecutor(max_workers=2, mp_context=get_context("spawn")) as pool:
            for path in pool.map(record_one, [str(cache)] * len(missing), missing, [episodes] * len(missing),
                                 [max_steps] * len(missing)):
                print(f"  recorded {path}", flush=True)
        print(f"  {time.perf_counter() - started:.0f} s", flush=True)
    return wanted


TARGET_ACTOR_STATES_PER_S = 3_000_000
"""Issue 14: ``index_runs`` at >= 3M actor-states/s on one core (jobs=1)."""
_RECORD, _CHUNK = struct.Struct("<BQ"), struct.Struct("<QQQII")  # MCAP record head; chunk fields
_OP_CHUNK = 0x06


def _chunks(path: Path) -> list[tuple[memoryview, int]]:
    """(compressed bytes, uncompressed size) of every chunk of ``path``; records walked by their (opcode,
    length) heads, nothing of a chunk looked at but its compressed bytes."""
    data = memoryview(path.read_bytes())
    chunks, pos = [], 8  # the magic
    while pos + 9 <= len(data):
        opcode, length = _RECORD.unpack_from(data, pos)
        body = pos + 9
        pos = body + length
        if opcode != _OP_CHUNK:
            continue
        size, clen = _CHUNK.unpack_from(data, body)[2], _CHUNK.unpack_from(data, body)[4]
        compression = bytes(data[body + 32:body + 32 + clen])
        assert compression == b"zstd", f"{path}: chunks are {compression!r}, the limit assumes zstd"
        rlen = struct.unpack_from("<Q", data, body + 32 + clen)[0]
        start = body + 40 + clen
        chunks.append((data[start:start + rlen], size))
    return chunks


def decompress_chunks(files: list[Path]) -> tuple[float, int]:
    """Seconds and uncompressed bytes for reading the files and decompressing every chunk with zstandard.

    The physical limit of indexing these files: no reader gets at the messages faster.
    """
    started, total = time.perf_counter(), 0
    decompressor = zstandard.ZstdDecompressor()
    for path in files:
        for chunk, size in _chunks(path):
            total += len(decompressor.decompress(chunk, max_output_size=size))
    return time.perf_counter() - started, total


def _parts(root: Path) -> list[Path]:
    """The Parquet parts an index wrote under ``root`` (not the catalog's snapshots)."""
    return [p for p in (root / "tables").rglob("*.parquet") if "_catalog" not in p.parts]


def library_floor(files: list[Path], root: Path) -> float:
    """CPU seconds of (w): sha256, chunk decompression and CRC-32, and the Parquet write of every part."""
    import hashlib
    import zlib

    import pyarrow.parquet as pq

    from drivelog.store.tables import write_table

    tables = [pq.ParquetFile(p).read() for p in _parts(root)]
    out = Path(tempfile.mkdtemp(prefix="drivelog-bench-floor-"))
    started = time.process_time()
    decompressor = zstandard.ZstdDecompressor()
    for path in files:
        with open(path, "rb") as f:
            hashlib.file_digest(f, "sha256")
        for chunk, size in _chunks(path):
            zlib.crc32(decompressor.decompress(chunk, max_output_size=size))
    for k, table in enumerate(tables):
        write_table(table, out / f"{k}.parquet")  # the store's writer and options, as the index's parts
    elapsed = time.process_time() - started
    shutil.rmtree(out, ignore_errors=True)
    return elapsed


def bare_read_decode(files: list[Path]) -> tuple[float, int]:
    """Seconds and actor states for the mcap library's reader plus codec.decode of every message."""
    started, actors = time.perf_counter(), 0
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                record = codec.decode(Channel(channel.topic), message.data)
                if isinstance(record, codec.Actors):
                    actors += len(record.id)
    return time.perf_counter() - started, actors


def drivelog_decode(files: list[Path]) -> tuple[float, int]:
    """Seconds and actor states for drivelog's scan and column decoders alone (no Parquet, no catalog): the
    compiled chunk walk when it is built (as ``index_runs`` reads), else the pure-Python scan."""
    kernels = compiled()
    started, actors = time.perf_counter(), 0
    for path in files:
        columns = {c.topic: cols for c, cols in column_set(path.stem).items()}
        ego = 0
        items = scan_chunks(path, kernels.walk) if kernels else scan_messages(path)
        for item in items:
            if isinstance(item, ChunkSpans):
                ego += _decode_chunk(item, columns, kernels)
            else:
                columns[item[0]].add(item[2])
                ego += item[0] == "ego"
            if ego >= 2048:
                actors += sum(c.take().num_rows for t, c in columns.items() if t == "actors")
                for t, c in columns.items():
                    if t != "actors":
                        c.take()
                ego = 0
        actors += columns["actors"].take().num_rows
    return time.perf_counter() - started, actors


def _decode_chunk(chunk: ChunkSpans, columns: dict[str, Any], kernels: Any) -> int:
    """One chunk into the column decoders, a channel at a time; returns its ego ticks."""
    kernel = {"ego": kernels.decode_ego, "actors": kernels.cut_actors, "tls": kernels.heads}
    ticks = 0
    for cid, topic in chunk.topics.items():
        mine = chunk.spans[chunk.channel_ids == cid]
        if topic in kernel:
            columns[topic].add_chunk(chunk.records, mine, kernel[topic])
        else:
            for start, end in mine.tolist():
                columns[topic].add(chunk.records[start:end])
        ticks += len(mine) if topic == "ego" else 0
    return ticks


def index_once(files: list[Path], jobs: int = 1) -> tuple[float, int, Path]:
    root = Path(tempfile.mkdtemp(prefix="drivelog-bench-index-"))
    started = time.perf_counter()
    report = index_runs(Home(root), files, IndexConfig(jobs=jobs))
    elapsed = time.perf_counter() - started
    assert report.exit_code == 0, [r.message for r in report.results if r.message]
    return elapsed, report.actor_states, root


def queries(root: Path) -> dict[str, float]:
    started = time.perf_counter()
    with open_store(Home(root)) as store:
        store.sql(SUMMARY_QUERY)
        cold = time.perf_counter() - started
        started = time.perf_counter()
        summary = store.sql(SUMMARY_QUERY)
        warm = time.perf_counter() - started
        episodes = store.sql("SELECT count(*) FROM episodes").column(0)[0].as_py()
        started = time.perf_counter()
        window = store.sql(WINDOW_QUERY).to_pylist()[0]
        window_s = time.perf_counter() - started
    print(f"episode summary over {episodes} episodes: {summary.num_rows} groups, cold {cold:.3f} s "
          f"(open_store + query), warm {warm:.3f} s (target < 0.5 s)")
    rows = window["rows"]
    print(f"jerk window over {rows:,} actor rows: {window_s:.2f} s ({rows / window_s:,.0f} rows/s); "
          f"mean |jerk| {window['mean_abs_jerk_mps3']:.2f} m/s3, {window['harsh']:,} harsh (> 10 m/s3)")
    return {"episodes": episodes, "summary_query_cold_s": cold, "summary_query_s": warm,
            "window_rows": rows, "window_query_s": window_s, "window_rows_per_s": rows / window_s}


def layout(root: Path, files: list[Path]) -> dict[str, float]:
    import pyarrow.parquet as pq

    parts = _parts(root)
    groups = [pq.ParquetFile(p).metadata.num_row_groups for p in parts]
    parquet = sum(p.stat().st_size for p in parts)
    mcap = sum(p.stat().st_size for p in files)
    actors = [p for p in parts if p.parts[-3] == "actors"]
    rows = sum(pq.ParquetFile(p).metadata.num_rows for p in actors)
    print(f"layout: {len(parts)} parts, {sum(groups)} row groups, Parquet {parquet / 1e6:.1f} MB vs MCAP "
          f"{mcap / 1e6:.1f} MB; actors {sum(p.stat().st_size for p in actors) / rows:.1f} bytes/row")
    return {"parquet_bytes": parquet, "mcap_bytes": mcap, "parts": len(parts), "row_groups": sum(groups)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="tiny store, one round (CI)")
    default_cache = Path(os.path.expanduser("~/.cache/drivelog/bench-index"))
    parser.add_argument("--cache", type=Path, default=default_cache,
                        help="where the recordings are kept (default ~/.cache/drivelog/bench-index)")
    parser.add_argument("--rounds", type=int, default=None, help="rounds of z, a, b, c, d (default 2; quick 1)")
    parser.add_argument("--record-only", action="store_true", help="make the cached recordings and stop")
    args = parser.parse_args()
    runs, episodes, max_steps = (2, 10, 40) if args.quick else (10, 100, 100)
    rounds = args.rounds or (1 if args.quick else 2)
    files = ensure_store(args.cache / ("quick" if args.quick else "full"), runs, episodes, max_steps)
    if args.record_only:
        return
    best = {"decompress": 1e9, "bare": 1e9, "index": 1e9, "decode": 1e9, "jobs2": 1e9}
    cpu = {"decompress": 1e9, "bare": 1e9, "index": 1e9}  # this process's CPU seconds: what a free core gives
    roots: list[Path] = []
    floor = 1e9  # (w)'s CPU seconds
    for r in range(rounds):
        c0 = time.process_time()
        tz, raw_bytes = decompress_chunks(files)
        c1 = time.process_time()
        ta, na = bare_read_decode(files)
        c2 = time.process_time()
        tb, nb, root = index_once(files)
        c3 = time.process_time()
        cpu = {k: min(cpu[k], v) for k, v in (("decompress", c1 - c0), ("bare", c2 - c1), ("index", c3 - c2))}
        tc, nc = drivelog_decode(files)
        td, nd, root2 = index_once(files, jobs=2)
        assert na == nb == nc == nd, (na, nb, nc, nd)
        floor = min(floor, library_floor(files, root))
        roots += [root, root2]
        best = {k: min(best[k], t) for k, t in (("decompress", tz), ("bare", ta), ("index", tb), ("decode", tc),
                                                 ("jobs2", td))}
        print(f"round {r}: zstd decompression alone {na / tz:,.0f} actor-states/s ({tz:.2f} s, "
              f"{raw_bytes / 1e6:.0f} MB out), bare read+decode {na / ta:,.0f} ({ta:.2f} s), index {nb / tb:,.0f} "
              f"({tb:.2f} s), drivelog read+decode {nc / tc:,.0f} ({tc:.2f} s), "
              f"index --jobs 2 {nd / td:,.0f} ({td:.2f} s), library floor {na / floor:,.0f} per CPU s")
    rates = {k: na / v for k, v in best.items()}
    cpu_rates = {k: na / v for k, v in cpu.items()}
    ratio = best["index"] / best["bare"]
    limit_ratio = rates["index"] / rates["decompress"]
    cpu_limit_ratio = cpu_rates["index"] / cpu_rates["decompress"]
    met = min(rates["index"], cpu_rates["index"]) >= TARGET_ACTOR_STATES_PER_S
    print(f"index {rates['index']:,.0f} actor-states/s vs bare read+decode {rates['bare']:,.0f}: "
          f"ratio (time per actor state, index/bare) {ratio:.3f}")
    print(f"physical limit (zstd decompression of the chunks alone) {rates['decompress']:,.0f} actor-states/s: "
          f"index runs at {limit_ratio:.3f} of it")
    print(f"per CPU second of this process: decompression {cpu_rates['decompress']:,.0f}, bare "
          f"{cpu_rates['bare']:,.0f}, index {cpu_rates['index']:,.0f} actor-states/s (index/decompression "
          f"{cpu_limit_ratio:.3f}; the machine's other load does not count)")
    print(f"library floor (sha256, chunk decompression + CRC-32, the Parquet write of every part) "
          f"{na / floor:,.0f} actor-states/CPU-s: {floor:.2f} of index's {cpu['index']:.2f} CPU s "
          f"({floor / cpu['index']:.2f}); the target leaves {na / TARGET_ACTOR_STATES_PER_S - floor:.2f} CPU s "
          f"for everything else index does")
    print(f"target: index >= {TARGET_ACTOR_STATES_PER_S:,} actor-states/s on one core (wall and CPU): "
          f"{'met' if met else 'not met'}")
    figures = {**queries(roots[0]), **layout(roots[0], files)}
    for root in roots:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps({
        "bench": "index", "quick": args.quick, "files": len(files), "actor_states": na,
        "decompressed_bytes": raw_bytes,
        "decompress_actor_states_per_s": round(rates["decompress"]),
        "bare_actor_states_per_s": round(rates["bare"]), "index_actor_states_per_s": round(rates["index"]),
        "decode_actor_states_per_s": round(rates["decode"]),
        "index_jobs2_actor_states_per_s": round(rates["jobs2"]), "index_vs_bare_ratio": round(ratio, 4),
        "index_over_decompress_ratio": round(limit_ratio, 4),
        "decompress_actor_states_per_cpu_s": round(cpu_rates["decompress"]),
        "bare_actor_states_per_cpu_s": round(cpu_rates["bare"]),
        "index_actor_states_per_cpu_s": round(cpu_rates["index"]),
        "index_vs_bare_cpu_ratio": round(cpu["index"] / cpu["bare"], 4),
        "index_over_decompress_cpu_ratio": round(cpu_limit_ratio, 4),
        "index_vs_decode_ratio": round(best["index"] / best["decode"], 4),
        "floor_actor_states_per_cpu_s": round(na / floor), "floor_cpu_s": round(floor, 3),
        "index_over_floor_cpu_ratio": round(floor / cpu["index"], 4),
        "target_actor_states_per_s": TARGET_ACTOR_STATES_PER_S, "met": met,
        **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in figures.items()}}))


if __name__ == "__main__":
    main()
