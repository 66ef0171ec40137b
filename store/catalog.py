"""The DuckDB side of the store; the only module that imports ``duckdb``.

Two roles:

- :class:`CatalogWriter`: ``catalog.duckdb`` with the tables ``runs``, ``episodes``, ``files``, ``parts`` and
  ``meta``. Only the indexer opens it, for one short transaction per commit (DuckDB allows one writing
  process, and a read-only open fails while it is held); a busy file is retried until ``lock_timeout_s``.
  It is written in DuckDB's storage format :data:`CATALOG_STORAGE_VERSION`, which the 1.x DuckDB CLI reads.
- :class:`QueryConnection`: an in-memory DuckDB whose views read the Parquet parts and catalog snapshots
  named by the published manifest. It never opens ``catalog.duckdb``, so queries run while an index runs. It
  is sandboxed by DuckDB itself before the views are made (:func:`_sandbox`).

DuckDB's errors become drivelog's here (:class:`StoreError`, or :class:`UsageError` for bad SQL).
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import duckdb
import pyarrow as pa

from drivelog.errors import NotFoundError, StoreError, UsageError
from drivelog.store.tables import CATALOG_SCHEMAS, STORE_VERSION, tmp_name

CATALOG_STORAGE_VERSION = "v1.4.0"
"""DuckDB storage format of ``catalog.duckdb``: what the DuckDB CLI users install (``duckdb-cli`` 1.4 and
later, on PyPI) and every library version this project allows (``duckdb>=1.4``) read. The 2.x library's
default (``latest``) writes a format that 1.x refuses ("version number 69 ... can only read 64 to 68")."""
_KEYS = {"runs": "run_id", "episodes": "run_id", "parts": "run_id", "files": "path"}


def _exec(con: duckdb.DuckDBPyConnection, sql: str, params: list[Any] | None = None) -> list[tuple[Any, ...]]:
    """Execute and drain (DuckDB refuses other work on a connection while a result is unfinished)."""
    return con.execute(sql, params).fetchall()


def _sql_string(value: str) -> str:
    return "'" + value.replace("'", "''") + "'"


class CatalogWriter:
    """``catalog.duckdb`` opened for writing; use as a context manager and keep the ``with`` block short."""

    def __init__(self, path: Path, *, lock_timeout_s: float = 30.0) -> None:
        self.path = path
        self.lock_timeout_s = lock_timeout_s
        self._con: duckdb.DuckDBPyConnection | None = None

    def __enter__(self) -> Self:
        deadline = time.monotonic() + self.lock_timeout_s
        while True:
            try:
                self._con = _connect_catalog(self.path)
                break
            except duckdb.IOException as exc:  # another process holds the file
                if time.monotonic() > deadline:
                    raise StoreError(f"{self.path} is locked by another process: {_first_line(exc)}") from exc
                time.sleep(0.1)
            except duckdb.Error as exc:
                raise StoreError(f"cannot open {self.path}: {_first_line(exc)}") from exc
        self._ensure_tables()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._con is not None:
            self._con.close()
            self._con = None

    @property
    def con(self) -> duckdb.DuckDBPyConnection:
        assert self._con is not None, "CatalogWriter used outside its context"
        return self._con

    def _ensure_tables(self) -> None:
        con = self.con
        _exec(con, "CREATE TABLE IF NOT EXISTS meta (key VARCHAR PRIMARY KEY, value VARCHAR)")
        for name, schema in CATALOG_SCHEMAS.items():
            con.register("_empty", schema.empty_table())
            _exec(con, f"CREATE TABLE IF NOT EXISTS {name} AS SELECT * FROM _empty")
            con.unregister("_empty")

    def meta(self, key: str) -> str | None:
        rows = _exec(self.con, "SELECT value FROM meta WHERE key = ?", [key])
        return str(rows[0][0]) if rows else None

    def generation(self) -> int:
        return int(self.meta("generation") or 0)

    def rows(self, table: str) -> list[dict[str, Any]]:
        """Every row of a catalog table, as dicts."""
        return self.con.sql(f"SELECT * FROM {table}").to_arrow_table().to_pylist()

    def table(self, table: str) -> pa.Table:
        """A catalog table as Arrow, ordered by its key (what snapshots hold)."""
        order = "run_id, episode" if table == "episodes" else _KEYS[table]
        return self.con.sql(f"SELECT * FROM {table} ORDER BY {order}").to_arrow_table()

    def commit(self, new: dict[str, pa.Table], *, drop_runs: frozenset[str] | set[str] = frozenset(),
               drop_paths: frozenset[str] | set[str] = frozenset()) -> int:
        """Replace rows in one transaction: for each table, rows whose key is in ``new`` (or in the drop sets)
        are deleted and ``new``'s rows inserted. Returns the new generation."""
        con = self.con
        generation = self.generation() + 1
        try:
            _exec(con, "BEGIN TRANSACTION")
            for name, table in new.items():
                key = _KEYS[name]
                keys = set(table.column(key).to_pylist()) | (drop_paths if key == "path" else drop_runs)
                if keys:
                    _exec(con, f"DELETE FROM {name} WHERE {key} IN (SELECT unnest(?))", [sorted(keys)])
                if table.num_rows:
                    con.register("_incoming", table)
                    _exec(con, f"INSERT INTO {name} BY NAME SELECT * FROM _incoming")
                    con.unregister("_incoming")
            for key, value in (("generation", str(generation)), ("store_version", STORE_VERSION)):
                _exec(con, "INSERT OR REPLACE INTO meta VALUES (?, ?)", [key, value])
            _exec(con, "COMMIT")
        except duckdb.Error as exc:
            _exec(con, "ROLLBACK")
            raise StoreError(f"cannot update {self.path}: {_first_line(exc)}") from exc
        return generation

    def rename_paths(self, renames: dict[str, str]) -> int:
        """Give the ``files`` and ``runs`` rows of each path in ``renames`` its new path, in one transaction with a
        new generation (catalogs before store 1.2 held absolute paths; :func:`~drivelog.store.home.relocated`).
        Returns the number of paths renamed."""
        if not renames:
            return 0
        con = self.con
        try:
            _exec(con, "BEGIN TRANSACTION")
            for name in ("files", "runs"):
                for old, new in renames.items():
                    _exec(con, f"UPDATE {name} SET path = ? WHERE path = ?", [new, old])
            _exec(con, "INSERT OR REPLACE INTO meta VALUES ('generation', ?)", [str(self.generation() + 1)])
            _exec(con, "COMMIT")
        except duckdb.Error as exc:
            _exec(con, "ROLLBACK")
            raise StoreError(f"cannot update {self.path}: {_first_line(exc)}") from exc
        return len(renames)

    def reset(self) -> None:
        """Drop every catalog row (a store written by another major version is rebuilt from the runs)."""
        for name in CATALOG_SCHEMAS:
            _exec(self.con, f"DROP TABLE IF EXISTS {name}")
        _exec(self.con, "DELETE FROM meta WHERE key = 'store_version'")
        self._ensure_tables()


