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

import enum
import hashlib
import os
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import pyarrow as pa

from drivelog.errors import DrivelogError, FormatError, TruncatedError
from drivelog.store.builder import BuiltRun, RunBuilder, now_us
from drivelog.store.catalog import CatalogWriter
from drivelog.store.home import Home, index_lock, relocated, unwritable
from drivelog.store.mcap_io import RECOVERED_METADATA, RUN_METADATA, RunFile, decode_metadata, salvage
from drivelog.store.mcap_scan import compiled, scan_chunks, scan_messages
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
    remove_stale_temps,
    rows_table,
    snapshot_path,
    write_json,
    write_table,
)


class FileStatus(enum.StrEnum):
    """What indexing did with one file (the ``files`` table's ``status``; a str, so SQL and JSON see the name)."""

    INDEXED = "indexed"
    UNCHANGED = "unchanged"
    """Indexed before with the same size, mtime and hash: nothing to do."""
    INCOMPLETE = "incomplete"
    """A torn recording: its complete episodes are indexed, the unfinished one dropped."""
    DUPLICATE = "duplicate"
    """Another file of the same run id is indexed already."""
    FAILED = "failed"


@dataclass(frozen=True, kw_only=True)
class IndexConfig:
    """How ``drivelog index`` runs."""

    force: bool = False
    """Re-read every file, even unchanged ones (after a store upgrade, or to check)."""
    lock_timeout_s: float = 120.0
    """How long to wait for another index of the same data home to finish (s)."""
    batch_ticks: int = 2048
    """Ticks decoded per Arrow batch (memory per channel ~ batch × actors per tick)."""
    jobs: int = 1
    """Worker processes reading files in parallel (1: read in this process)."""
    compiled: bool = True
    """Read chunks with the compiled chunk walk (``drivelog.store._chunkwalk``) when it is installed; False:
    the pure-Python path (same parts, byte for byte; slower)."""
    commit_interval_s: float = 5.0
    """Publish a new generation at most this often while indexing many files (s); always at the end. A
    commit costs ~0.2 s (open catalog.duckdb, one transaction, three snapshots, the manifest)."""


@dataclass(frozen=True, kw_only=True)
class FileResult:
    """What happened to one file. ``status`` is a :class:`FileStatus`."""

    path: Path
    status: FileStatus
    run_id: str = ""
    episodes: int = 0
    ticks: int = 0
    actor_states: int = 0
    size_bytes: int = 0
    wall_s: float = 0.0
    message: str = ""
    exit_code: int = 0
    """For a failed file: 2 when the file is bad (missing, unreadable, not MCAP, not a drivelog recording,
    damaged), 1 when it is a recording the store cannot hold (a value past its column's range)."""


@dataclass
class IndexReport:
    """Every file's result, in the order they were indexed, and the generation now published."""

    results: list[FileResult] = field(default_factory=list)
    generation: int = 0
    wall_s: float = 0.0

    def count(self, status: FileStatus) -> int:
        return sum(r.status == status for r in self.results)

    @property
    def actor_states(self) -> int:
        return sum(r.actor_states for r in self.results if r.status in (FileStatus.INDEXED, FileStatus.INCOMPLETE))

    @property
    def exit_code(self) -> int:
        """2 when a file was bad (not a drivelog recording, damaged), 1 when one failed otherwise (one the store
        cannot hold), was incomplete or a duplicate, else 0."""
        failed = max((r.exit_code for r in self.results if r.status == FileStatus.FAILED), default=0)
        if failed:
            return failed
        return 1 if self.count(FileStatus.INCOMPLETE) or self.count(FileStatus.DUPLICATE) else 0


FileCallback = Callable[[FileResult], None]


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
    """Index ``paths`` (default: every ``*.mcap`` under the home's ``runs/``) into the home's store.

    Files are read by ``config.jobs`` worker processes (or in this one); results are committed here, in
    the order of the files, and ``on_file`` is called for each.
    """
    started = time.perf_counter()
    try:
        home.tables.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise unwritable(home, exc) from exc
    report = IndexReport()
    with index_lock(home, config.lock_timeout_s):
        remove_stale_temps(home.tables)  # the lock is ours: no other index writes here
        state = _State.load(home)
        files = find_files(home, paths)
        looks = [_examine(path, state, config) for path in files]
        todo = [(home, path, look.known_sha, config)
                for path, look in zip(files, looks) if look.result is None]
        with _reader(config.jobs, len(todo)) as read:
            reads = read(todo)
            last_publish = time.monotonic()
            for path, look in zip(files, looks):
                result = look.result or _settle(home, path, look, next(reads), state)
                report.results.append(result)
                if on_file:
                    on_file(result)
                if state.pending and time.monotonic() - last_publish >= config.commit_interval_s:
                    state.commit(home)
                    last_publish = time.monotonic()
        state.commit(home)
        state.collect(home)
        report.generation = state.generation
    report.wall_s = time.perf_counter() - started
    return report


