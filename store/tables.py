"""The store's Parquet side: table schemas, the layout under ``<home>/tables`` and atomic Parquet writing.

Layout (``STORE_VERSION``; see ``docs/store.md``)::

    tables/<channel>/scenario=<scenario>/<run_id>-<tag12>.parquet   one part per run and channel, rows in
                                                                      (episode, step) order, zstd
    tables/_catalog/{runs,episodes,files,parts}-<generation>.parquet  snapshots of the catalog tables
    tables/_catalog/manifest.json                                     what readers see: the generation, its
                                                                      snapshots and every current part
    tables/train_iterations/*.parquet, tables/evaluations/*.parquet   written by trainers and evaluators
    tables/dataset_checks/*.parquet                                   written by ``drivelog dataset check``

Every file is written under a ``.tmp`` name and renamed into place, so a reader never sees half a file; a part
becomes visible only when a manifest naming it is published (one rename), so a re-indexed run switches from
its old rows to its new ones at once.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from drivelog.errors import StoreError
from drivelog.store.channels import Channel

STORE_VERSION = "1.2"
"""Store schema and layout version; bump the minor for added columns, the major for anything else."""
MAX_STEPS_LIMIT = 2**31 - 1
"""The most ticks an episode may be given (``--max-steps``): ``runs.max_steps`` and ``episodes.steps`` are
INTEGER (int32), and a run the catalog cannot hold is not indexed."""
CATALOG_DIR = "_catalog"
MANIFEST = "manifest.json"
TMP_SUFFIX = ".tmp"
ROW_GROUP_ROWS = 131_072
"""Rows per Parquet row group (a run with fewer rows has one group; see docs/store.md for the measurement)."""
COMPRESSION = "zstd"
STREAM_GROUP_BYTES = 32 << 20
"""Arrow bytes at most per row group of a streamed file (:func:`write_batches`; ``drivelog sql --out``)."""
WRITE_BATCH_ROWS = 32_768
"""Values the Parquet writer encodes per call (Arrow's default: 1,024). Not part of the data: the same values,
row groups and encodings, pages cut at the same size; ~10% less CPU writing the parts (fewer statistics and
dictionary-index updates per row group, measured on the bench store's actors)."""
EXTERNAL_VIEWS = ("train_iterations", "evaluations", "dataset_checks")
"""Views over Parquet files that other components write under ``tables/<view>/``."""

_F64, _F32, _I32, _I64 = pa.float64(), pa.float32(), pa.int32(), pa.int64()
_STR, _BOOL = pa.string(), pa.bool_()
_DICT = pa.dictionary(pa.int32(), pa.string())
_TS = pa.timestamp("us")
_HEADER = [("episode", _I32), ("step", _I32), ("sim_time_ns", _I64)]


def tick_keys(episode: np.ndarray, step: np.ndarray) -> np.ndarray:
    """The (episode, step) order as one int64 key per row or tick: ``episode << 32 | step``."""
    return (np.asarray(episode).astype(np.int64) << 32) | np.asarray(step)


def _required(fields: list[tuple[str, pa.DataType]]) -> pa.Schema:
    """A schema of columns that always have a value (Parquet ``REQUIRED``: no definition levels to encode).
    The per-actor tables: writing their parts takes ~25% less CPU than with nullable columns (the same values
    and size; docs/performance.md, 2026-12-23)."""
    return pa.schema([pa.field(name, kind, nullable=False) for name, kind in fields])


# Column order follows the telemetry schema (docs/telemetry.md); ``run_id`` comes from the container.
CHANNEL_SCHEMAS: dict[Channel, pa.Schema] = {
    Channel.EGO: pa.schema([("run_id", _DICT), *_HEADER] + [
        ("x_m", _F64), ("y_m", _F64), ("z_m", _F64), ("heading_deg", _F64), ("speed_mps", _F64),
        ("accel_mps2", _F64), ("jerk_mps3", _F64), ("lane_id", _STR), ("lane_index", _I32),
        ("route_progress", _F64), ("distance_m", _F64), ("route_remaining_m", _F64), ("leader_id", _STR),
        ("leader_gap_m", _F64), ("leader_speed_mps", _F64), ("ttc_s", _F64), ("tls_state", _STR),
        ("tls_distance_m", _F64), ("speed_limit_mps", _F64), ("obs", pa.list_(_F32)), ("action", _I32),
        ("reward", _F64), ("terminated", _BOOL), ("truncated", _BOOL), ("behaviour_logprob", _F64),
        ("value", _F64), ("policy_version", _I64), ("collision", _BOOL), ("emergency_brake", _BOOL),
        ("red_light", _BOOL), ("action_held", _BOOL)]),
    Channel.ACTORS: _required([("run_id", _DICT), *_HEADER, ("id", _DICT)] + [
        (name, _F32)
        for name in ("x_m", "y_m", "z_m", "speed_mps", "accel_mps2", "angle_deg", "distance_m")]),
    Channel.TLS: _required([("run_id", _DICT), *_HEADER, ("id", _DICT), ("state", _DICT), ("x_m", _F32),
                            ("y_m", _F32)]),
    Channel.EVENTS: pa.schema([("run_id", _DICT), *_HEADER, ("kind", _STR), ("outcome", _STR),
                               ("other_id", _STR), ("detail_json", _STR)]),
}

RUNS_SCHEMA = pa.schema([
    ("run_id", _STR), ("scenario", _STR), ("seed", _I64), ("driver", _STR), ("driver_name", _STR),
    ("driver_version", _STR), ("episodes_planned", _I32), ("episodes", _I32), ("complete", _BOOL),
    ("recovered", _BOOL), ("ticks", _I64), ("actor_states", _I64), ("messages", _I64), ("max_steps", _I32),
    ("created_at", _TS), ("host", _STR), ("sumo_version", _STR), ("drivelog_version", _STR),
    ("format_version", _STR), ("network_sha256", _STR), ("path", _STR), ("info_json", _STR)])
EPISODES_SCHEMA = pa.schema([
    ("run_id", _STR), ("scenario", _STR), ("run_seed", _I64), ("episode", _I32), ("seed", _I64),
    ("driver", _STR), ("driver_name", _STR), ("driver_version", _STR), ("policy_version", _I64),
    ("ego_from", _STR), ("ego_to", _STR), ("route_length_m", _F64), ("outcome", _STR), ("success", _BOOL),
    ("steps", _I32), ("collisions", _I32), ("red_light_violations", _I32), ("emergency_brakes", _I32),
    ("min_ttc_s", _F64), ("ttc_class", _STR), ("mean_abs_jerk_mps3", _F64), ("p95_abs_jerk_mps3", _F64),
    ("min_abs_jerk_mps3", _F64), ("max_abs_jerk_mps3", _F64), ("jerk_range_mps3", _F64),
    ("mean_speed_mps", _F64), ("distance_m", _F64), ("route_completion", _F64), ("reward_sum", _F64),
    ("start_sim_time_ns", _I64), ("end_sim_time_ns", _I64), ("duration_s", _F64), ("recorded_json", _STR),
    ("metrics_match", _BOOL)])
FILES_SCHEMA = pa.schema([
    ("path", _STR), ("size_bytes", _I64), ("mtime_ns", _I64), ("sha256", _STR), ("run_id", _STR),
    ("status", _STR), ("message", _STR), ("indexed_at", _TS), ("index_s", _F64), ("store_version", _STR)])
PARTS_SCHEMA = pa.schema([("run_id", _STR), ("channel", _STR), ("path", _STR), ("rows", _I64),
                          ("bytes", _I64)])
CATALOG_SCHEMAS: dict[str, pa.Schema] = {"runs": RUNS_SCHEMA, "episodes": EPISODES_SCHEMA,
                                         "files": FILES_SCHEMA, "parts": PARTS_SCHEMA}


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.:-]", "_", name) or "_"


def part_path(channel: Channel, scenario: str, run_id: str, tag: str) -> str:
    """A part's path relative to ``tables/``: ``<channel>/scenario=<scenario>/<run_id>-<tag12>.parquet``.

    ``tag`` is a hash of the run file's path and content: a changed file gets new names (its new parts are
    written beside the old ones), and a copy of a file never writes over the parts of the original."""
    return f"{channel.table}/scenario={_safe(scenario)}/{_safe(run_id)}-{tag[:12]}.parquet"


def _options(schema: pa.Schema) -> dict[str, Any]:
    """Parquet writer options: zstd; dictionaries for strings only (dictionary-encoding floats writes slower
    and bigger files of actor columns); :data:`WRITE_BATCH_ROWS` values per encoder call."""
    strings = [f.name for f in schema if pa.types.is_string(f.type) or pa.types.is_dictionary(f.type)]
    return {"compression": COMPRESSION, "use_dictionary": strings, "write_batch_size": WRITE_BATCH_ROWS}


def tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}{TMP_SUFFIX}")


