"""drivelog.store: the data contract, run files, metrics, and the SQL store over indexed runs.

The store's Python API (imported lazily, so ``from drivelog.store import codec`` stays light)::

    from drivelog.store import open_store, index_runs, Home

    index_runs(Home(Path("drivelog-data")))                    # MCAP -> Parquet + catalog (incremental)
    with open_store("drivelog-data") as store:
        store.sql("SELECT outcome, count(*) FROM episodes GROUP BY 1")   # -> pyarrow.Table
        store.table("runs")                                   # a whole view as Arrow
        store.relation("actors").filter("speed_mps > 10")     # a lazy DuckDB relation

See ``docs/store.md`` for the views, their columns and the layout on disk.
"""

from __future__ import annotations

from drivelog.lazy import exports

_LAZY = {
    "open_store": "drivelog.store.query",
    "Store": "drivelog.store.query",
    "VIEWS": "drivelog.store.query",
    "check_read_only": "drivelog.store.query",
    "SandboxError": "drivelog.store.catalog",
    "index_runs": "drivelog.store.indexer",
    "IndexConfig": "drivelog.store.indexer",
    "IndexReport": "drivelog.store.indexer",
    "FileResult": "drivelog.store.indexer",
    "STORE_VERSION": "drivelog.store.tables",
    "Home": "drivelog.store.home",
}

__getattr__, __all__ = exports(__name__, _LAZY)