@contextmanager
def _reader(jobs: int, files: int) -> Iterator[Callable[[list[tuple[Any, ...]]], Iterator[_Read]]]:
    """A function mapping :func:`_read` over argument tuples, in order: in this process or in workers."""
    if jobs <= 1 or files <= 1:
        yield lambda todo: (_read(*args) for args in todo)
        return
    with ProcessPoolExecutor(max_workers=min(jobs, files), mp_context=get_context("spawn")) as pool:
        yield lambda todo: pool.map(_read, *zip(*todo))


@dataclass
class _State:
    """The catalog as the indexer knows it, plus what waits for the next commit."""

    home: Home
    files: dict[str, dict[str, Any]]
    """``files`` rows by path (:meth:`Home.catalog_path`)."""
    run_paths: dict[str, str]
    generation: int
    manifest: Manifest | None
    pending: list[tuple[BuiltRun | None, dict[str, Any], str | None]] = field(default_factory=list)
    """(built run or None for a files-row-only change, files row, run id the path held before)."""
    previous: Manifest | None = None
    published: bool = False

    @classmethod
    def load(cls, home: Home) -> _State:
        manifest = read_manifest(home.tables)
        with CatalogWriter(home.catalog) as cat:
            version = cat.meta("store_version")
            if version and version.split(".")[0] != STORE_VERSION.split(".")[0]:
                cat.reset()  # another major version: rebuild from the run files
            cat.rename_paths(relocated(home, cat.rows("files")))  # absolute paths of a catalog before 1.2
            files = {row["path"]: row for row in cat.rows("files")}
            run_paths = {row["run_id"]: row["path"] for row in cat.rows("runs")}
            state = cls(home, files, run_paths, cat.generation(), manifest)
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
        self.previous, self.manifest, self.generation = self.manifest, manifest, generation
        self.published = True

    def collect(self, home: Home) -> None:
        """Delete our files that neither the newest nor the previous manifest names (at the end of an index,
        when no worker is writing parts that are not committed yet)."""
        if self.published and self.manifest is not None:
            keep = self.manifest.referenced() | (self.previous.referenced() if self.previous else set())
            garbage_collect(home.tables, keep)


def _concat(tables: list[pa.Table], name: str) -> pa.Table:
    return pa.concat_tables(tables) if tables else CATALOG_SCHEMAS[name].empty_table()


def _file_row(path: str, stat: os.stat_result, sha: str, run_id: str, status: FileStatus, message: str,
              wall_s: float) -> dict[str, Any]:
    return {"path": path, "size_bytes": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": sha,
            "run_id": run_id, "status": status, "message": message, "indexed_at": now_us(), "index_s": wall_s,
            "store_version": STORE_VERSION}


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@dataclass(frozen=True, slots=True)
class _Look:
    """What the catalog says about a file before reading it: a final result, or the facts to read it."""

    result: FileResult | None
    key: str = ""
    stat: os.stat_result | None = None
    known: dict[str, Any] | None = None
    known_sha: str | None = None


@dataclass(frozen=True, slots=True)
class _Read:
    """What reading a file gave (in a worker process or this one)."""

    sha: str
    built: BuiltRun | None
    error: str
    wall_s: float
    exit_code: int = 0
    """The error's exit code (:attr:`FileResult.exit_code`)."""


def _examine(path: Path, state: _State, config: IndexConfig) -> _Look:
    key = state.home.catalog_path(path)
    try:
        stat = path.stat()
    except FileNotFoundError:
        return _Look(FileResult(path=path, status=FileStatus.FAILED, message=f"no such file: {path}",
                                exit_code=2))
    except OSError as exc:
        return _Look(FileResult(path=path, status=FileStatus.FAILED, message=f"cannot read {path}: {exc.strerror}",
                                exit_code=2))
    if not path.is_file():
        return _Look(FileResult(path=path, status=FileStatus.FAILED, message=f"{path} is not a file",
                                exit_code=2))
    known = state.files.get(key)
    same_stat = known and (known["size_bytes"], known["mtime_ns"]) == (stat.st_size, stat.st_mtime_ns)
    if known and same_stat and not config.force:
        return _Look(_unchanged(path, known, stat))
    return _Look(None, key, stat, known, known["sha256"] if known and not config.force else None)