def _connect_catalog(path: Path) -> duckdb.DuckDBPyConnection:
    """Open ``catalog.duckdb`` for writing in :data:`CATALOG_STORAGE_VERSION`; a file an older drivelog wrote
    in a newer format is rewritten (same tables and rows) first, so the 1.x CLI reads it from now on."""
    config: dict[str, Any] = {"storage_compatibility_version": CATALOG_STORAGE_VERSION}
    con = duckdb.connect(str(path), config=config)
    if _version_tuple(_storage_version(con)) <= _version_tuple(CATALOG_STORAGE_VERSION):
        return con
    _exec(con, "CHECKPOINT")  # no WAL may outlive the file it belongs to
    con.close()
    tmp = tmp_name(path)
    tmp.unlink(missing_ok=True)
    copier = duckdb.connect(":memory:")
    try:
        _exec(copier, f"ATTACH {_sql_string(str(path))} AS old (READ_ONLY)")
        _exec(copier, f"ATTACH {_sql_string(str(tmp))} AS new "
                      f"(STORAGE_VERSION {_sql_string(CATALOG_STORAGE_VERSION)})")
        _exec(copier, "COPY FROM DATABASE old TO new")
        copier.close()  # checkpoints ``new``: the renamed file is whole, with no WAL beside it
        os.replace(tmp, path)
    finally:
        copier.close()
        tmp.unlink(missing_ok=True)
    return duckdb.connect(str(path), config=config)