def write_table(table: pa.Table, path: Path) -> int:
    """Write one Parquet file atomically (temp name, then rename); returns its size in bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    try:
        pq.write_table(table, tmp, row_group_size=ROW_GROUP_ROWS, **_options(table.schema))
        os.replace(tmp, path)
    except (OSError, pa.ArrowException) as exc:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"cannot write {path}: {exc}") from exc
    return path.stat().st_size


def write_batches(schema: pa.Schema, batches: Iterable[pa.RecordBatch], path: Path) -> int:
    """Write record batches to one Parquet file as they come, atomically as :func:`write_table`; returns the
    rows. Memory holds one row group: :data:`ROW_GROUP_ROWS` rows, fewer where they pass
    :data:`STREAM_GROUP_BYTES` (wide rows), not the file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    rows, buffer, buffered, buffered_bytes = 0, [], 0, 0
    try:
        with pq.ParquetWriter(tmp, schema, **_options(schema)) as writer:
            for batch in batches:
                buffer.append(batch)
                buffered += batch.num_rows
                buffered_bytes += batch.nbytes
                rows += batch.num_rows
                if buffered >= ROW_GROUP_ROWS or buffered_bytes >= STREAM_GROUP_BYTES:
                    writer.write_table(pa.Table.from_batches(buffer, schema), row_group_size=ROW_GROUP_ROWS)
                    buffer, buffered, buffered_bytes = [], 0, 0
            if buffer or not rows:
                writer.write_table(pa.Table.from_batches(buffer, schema), row_group_size=ROW_GROUP_ROWS)
        os.replace(tmp, path)
    except (OSError, pa.ArrowException) as exc:
        raise StoreError(f"cannot write {path}: {exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)
    return rows


def write_json(data: dict[str, Any], path: Path) -> None:
    """Write a JSON file atomically (the manifest: the one rename that publishes a generation)."""
    tmp = tmp_name(path)
    try:
        tmp.write_text(json.dumps(data, sort_keys=True, indent=1))
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"cannot write {path}: {exc.strerror}") from exc


