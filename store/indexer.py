"""``drivelog index``: turn run files into Parquet parts and catalog rows, incrementally and idempotently.

For each file: skip it when its size and mtime (or, when those changed, its sha256) match the ``files``
catalog; otherwise read it (a truncated file through :func:`~drivelog.store.mcap_io.salvage`, keeping its
complete episodes), write its parts under new names, then commit: one short ``catalog.duckdb`` transaction
replaces the run's rows, and a new manifest (one rename) makes the new parts and catalog snapshots visible to
readers at once. Files of older generations are deleted once two newer manifests exist, so a query that
started on an old generation finishes on it (or retries on the new one).

One index runs per data home at a time (``<home>/.index.lock``); readers never wait for it.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from drivelog.errors import DrivelogError, FormatError, NotFoundError, StoreError, TruncatedError
from drivelog.store.builder import BuiltRun, RunBuilder, now_us
from drivelog.store.catalog import CatalogWriter
from drivelog.store.home import Home
from drivelog.store.mcap_io import RECOVERED_METADATA, RUN_METADATA, RunFile, salvage
from drivelog.store.mcap_scan import scan_messages
from drivelog.store.tables import (
    CATALOG_DIR,
    CATALOG_SCHEMAS,
    FILES_SCHEMA,
    MANIFEST,
    PARTS_SCHEMA,
    STORE_VERSION,
    Manifest,
    garbage_collect,
    read_manifest,
    rows_table,
    snapshot_path,
    write_json,
    write_table,
)

STATUSES = ("indexed", "unchanged", "incomplete", "duplicate", "failed")


@dataclass(frozen=True, kw_only=True)
class IndexConfig:
    """How ``drivelog index`` runs."""

    force: bool = False
    """Re-read every file, even unchanged ones (after a store upgrade, or to check)."""
    lock_timeout_s: float = 120.0
    """How long to wait for another index of the same data home to finish (s)."""
    batch_ticks: int = 2048
    """Ticks decoded per Arrow batch (memory per channel ~ batch × actors per tick)."""
    commit_interval_s: float = 5.0
    """Publish a new generation at most this often while indexing many files (s); always at the end. A
    commit costs ~0.2 s (open catalog.duckdb, one transaction, three snapshots, the manifest)."""


@dataclass(frozen=True, kw_only=True)
class FileResult:
    """What happened to one file. ``status`` is one of :data:`STATUSES`."""

    path: Path
    status: str
    run_id: str = ""
    episodes: int = 0
    ticks: int = 0
    actor_states: int = 0
    size_bytes: int = 0
    wall_s: float = 0.0
    message: str = ""


@dataclass
class IndexReport:
    """Every file's result, in the order they were indexed, and the generation now published."""

    results: list[FileResult] = field(default_factory=list)
    generation: int = 0
    wall_s: float = 0.0

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.results)

    @property
    def actor_states(self) -> int:
        return sum(r.actor_states for r in self.results if r.status in ("indexed", "incomplete"))

    @property
    def exit_code(self) -> int:
        """2 when a file was not a drivelog recording, 1 when one was incomplete or a duplicate, else 0."""
        if self.count("failed"):
            return 2
        return 1 if self.count("incomplete") or self.count("duplicate") else 0


FileCallback = Callable[[FileResult], None]


@contextmanager
def index_lock(home: Home, timeout_s: float) -> Iterator[None]:
    """Hold ``<home>/.index.lock`` (one index per data home); :class:`StoreError` after ``timeout_s``."""
    home.root.mkdir(parents=True, exist_ok=True)
    with open(home.root / ".index.lock", "a+") as f:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise StoreError(f"another drivelog index is running on {home.root}") from None
                time.sleep(0.1)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def find_files(home: Home, paths: Sequence[Path] | None) -> list[Path]:
    """The run files to index: ``paths`` (files, or folders searched for ``*.mcap``), else the home's runs."""
    if not paths:
        return sorted(home.runs.glob("*.mcap")) if home.runs.is_dir() else []
    found: list[Path] = []
    for path in paths:
        found += sorted(path.rglob("*.mcap")) if path.is_dir() else [path]
    return found