def _storage_version(con: duckdb.DuckDBPyConnection) -> str:
    """The storage format the open file is in, e.g. ``v1.4.0+`` (``v0.0.0`` when DuckDB does not say)."""
    result = con.execute("SELECT * FROM duckdb_databases() WHERE database_name = current_database()")
    names = [d[0] for d in result.description or []]
    row = dict(zip(names, result.fetchone() or ()))
    tags = row.get("tags")
    version = tags.get("storage_version") if isinstance(tags, dict) else None
    return str(version or "v0.0.0")


def _version_tuple(version: str) -> tuple[int, ...]:
    return tuple(int(n) for n in re.findall(r"\d+", version)[:3])


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


# ------------------------------------------------------------------------------------------------ readers
@dataclass(frozen=True, kw_only=True)
class ViewSpec:
    """Where a view reads: Parquet files (absolute paths), or none yet (an empty view of ``schema``)."""

    schema: pa.Schema
    """Columns of the empty view when there are no files."""
    files: list[str] = field(default_factory=list)
    hive: bool = False
    """Files lie under ``scenario=<name>/`` folders: add the ``scenario`` column after ``run_id``."""


_DUCK_TYPES = {"string": "VARCHAR", "large_string": "VARCHAR", "int32": "INTEGER", "int64": "BIGINT",
               "float": "FLOAT", "double": "DOUBLE", "bool": "BOOLEAN", "timestamp[us]": "TIMESTAMP",
               "list<item: float>": "FLOAT[]", "list<item: string>": "VARCHAR[]"}


def _duck_type(kind: pa.DataType) -> str:
    return "VARCHAR" if pa.types.is_dictionary(kind) else _DUCK_TYPES.get(str(kind), "VARCHAR")


def _view_sql(name: str, spec: ViewSpec) -> str:
    if not spec.files:
        columns = [(f.name, _duck_type(f.type)) for f in spec.schema]
        if spec.hive:
            columns.insert(1, ("scenario", "VARCHAR"))
        select = ", ".join(f"CAST(NULL AS {kind}) AS {col}" for col, kind in columns)
        return f"CREATE VIEW {name} AS SELECT {select} LIMIT 0"
    files = "[" + ", ".join(_sql_string(f) for f in spec.files) + "]"
    if spec.hive:
        return (f"CREATE VIEW {name} AS SELECT run_id, scenario, * EXCLUDE (run_id, scenario) "
                f"FROM read_parquet({files}, hive_partitioning = true, hive_types = {{'scenario': VARCHAR}}, "
                f"union_by_name = true)")
    return f"CREATE VIEW {name} AS SELECT * FROM read_parquet({files}, union_by_name = true)"


_STREAM_KINDS: dict[str, type[duckdb.Error]] = {
    "Catalog Error": duckdb.CatalogException, "IO Error": duckdb.IOException,
    "Permission Error": duckdb.PermissionException}
"""DuckDB's error kinds by the prefix of their message (a streamed result's errors arrive as Arrow's OSError)."""


