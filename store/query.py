"""Read-only SQL over a data home's store: the Python API behind ``drivelog sql``, ``runs`` and ``episodes``.

::

    from drivelog.store import open_store

    with open_store("drivelog-data") as store:
        table = store.sql("SELECT outcome, count(*) AS n FROM episodes GROUP BY outcome")  # pyarrow.Table
        for batch in store.stream("SELECT * FROM actors"):  # pyarrow.RecordBatch after batch, bounded memory
            ...
        ego = store.table("ego")                       # a whole view as Arrow
        rel = store.relation("actors")                 # a lazy DuckDB relation (.filter(), .aggregate())

Views: ``runs``, ``episodes``, ``files`` (catalog), ``ego``, ``actors``, ``tls``, ``events`` (one row per
record, with ``run_id`` and ``scenario``), ``train_iterations`` and ``evaluations`` (whatever Parquet files
trainers and evaluators left under ``tables/``; empty until then). A :class:`Store` reads the generation
published when it was opened (or last :meth:`Store.refresh`-ed); it never opens ``catalog.duckdb``, so it
works while an index runs.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pyarrow as pa

from drivelog.closing import Closing
from drivelog.errors import NotFoundError, StoreError, UsageError
from drivelog.store.catalog import QueryConnection, SandboxError, StaleError, ViewSpec
from drivelog.store.channels import ALL_CHANNELS
from drivelog.store.external_views import EXTERNAL_SCHEMAS
from drivelog.store.home import Home
from drivelog.store.tables import (
    CATALOG_SCHEMAS,
    CHANNEL_SCHEMAS,
    EXTERNAL_VIEWS,
    STORE_VERSION,
    TMP_SUFFIX,
    read_manifest,
)

CATALOG_VIEWS = ("runs", "episodes", "files")
VIEWS: tuple[str, ...] = (*CATALOG_VIEWS, *(c.table for c in ALL_CHANNELS), *EXTERNAL_VIEWS)
"""Every view a :class:`Store` offers, in this order."""
ALLOWED_STATEMENTS = ("SELECT", "WITH", "EXPLAIN", "DESCRIBE", "SHOW", "SUMMARIZE")
_RETRIES = 3
STREAM_BATCH_ROWS = 16_384
"""Rows per record batch of :meth:`Store.stream` (``drivelog sql`` turns them into text 4,096 rows at a time)."""


def check_read_only(con: QueryConnection, sql: str) -> str:
    """Return ``sql`` if it is one read-only statement (DuckDB's parser decides); else raise UsageError
    (:class:`SandboxError` for a statement that is not read-only).

    Kept under DuckDB's file sandbox because that one guards files, not the in-memory database: without
    this check ``DROP VIEW``, ``CREATE``, ``ATTACH ':memory:'`` or ``LOAD json`` would still run."""
    statements = con.statement_types(sql)
    if not statements:
        raise UsageError("no SQL statement given")
    if len(statements) > 1:
        raise UsageError(f"one statement at a time, got {len(statements)}")
    kind, text = statements[0]
    if kind == "EXPLAIN":  # EXPLAIN [ANALYZE] runs the statement it explains: check that one too
        inner = re.sub(r"^\s*EXPLAIN\s+(ANALY[SZ]E\s+)?", "", text, flags=re.IGNORECASE)
        inner_kinds = [k for k, _ in con.statement_types(inner)] if inner.strip() else []
        if inner_kinds != ["SELECT"]:
            raise SandboxError("the store is read-only: EXPLAIN only a SELECT")
    elif kind != "SELECT":
        raise SandboxError(f"the store is read-only: {kind} statements are not allowed "
                           f"(only {', '.join(ALLOWED_STATEMENTS)})")
    return sql


class Store(Closing):
    """The store of one data home, read-only. Use as a context manager, or call :meth:`close`."""

    def __init__(self, home: Home) -> None:
        self.home = home
        if not home.root.is_dir():
            raise NotFoundError(f"no data home at {home.root}", flag="--home")
        self._con: QueryConnection | None = None
        self.generation = 0
        self.refresh()

    def close(self) -> None:
        if self._con is not None:
            self._con.close()
            self._con = None

    @property
    def views(self) -> tuple[str, ...]:
        return VIEWS

    @property
    def indexed(self) -> bool:
        """True once an index has published something in this home."""
        return self.generation > 0

    def refresh(self) -> None:
        """Re-read the published manifest (see the newest index generation)."""
        for attempt in range(_RETRIES):
            try:
                specs = self._specs()
                con = QueryConnection(specs, tables=self.home.tables, temp_dir=self.home.sql_tmp)
                break
            except StaleError:
                if attempt == _RETRIES - 1:
                    raise
        self.close()
        self._con = con

    def _specs(self) -> dict[str, ViewSpec]:
        tables = self.home.tables
        manifest = read_manifest(tables)
        if manifest is not None and manifest.store_version.split(".")[0] != STORE_VERSION.split(".")[0]:
            raise StoreError(f"the store in {self.home.root} has version {manifest.store_version}, this "
                             f"drivelog reads {STORE_VERSION}; run: drivelog index --force")
        self.generation = manifest.generation if manifest else 0
        specs: dict[str, ViewSpec] = {}
        for name in CATALOG_VIEWS:
            files = [str(tables / manifest.catalog[name])] if manifest and name in manifest.catalog else []
            specs[name] = ViewSpec(schema=CATALOG_SCHEMAS[name], files=files)
        for channel in ALL_CHANNELS:
            files = [str(tables / p) for p in manifest.parts.get(channel.value, [])] if manifest else []
            specs[channel.table] = ViewSpec(schema=CHANNEL_SCHEMAS[channel], files=files, hive=True)
        for name in EXTERNAL_VIEWS:
            specs[name] = ViewSpec(schema=EXTERNAL_SCHEMAS[name], files=_external_files(tables / name))
        return specs

    @property
    def con(self) -> QueryConnection:
        if self._con is None:
            raise StoreError("the store is closed")
        return self._con

    def sql(self, query: str, params: list[Any] | None = None) -> pa.Table:
        """Run one read-only statement (SELECT, WITH, EXPLAIN, DESCRIBE, SHOW, SUMMARIZE) into Arrow.

        ``params`` fill ``?`` placeholders. Raises :class:`SandboxError` (a :class:`UsageError` and a
        :class:`StoreError`) for a statement that writes or reads a file outside the store's tables,
        :class:`UsageError` for malformed SQL and :class:`NotFoundError` for an unknown view (the message
        lists the views).
        """
        check_read_only(self.con, query)
        for attempt in range(_RETRIES):
            try:
                return self.con.query(query, params)
            except StaleError:  # the index replaced files under this generation: read the newer one
                if attempt == _RETRIES - 1:
                    raise
                self.refresh()
        raise AssertionError("unreachable")

    def stream(self, query: str, params: list[Any] | None = None, *,
               batch_rows: int = STREAM_BATCH_ROWS) -> pa.RecordBatchReader:
        """:meth:`sql` as Arrow record batches of up to ``batch_rows`` rows, read from DuckDB as they are
        consumed: memory holds a few batches and DuckDB's own buffers, whatever the result's size (10M rows in
        ``drivelog sql`` took 1.5-3 GB materialised). Read it before the store closes.
        Raises as :meth:`sql` does, when it starts or while it is read (an index replacing files meanwhile:
        :class:`StaleError`; only the start is retried, as nothing was handed out yet)."""
        check_read_only(self.con, query)
        for attempt in range(_RETRIES):
            try:
                return self.con.stream(query, params, batch_rows=batch_rows)
            except StaleError:
                if attempt == _RETRIES - 1:
                    raise
                self.refresh()
        raise AssertionError("unreachable")

    def table(self, view: str) -> pa.Table:
        """A whole view as an Arrow table."""
        self._check_view(view)
        return self.sql(f"SELECT * FROM {view}")

    def relation(self, view: str) -> Any:
        """A lazy DuckDB relation over ``view`` (``.filter()``, ``.aggregate()``, ``.to_arrow_table()``)."""
        self._check_view(view)
        return self.con.relation(view)

    def _check_view(self, view: str) -> None:
        if view not in VIEWS:
            raise NotFoundError(f"no view named {view}; views are: {', '.join(VIEWS)}")


def _external_files(folder: Path) -> list[str]:
    """The Parquet files below ``folder``; links to files outside it are left out (the sandbox refuses them,
    and one would make the whole store fail to open)."""
    if not folder.is_dir():
        return []
    inside = folder.resolve()
    return sorted(str(p) for p in folder.rglob("*.parquet")
                  if not p.name.startswith(".") and not p.name.endswith(TMP_SUFFIX)
                  and p.resolve().is_relative_to(inside))


def open_store(home: Home | Path | str) -> Store:
    """Open a data home's store for reading (see the module docstring)."""
    return Store(home if isinstance(home, Home) else Home(Path(home)))