def index_runs(home: Home, paths: Sequence[Path] | None = None, config: IndexConfig = IndexConfig(), *,
               on_file: FileCallback | None = None) -> IndexReport:
    """Index ``paths`` (default: every ``*.mcap`` under the home's ``runs/``) into the home's store."""
    started = time.perf_counter()
    home.tables.mkdir(parents=True, exist_ok=True)
    report = IndexReport()
    with index_lock(home, config.lock_timeout_s):
        state = _State.load(home)
        last_publish = time.monotonic()
        for path in find_files(home, paths):
            result = _index_file(home, path, state, config)
            report.results.append(result)
            if on_file:
                on_file(result)
            if state.pending and time.monotonic() - last_publish >= config.commit_interval_s:
                state.commit(home)
                last_publish = time.monotonic()
        state.commit(home)
        report.generation = state.generation
    report.wall_s = time.perf_counter() - started
    return report


@dataclass
class _State:
    """The catalog as the indexer knows it, plus what waits for the next commit."""

    files: dict[str, dict[str, Any]]
    run_paths: dict[str, str]
    generation: int
    manifest: Manifest | None
    pending: list[tuple[BuiltRun | None, dict[str, Any], str | None]] = field(default_factory=list)
    """(built run or None for a files-row-only change, files row, run id the path held before)."""

    @classmethod
    def load(cls, home: Home) -> _State:
        manifest = read_manifest(home.tables)
        with CatalogWriter(home.catalog) as cat:
            if cat.meta("store_version") not in (None, STORE_VERSION) and \
                    str(cat.meta("store_version")).split(".")[0] != STORE_VERSION.split(".")[0]:
                cat.reset()
            files = {row["path"]: row for row in cat.rows("files")}
            run_paths = {row["run_id"]: row["path"] for row in cat.rows("runs")}
            state = cls(files, run_paths, cat.generation(), manifest)
            if manifest is None or manifest.generation != state.generation:
                state._publish(home, cat)  # a crash between commit and publish, or a fresh home
        return state

    def commit(self, home: Home) -> None:
        if not self.pending:
            return
        built = [b for b, _row, _old in self.pending if b is not None]
        files = rows_table(FILES_SCHEMA, [row for _b, row, _old in self.pending])
        parts = rows_table(PARTS_SCHEMA, [p for b in built for p in b.parts])
        new = {"runs": _concat([b.runs for b in built], "runs"),
               "episodes": _concat([b.episodes for b in built], "episodes"), "parts": parts, "files": files}
        new_ids = {b.run_id for b in built}
        drop = {old for b, _row, old in self.pending if b is not None and old and old not in new_ids}
        with CatalogWriter(home.catalog) as cat:
            self.generation = cat.commit(new, drop_runs=drop)
            self._publish(home, cat)
        self.pending.clear()

    def _publish(self, home: Home, cat: CatalogWriter) -> None:
        generation = cat.generation()
        snapshots = {}
        for name in ("runs", "episodes", "files"):
            snapshots[name] = snapshot_path(name, generation)
            write_table(cat.table(name), home.tables / snapshots[name])
        parts: dict[str, list[str]] = {}
        for row in cat.table("parts").to_pylist():
            parts.setdefault(row["channel"], []).append(row["path"])
        manifest = Manifest(generation=generation, catalog=snapshots, parts=parts)
        write_json(manifest.to_json(), home.tables / CATALOG_DIR / MANIFEST)
        keep = manifest.referenced() | (self.manifest.referenced() if self.manifest else set())
        garbage_collect(home.tables, keep)
        self.manifest, self.generation = manifest, generation


def _concat(tables: list[pa.Table], name: str) -> pa.Table:
    return pa.concat_tables(tables) if tables else CATALOG_SCHEMAS[name].empty_table()