class QueryConnection:
    """An in-memory DuckDB with one view per :class:`ViewSpec`, sandboxed by DuckDB (:func:`_sandbox`): it
    reads files only below ``tables``, spills only to ``temp_dir``, and cannot write the catalog."""

    def __init__(self, views: dict[str, ViewSpec], *, tables: Path, temp_dir: Path) -> None:
        self.views = dict(views)
        self._con = duckdb.connect(":memory:")
        try:
            _sandbox(self._con, tables=tables, temp_dir=temp_dir)
            for name, spec in views.items():
                _exec(self._con, _view_sql(name, spec))
        except duckdb.IOException as exc:  # a part vanished under us (a newer generation): caller retries
            self._con.close()
            raise StaleError(_first_line(exc)) from exc
        except duckdb.PermissionException as exc:  # e.g. a part replaced by a link to a file elsewhere
            self._con.close()
            raise StoreError(f"a file of the store lies outside {tables}: {_detail(exc)}") from exc
        except duckdb.Error as exc:
            self._con.close()
            raise StoreError(f"cannot open the store's views: {_first_line(exc)}") from exc

    def close(self) -> None:
        self._con.close()

    def statement_types(self, sql: str) -> list[tuple[str, str]]:
        """(DuckDB statement type, text) of each statement in ``sql``, from DuckDB's own parser."""
        try:
            return [(s.type.name, s.query) for s in self._con.extract_statements(sql)]
        except duckdb.Error as exc:
            raise UsageError(f"SQL {_first_line(exc).removeprefix('Parser Error: ')}") from exc

    def query(self, sql: str, params: list[Any] | None = None) -> pa.Table:
        """Run one (already checked) statement; the result as an Arrow table."""
        try:
            return self._con.sql(sql, params=params).to_arrow_table()
        except duckdb.Error as exc:
            raise self._translate(type(exc), _first_line(exc)) from exc

    def stream(self, sql: str, params: list[Any] | None = None, *, batch_rows: int) -> pa.RecordBatchReader:
        """Run one (already checked) statement; its rows as Arrow record batches of up to ``batch_rows``,
        produced as they are read (DuckDB's streaming result), so memory holds a batch, not the result. Errors
        met while reading are translated as :meth:`query`'s; a closed connection ends the reader."""
        try:
            reader = self._con.sql(sql, params=params).to_arrow_reader(batch_rows)
        except duckdb.Error as exc:
            raise self._translate(type(exc), _first_line(exc)) from exc

        def batches() -> Iterator[pa.RecordBatch]:
            try:
                yield from reader
            except (OSError, pa.ArrowException) as exc:  # DuckDB's errors, as Arrow's stream hands them on
                message = _first_line(exc)
                raise self._translate(_STREAM_KINDS.get(message.split(":", 1)[0], duckdb.Error), message) from exc

        return pa.RecordBatchReader.from_batches(reader.schema, batches())

    def _translate(self, kind: type[duckdb.Error], message: str) -> Exception:
        """Our error for DuckDB's error ``kind`` with first line ``message``."""
        if issubclass(kind, duckdb.CatalogException):
            return self._unknown(message)
        if issubclass(kind, duckdb.IOException):
            return StaleError(message)
        if issubclass(kind, duckdb.PermissionException):
            return SandboxError(f"not allowed: {message.split(': ', 1)[-1]} (SQL reads only the store's views)")
        return UsageError(message)

    def relation(self, view: str) -> duckdb.DuckDBPyRelation:
        """A lazy DuckDB relation over one view."""
        if view not in self.views:
            raise NotFoundError(f"no view named {view}; views are: {', '.join(self.views)}")
        return self._con.table(view)

    def _unknown(self, message: str) -> Exception:
        match = re.search(r"Table with name (\S+) does not exist", message)
        if match:
            return NotFoundError(f"no view named {match.group(1)}; views are: {', '.join(self.views)}")
        return UsageError(message)


def _sandbox(con: duckdb.DuckDBPyConnection, *, tables: Path, temp_dir: Path) -> None:
    """DuckDB's own file sandbox ("Securing DuckDB" in its docs), set before any view exists.

    ``enable_external_access = false`` refuses every file, URL, ATTACH, COPY, INSTALL and external LOAD
    except below ``allowed_directories`` (checked on the resolved path, so a link below ``tables/`` to a
    file elsewhere is refused) and the ``temp_directory``, which DuckDB keeps readable for its own spill
    files: by default ``.tmp`` under the working directory, so it is moved into the data home. No extension
    is installed or loaded on demand, and ``lock_configuration`` refuses any later ``SET`` or ``RESET``.
    """
    allowed = str(tables.resolve()) + os.sep
    for statement in (f"SET temp_directory = {_sql_string(str(temp_dir.resolve()))}",
                      f"SET allowed_directories = [{_sql_string(allowed)}]",
                      "SET allowed_paths = []",
                      "SET autoinstall_known_extensions = false",
                      "SET autoload_known_extensions = false",
                      "SET allow_community_extensions = false",
                      "SET enable_external_access = false",
                      "SET lock_configuration = true"):
        _exec(con, statement)


def _detail(exc: duckdb.Error) -> str:
    """DuckDB's message without its ``Permission Error:`` prefix."""
    return _first_line(exc).split(": ", 1)[-1]


class SandboxError(UsageError, StoreError):
    """SQL the store refuses: a statement that is not read-only, or a file outside the store's tables.

    A :class:`UsageError` (exit code 2, the user can change the query) and a :class:`StoreError`."""


class StaleError(StoreError):
    """A Parquet file named by the manifest went away (a newer index generation replaced it): reopen."""