def rows_table(schema: pa.Schema, rows: Iterable[dict[str, Any]]) -> pa.Table:
    """A table of ``schema`` from row dicts (catalog rows: a few per run). A value its column cannot hold (an
    integer past INTEGER's range, text where a number belongs) raises :class:`StoreError` naming the column."""
    rows = list(rows)
    try:
        return pa.Table.from_pylist(rows, schema=schema)
    except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError) as exc:
        for field in schema:  # which column: the first whose values Arrow refuses
            values = [row.get(field.name) for row in rows]
            try:
                pa.array(values, type=field.type)
            except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
                bad = next(v for v in values if not _fits(v, field.type))
                raise StoreError(f"{field.name} = {str(bad)[:80]} does not fit the store's {field.type} "
                                 "column") from exc
        raise StoreError(f"rows the store cannot hold: {exc}") from exc


def _fits(value: Any, kind: pa.DataType) -> bool:
    try:
        pa.array([value], type=kind)
    except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
        return False
    return True


def constant_strings(value: str, n: int) -> pa.Array:
    """``n`` copies of one string as a dictionary array (no per-row Python objects)."""
    return pa.DictionaryArray.from_arrays(np.zeros(n, dtype=np.int32), pa.array([value], _STR))


class PartWriter:
    """Streams record batches of one channel of one run into a Parquet part under a temp name.

    Batches are buffered to :data:`ROW_GROUP_ROWS` rows per row group. :meth:`commit` renames the file into
    place; :meth:`abort` removes it. ``sorted`` tells whether the rows arrived in order: (episode, step) for
    the tick channels, ``sim_time_ns`` for events (a file in another order is sorted by :meth:`rewrite`).
    """

    def __init__(self, path: Path, channel: Channel) -> None:
        self.path, self.channel = path, channel
        self.schema = CHANNEL_SCHEMAS[channel]
        self.tmp = tmp_name(path)
        self.rows = 0
        self.sorted = True
        self._last_key = -1
        self._buffer: list[pa.RecordBatch] = []
        self._buffered = 0
        self._writer: pq.ParquetWriter | None = None

    def write(self, batch: pa.RecordBatch, keys: np.ndarray | None = None) -> None:
        """Buffer ``batch``. ``keys``: its rows' sort keys (``episode << 32 | step``) a tick at a time, for rows
        that come in ticks (actors, tls: every row of a tick has its tick's key), so the order is checked on
        the ticks rather than on every row; None: computed from the rows."""
        if batch.num_rows == 0:
            return
        if keys is None:
            keys = self._row_keys(batch)
        if self.sorted and (keys[0] < self._last_key or bool(np.any(np.diff(keys) < 0))):
            self.sorted = False
        self._last_key = int(keys[-1])
        self._buffer.append(batch)
        self._buffered += batch.num_rows
        self.rows += batch.num_rows
        if self._buffered >= ROW_GROUP_ROWS:
            self._drain(final=False)

    def _row_keys(self, batch: pa.RecordBatch) -> np.ndarray:
        if self.channel is Channel.EVENTS:  # events are in time order (run_end comes after the last step)
            return np.asarray(batch.column("sim_time_ns").to_numpy())
        return tick_keys(batch.column("episode").to_numpy(), batch.column("step").to_numpy())

    def _drain(self, *, final: bool = True) -> None:
        """Write the buffered rows in whole row groups (all of them when ``final``), keep the remainder."""
        if not self._buffer:
            return
        table = pa.Table.from_batches(self._buffer, self.schema)
        keep = 0 if final else table.num_rows % ROW_GROUP_ROWS
        rest = table.slice(table.num_rows - keep)
        table = table.slice(0, table.num_rows - keep)
        self._buffer, self._buffered = rest.to_batches(), keep
        try:
            self._open().write_table(table, row_group_size=ROW_GROUP_ROWS)
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"cannot write {self.tmp}: {exc}") from exc

    def _open(self) -> pq.ParquetWriter:
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(self.tmp, self.schema, **_options(self.schema))
        return self._writer

    def finish(self) -> None:
        """Write what is buffered and close the temp file (an empty part still gets the schema)."""
        self._drain()
        try:
            self._open().close()
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"cannot write {self.tmp}: {exc}") from exc

    def rewrite(self, keep_episodes: set[int] | None) -> None:
        """Rewrite the finished temp file: only ``keep_episodes`` (None: all), in (episode, step) order."""
        table = pq.read_table(self.tmp)
        if keep_episodes is not None:
            keep = np.isin(table.column("episode").to_numpy(), np.fromiter(keep_episodes, dtype=np.int64))
            if self.channel is Channel.EVENTS:  # run_start/run_end belong to the run, not to an episode
                kinds = table.column("kind").to_numpy(zero_copy_only=False)
                keep |= np.isin(kinds, ["run_start", "run_end"])
            table = table.filter(pa.array(keep))
        if not self.sorted:
            keys = ["sim_time_ns"] if self.channel is Channel.EVENTS else ["episode", "step"]
            table = table.sort_by([(k, "ascending") for k in keys])
        pq.write_table(table, self.tmp, row_group_size=ROW_GROUP_ROWS, **_options(self.schema))
        self.rows, self.sorted = table.num_rows, True

    def commit(self) -> int:
        """Rename the temp file into place; returns the part's size in bytes."""
        os.replace(self.tmp, self.path)
        return self.path.stat().st_size

    def abort(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except (OSError, pa.ArrowException):
                pass
        self.tmp.unlink(missing_ok=True)


@dataclass(frozen=True, slots=True)
class Manifest:
    """What readers see: a generation's catalog snapshots and current parts (paths relative to tables/)."""

    generation: int
    catalog: dict[str, str]
    parts: dict[str, list[str]]
    store_version: str = STORE_VERSION

    def referenced(self) -> set[str]:
        return set(self.catalog.values()) | {p for paths in self.parts.values() for p in paths}

    def to_json(self) -> dict[str, Any]:
        return {"store_version": self.store_version, "generation": self.generation, "catalog": self.catalog,
                "parts": self.parts}


def read_manifest(tables: Path) -> Manifest | None:
    """The published manifest, or None when nothing was indexed yet."""
    path = tables / CATALOG_DIR / MANIFEST
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise StoreError(f"cannot read {path}: {exc}; run: drivelog index --force") from exc
    return Manifest(generation=int(data["generation"]), catalog=dict(data["catalog"]),
                    parts={k: list(v) for k, v in data["parts"].items()},
                    store_version=str(data.get("store_version", "0")))


def snapshot_path(table: str, generation: int) -> str:
    return f"{CATALOG_DIR}/{table}-{generation:08d}.parquet"


def _our_files(tables: Path) -> Iterable[Path]:
    """Files in the channel folders and ``_catalog`` (trainers' and evaluators' folders are theirs)."""
    for folder in [*(c.table for c in CHANNEL_SCHEMAS), CATALOG_DIR]:
        for dirpath, _dirs, files in os.walk(tables / folder):
            for name in files:
                yield Path(dirpath) / name


def garbage_collect(tables: Path, keep: set[str]) -> int:
    """Delete our Parquet files not named in ``keep`` (paths relative to ``tables``); returns the count."""
    removed = 0
    for path in _our_files(tables):
        if path.name.endswith(".parquet") and path.relative_to(tables).as_posix() not in keep:
            path.unlink(missing_ok=True)
            removed += 1
    return removed


def remove_stale_temps(tables: Path) -> int:
    """Delete the temp files a crashed index left (call only while holding the index lock)."""
    stale = [p for p in _our_files(tables) if p.name.endswith(TMP_SUFFIX)]
    for path in stale:
        path.unlink(missing_ok=True)
    return len(stale)