def _read(home: Home, path: Path, known_sha: str | None, config: IndexConfig) -> _Read:
    """Hash the file and, unless it is the content already indexed, build its parts and rows."""
    started = time.perf_counter()
    try:
        sha = _sha256(path)
        built = None if sha == known_sha else _build(home, path, sha, config)
    except DrivelogError as exc:
        return _Read("", None, str(exc), time.perf_counter() - started, exc.exit_code)
    except OSError as exc:
        return _Read("", None, f"cannot read {path}: {exc.strerror}", time.perf_counter() - started, 2)
    return _Read(sha, built, "", time.perf_counter() - started)


def _settle(home: Home, path: Path, look: _Look, read: _Read, state: _State) -> FileResult:
    """Queue what a read produced for the next commit (or report why not)."""
    assert look.stat is not None
    stat, known, key, built = look.stat, look.known, look.key, read.built
    if read.error:
        return FileResult(path=path, status=FileStatus.FAILED, size_bytes=stat.st_size, message=read.error,
                          exit_code=read.exit_code)
    if built is None:  # touched, not changed
        assert known is not None
        state.pending.append((None, {**known, "mtime_ns": stat.st_mtime_ns}, None))
        return _unchanged(path, known, stat)
    owner = state.run_paths.get(built.run_id)
    if owner and owner != key and home.catalog_file(owner).exists():
        for part in built.parts:
            (home.tables / part["path"]).unlink(missing_ok=True)
        return FileResult(path=path, status=FileStatus.DUPLICATE, run_id=built.run_id, size_bytes=stat.st_size,
                          message=f"run {built.run_id} is already indexed from {home.catalog_file(owner)}; "
                                  "skipped")
    status = FileStatus.INDEXED if built.complete else FileStatus.INCOMPLETE
    message = "" if built.complete else _incomplete_message(built)
    row = _file_row(key, stat, read.sha, built.run_id, status, message, read.wall_s)
    state.pending.append((built, row, known["run_id"] if known else None))
    state.files[key], state.run_paths[built.run_id] = row, key
    return FileResult(path=path, status=status, run_id=built.run_id, episodes=built.episodes.num_rows,
                      ticks=built.ticks, actor_states=built.actor_states, size_bytes=stat.st_size,
                      wall_s=read.wall_s, message=message)


def _unchanged(path: Path, known: dict[str, Any], stat: os.stat_result) -> FileResult:
    return FileResult(path=path, status=FileStatus.UNCHANGED, run_id=known["run_id"], size_bytes=stat.st_size)


def _incomplete_message(built: BuiltRun) -> str:
    dropped = (f"; dropped the unfinished episode(s) {built.dropped_episodes}"
               if built.dropped_episodes else "")
    return f"incomplete recording: indexed {built.episodes.num_rows} complete episode(s){dropped}"


def _build(home: Home, path: Path, sha: str, config: IndexConfig) -> BuiltRun:
    """Read one file into committed parts and catalog rows (not yet visible)."""
    try:
        with RunFile(path) as run:
            info, metadata = run.run_info(), run.metadata()
        kernels = compiled() if config.compiled else None
        messages: Any = scan_chunks(path, kernels.walk) if kernels else scan_messages(path)
        complete_file = True
    except TruncatedError:
        found = salvage(path)
        metadata = {m.name: dict(m.metadata) for m in found.metadata}
        if RUN_METADATA not in metadata:
            raise FormatError(f"{path} is truncated before its run metadata: nothing to index") from None
        info = decode_metadata(metadata[RUN_METADATA])
        topics = {cid: ch.topic for cid, ch in found.channels.items()}
        messages = ((topics[m.channel_id], m.log_time, m.data) for m in found.messages)
        complete_file, kernels = False, None
    if "run_id" not in info:
        raise FormatError(f"{path}: {RUN_METADATA} metadata has no run_id")
    tag = hashlib.sha256(f"{path.resolve()}\0{sha}".encode()).hexdigest()  # place and content: copies get own parts
    builder = RunBuilder(home.tables, info, source=home.catalog_path(path), tag=tag,
                         batch_ticks=config.batch_ticks)
    try:
        if kernels:
            builder.feed_chunks(messages, kernels)
        else:
            builder.feed(messages)
        return builder.finish(complete_file=complete_file, recovered=RECOVERED_METADATA in metadata)
    except BaseException:
        builder.abort()
        raise