def _file_row(path: str, stat: os.stat_result, sha: str, run_id: str, status: str, message: str,
              wall_s: float) -> dict[str, Any]:
    return {"path": path, "size_bytes": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": sha,
            "run_id": run_id, "status": status, "message": message, "indexed_at": now_us(), "index_s": wall_s,
            "store_version": STORE_VERSION}


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _index_file(home: Home, path: Path, state: _State, config: IndexConfig) -> FileResult:
    started = time.perf_counter()
    key = str(path.resolve())
    try:
        stat = path.stat()
        if not path.is_file():
            raise FormatError(f"{path} is not a file")
    except FileNotFoundError:
        return FileResult(path=path, status="failed", message=f"no such file: {path}")
    known = state.files.get(key)
    same_stat = known and (known["size_bytes"], known["mtime_ns"]) == (stat.st_size, stat.st_mtime_ns)
    if known and same_stat and not config.force:
        return _unchanged(path, known, stat)
    try:
        sha = _sha256(path)
        if known and not config.force and known["sha256"] == sha:  # touched, not changed
            state.pending.append((None, {**known, "mtime_ns": stat.st_mtime_ns}, None))
            return _unchanged(path, known, stat)
        built = _build(home, path, sha, config)
    except DrivelogError as exc:
        return FileResult(path=path, status="failed", size_bytes=stat.st_size, message=str(exc))
    owner = state.run_paths.get(built.run_id)
    if owner and owner != key and Path(owner).exists():
        for part in built.parts:
            (home.tables / part["path"]).unlink(missing_ok=True)
        return FileResult(path=path, status="duplicate", run_id=built.run_id, size_bytes=stat.st_size,
                          message=f"run {built.run_id} is already indexed from {owner}; skipped")
    wall = time.perf_counter() - started
    status = "indexed" if built.complete else "incomplete"
    message = "" if built.complete else _incomplete_message(built)
    row = _file_row(key, stat, sha, built.run_id, status, message, wall)
    state.pending.append((built, row, known["run_id"] if known else None))
    state.files[key], state.run_paths[built.run_id] = row, key
    episodes = built.episodes.num_rows
    return FileResult(path=path, status=status, run_id=built.run_id, episodes=episodes, ticks=built.ticks,
                      actor_states=built.actor_states, size_bytes=stat.st_size, wall_s=wall, message=message)


def _unchanged(path: Path, known: dict[str, Any], stat: os.stat_result) -> FileResult:
    return FileResult(path=path, status="unchanged", run_id=known["run_id"], size_bytes=stat.st_size)


def _incomplete_message(built: BuiltRun) -> str:
    dropped = (f"; dropped the unfinished episode(s) {built.dropped_episodes}"
               if built.dropped_episodes else "")
    return f"incomplete recording: indexed {built.episodes.num_rows} complete episode(s){dropped}"


def _build(home: Home, path: Path, sha: str, config: IndexConfig) -> BuiltRun:
    """Read one file into committed parts and catalog rows (not yet visible)."""
    try:
        with RunFile(path) as run:
            info, metadata = run.run_info(), run.metadata()
        messages: Any = scan_messages(path)
        complete_file = True
    except TruncatedError:
        found = salvage(path)
        metadata = {m.name: dict(m.metadata) for m in found.metadata}
        if RUN_METADATA not in metadata:
            raise FormatError(f"{path} is truncated before its run metadata: nothing to index") from None
        info = {k: _maybe_json(v) for k, v in metadata[RUN_METADATA].items()}
        topics = {cid: ch.topic for cid, ch in found.channels.items()}
        messages = ((topics[m.channel_id], m.log_time, m.data) for m in found.messages)
        complete_file = False
    except NotFoundError:
        raise
    if "run_id" not in info:
        raise FormatError(f"{path}: {RUN_METADATA} metadata has no run_id")
    builder = RunBuilder(home.tables, info, source=path.resolve(), sha256=sha, batch_ticks=config.batch_ticks)
    try:
        builder.feed(messages)
        return builder.finish(complete_file=complete_file, recovered=RECOVERED_METADATA in metadata)
    except BaseException:
        builder.abort()
        raise


def _maybe_json(value: str) -> Any:
    import json

    try:
        return json.loads(value)
    except ValueError:
        return value
