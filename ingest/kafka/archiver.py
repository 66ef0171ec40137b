"""The archiver: consume drivelog's Kafka topics and write one MCAP file per run, exactly once.

At-least-once consumption, exactly-once files: each batch is validated, appended to the run's spool part file
(:mod:`drivelog.ingest.kafka.spool`) and fsynced, and only then are its offsets committed. The fsync runs on a
second thread (:class:`~drivelog.ingest.kafka.syncer.Syncer`) while the consumer polls on, so a slow disk flush (0.1–4 s now and then on this
project's VM) delays the commit, never the receipt of the next messages. A killed archiver resumes at the last
commit and re-spools the batches after it (those whose fsync had not finished), which assembly drops again (dedup
on run, channel, episode, step; events add the run's seq). A run's file is assembled when its ``end`` record, its
metadata, every message seq 1..N and every attachment part are spooled — by whichever archiver of the group
(sharing the data home) sees the last piece, under a file lock — sorted into the recorder's write order, and
renamed into ``<home>/runs/<run_id>.mcap``. Messages that break the contract are skipped, counted and logged once
per reason (one whose seq is past the end record's count when the run is assembled). Runs that stay incomplete
can be expired, and the spool has a size bound (:mod:`drivelog.ingest.kafka.retention`).
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from drivelog.errors import ConfigError, KafkaError
from drivelog.ingest.kafka import sink as contract
from drivelog.ingest.kafka.client import (
    SESSION_TIMEOUT_S,
    KafkaConfig,
    TopicOffsets,
    check_reachable,
    ensure_topics,
)
from drivelog.ingest.kafka.consumer import Consumer, Received
from drivelog.ingest.kafka.messages import Skip, parse_channel_message, parse_meta_message
from drivelog.ingest.kafka.retention import (
    DEFAULT_SPOOL_MAX_BYTES,
    ExpiredRun,
    describe_expired,
    enforce_spool_bound,
    expire_incomplete,
    format_age,
    format_size,
)
from drivelog.ingest.kafka.spool import END, INFO, MESSAGE, PartWriter, RunIndex, Spool, assemble
from drivelog.ingest.kafka.syncer import Syncer
from drivelog.store.channels import ALL_CHANNELS
from drivelog.store.home import Home
from drivelog.store.mcap_io import WriterConfig

log = logging.getLogger(__name__)

DEFAULT_GROUP = "drivelog-archiver"
EXPIRED_KEPT = 1000
"""How many expired runs :class:`ArchiveStats` keeps by name."""
PAST_END = "seq past the run's end"
"""Skip reason of a message whose seq is past the count of its run's end record (found at assembly)."""


@dataclass(frozen=True, kw_only=True)
class ArchiverConfig:
    """One archiver process."""

    kafka: KafkaConfig
    """Cluster and topic prefix to consume."""
    group: str = DEFAULT_GROUP
    """Consumer group; archivers in one group (and one data home) split the partitions."""
    until_idle_s: float | None = None
    """Exit after this many seconds without a new message; None runs until stopped."""
    batch_max: int = 1000
    """Most messages spooled (and committed) per batch."""
    sweep_interval_s: float = 5.0
    """How often to look for runs another archiver of the group completed."""
    writer: WriterConfig = field(default_factory=WriterConfig)
    """How the run files are written."""
    expire_incomplete_s: float | None = None
    """Expire incomplete runs nothing was spooled for in this many seconds (at start and every sweep);
    None keeps them until they complete."""
    spool_max_bytes: int = DEFAULT_SPOOL_MAX_BYTES
    """Size bound of ``<home>/archive/spool`` in bytes; past it incomplete runs are dropped, junk first."""
    fsync_thread: bool = True
    """fsync spooled batches on a second thread while the consumer polls on; False: inline in the poll loop
    (every slow flush then delays the receipt of the next messages; bench/kafka.py compares the two)."""

    def __post_init__(self) -> None:
        if self.expire_incomplete_s is not None and self.expire_incomplete_s < 0:
            raise ConfigError("the age must not be negative", flag="--expire-incomplete")
        if self.spool_max_bytes <= 0:
            raise ConfigError("the spool bound must be positive", flag="--spool-max")


@dataclass(frozen=True)
class ArchivedRun:
    run_id: str
    path: str
    messages: int
    duplicates: int
    attachments: int


@dataclass
class ArchiveStats:
    """What an archiver did. ``skipped`` counts contract-breaking messages per reason."""

    consumed: int = 0
    spooled: int = 0
    already_archived: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    runs: list[ArchivedRun] = field(default_factory=list)
    pending: list[str] = field(default_factory=list)
    """Runs still incomplete in the spool when the archiver stopped."""
    expired: list[ExpiredRun] = field(default_factory=list)
    """Incomplete runs expired (``expire_incomplete_s``) or dropped (``spool_max_bytes``): the first
    :data:`EXPIRED_KEPT` (a junk flood would grow the list without end); ``expired_counts`` counts them all."""
    expired_counts: Counter[str] = field(default_factory=Counter)
    """Expired runs per action: ``finalised``, ``dropped``."""


class Archiver:
    """Consumes ``config.kafka``'s drivelog topics into ``home``. ``run()`` returns :class:`ArchiveStats`.

    ``on_receive(batch)`` is called with every non-empty batch as it arrives (before spooling; latency
    probes), ``on_run(run)`` after each run file is in place, ``on_batch(stats)`` after each batch.
    """

    def __init__(self, home: Home, config: ArchiverConfig, *,
                 on_receive: Callable[[list[Received]], None] | None = None,
                 on_run: Callable[[ArchivedRun], None] | None = None,
                 on_batch: Callable[[ArchiveStats], None] | None = None) -> None:
        self.home, self.config = home, config
        self.on_receive, self.on_run, self.on_batch = on_receive, on_run, on_batch
        instance = f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(4)}"
        self.spool = Spool(home.root / "archive", instance)
        self.stats = ArchiveStats()
        self._channels = {config.kafka.topic(c.value): c for c in ALL_CHANNELS}
        self._meta_topic = config.kafka.topic(contract.META_SUFFIX)
        self._writers: dict[str, PartWriter] = {}
        self._indexes: dict[str, RunIndex] = {}
        self._done: set[str] = set()
        self._pending: TopicOffsets = {}  # handled and fsynced since the last commit
        self._handled_since: TopicOffsets = {}  # handled in the batch being spooled, not yet handed to the syncer
        self._syncer: Syncer | None = None
        self._handled: TopicOffsets = {}  # every partition's next offset, for the final and revoke commits
        self._consumer: Consumer | None = None
        self._spool_bytes = 0  # the spool's size: measured each sweep, plus what this archiver spooled since
        self.assignment: frozenset[tuple[str, int]] = frozenset()

    def run(self, stop: threading.Event | None = None) -> ArchiveStats:
        """Consume until ``stop`` is set or ``until_idle_s`` passes without a message."""
        cfg = self.config
        check_reachable(cfg.kafka)
        ensure_topics(cfg.kafka, contract.topics(cfg.kafka))
        self.home.ensure_writable()
        idle_since = last_sweep = time.monotonic()
        self._sweep()
        with Consumer(cfg.kafka, cfg.group, contract.topics(cfg.kafka), on_revoke=self._revoked) as consumer:
            self._consumer = consumer
            self._syncer = Syncer() if cfg.fsync_thread else None
            try:
                while stop is None or not stop.is_set():
                    batch = consumer.poll(cfg.batch_max, 0.1)
                    now = time.monotonic()
                    if batch or consumer.assignment != self.assignment:
                        idle_since = now  # the idle clock runs from the last message or (re)assignment
                        self.assignment = consumer.assignment
                    if batch:
                        self._handle(batch)
                    elif self._idle_expired(now - idle_since):
                        break
                    self._commit()
                    if now - last_sweep >= cfg.sweep_interval_s:
                        self._sweep()
                        last_sweep = now
                self._sweep()
                self._commit(final=True)
            finally:
                self._consumer = None
                syncer, self._syncer = self._syncer, None
                if syncer is not None:
                    syncer.close()  # every submitted fsync finished before a part file is closed
                for writer in self._writers.values():
                    writer.close()
                self._writers.clear()
        self.stats.pending = self.spool.pending_runs()
        return self.stats

    def _idle_expired(self, idle_s: float) -> bool:
        """``until_idle_s`` passed without a message; before any assignment, allow for a group join that
        waits out a killed member's session."""
        limit = self.config.until_idle_s
        if limit is None:
            return False
        return idle_s >= (limit if self.assignment else limit + SESSION_TIMEOUT_S + 5.0)

    def _handle(self, batch: list[Received]) -> None:
        if self.on_receive:
            self.on_receive(batch)
        touched: set[str] = set()
        ended: set[str] = set()
        described: set[str] = set()
        recorded: set[str] = set()
        for msg in batch:
            self.stats.consumed += 1
            partition = (msg.topic, msg.partition)
            self._handled_since[partition] = self._handled[partition] = msg.offset + 1
            try:
                channel = self._channels.get(msg.topic)
                run_id, entry = (parse_channel_message(channel, msg) if channel is not None
                                 else parse_meta_message(msg))
            except Skip as skip:
                self._skip(str(skip), msg)
                continue
            if self._is_done(run_id):
                self.stats.already_archived += 1
                continue
            writer = self._writers.get(run_id)
            if writer is None:
                writer = self._writers[run_id] = self.spool.part_writer(run_id)
            self._spool_bytes += writer.append(entry)
            self.stats.spooled += 1
            touched.add(run_id)
            if entry.kind == END:
                ended.add(run_id)
            elif entry.kind == INFO:
                described.add(run_id)
            elif entry.kind == MESSAGE:
                recorded.add(run_id)
        fds = [fd for fd in (self._writers[run_id].write_out() for run_id in sorted(touched)) if fd is not None]
        self._submit_sync(fds)  # durable before the offsets are committed (see _commit)
        for run_id in described:
            self.spool.mark_info(run_id)
        for run_id in recorded:  # a run's channel messages can arrive before its metadata
            self.spool.mark_data(run_id)
        for run_id in ended:
            self.spool.mark_ended(run_id)
        self._commit()
        for run_id in sorted(touched):
            if self.spool.ended(run_id):
                self._try_finish(run_id)
        if self._spool_bytes > self.config.spool_max_bytes:
            self._enforce_bound()
        if self.on_batch:
            self.on_batch(self.stats)

    def _skip(self, reason: str, msg: Received) -> None:
        if not self.stats.skipped[reason]:
            log.warning("skipping %s[%d]@%d: %s (further ones are only counted)", msg.topic, msg.partition,
                        msg.offset, reason)
        self.stats.skipped[reason] += 1

    def _is_done(self, run_id: str) -> bool:
        if run_id in self._done:
            return True
        if self.spool.is_done(run_id) or (self.home.run_file(run_id).exists()
                                          and not self.spool.run_dir(run_id).exists()):
            self._done.add(run_id)
            return True
        return False

    def _submit_sync(self, fds: list[int]) -> None:
        """Hand this batch's written part files and its offsets to the syncer (inline without one)."""
        offsets, self._handled_since = self._handled_since, {}
        if self._syncer is None:
            for fd in fds:
                os.fsync(fd)
            self._pending.update(offsets)
        else:
            self._syncer.submit(fds, offsets)

    def _drain(self) -> None:
        """Wait until every spooled batch is fsynced (before closing a part file or committing everything)."""
        if self._syncer is not None:
            self._syncer.drain()

    def _take_durable(self, *, wait: bool = False) -> None:
        """Move the offsets of the batches fsynced so far into ``_pending``; ``wait``: after every pending
        fsync (a rebalance, the final commit)."""
        if self._syncer is not None:
            if wait:
                self._syncer.drain()
            self._pending.update(self._syncer.durable())

    def _commit(self, *, final: bool = False) -> None:
        """Commit what was spooled and fsynced: asynchronously per batch (no round trip in the poll loop: a
        lost commit only means a re-read that dedup drops), synchronously for every owned partition at the
        end."""
        consumer = self._consumer
        if consumer is None:
            return
        self._take_durable(wait=final)
        offsets = ({p: o for p, o in self._handled.items() if p in consumer.assignment} if final
                   else self._pending)
        if not offsets:
            return
        try:
            consumer.commit(offsets, asynchronous=not final)
            self._pending = {}
        except KafkaError as exc:  # spooled already: a later commit (or a re-read after restart) covers it
            log.info("commit deferred: %s", exc)

    def _revoked(self, partitions: list[tuple[str, int]]) -> None:
        """Rebalance: all consumed messages are spooled and synced; commit the revoked partitions now."""
        self._take_durable(wait=True)
        revoked = {p: self._handled[p] for p in partitions if p in self._handled}
        for p in partitions:
            self._pending.pop(p, None)
        if revoked and self._consumer is not None:
            try:
                self._consumer.commit(revoked)
            except KafkaError as exc:
                log.info("commit on revoke failed (the next owner re-reads, dedup drops): %s", exc)

    def _sweep(self) -> None:
        """Finish runs whose last piece another archiver spooled; drop leftovers of finished runs."""
        for run_id in self.spool.pending_runs():
            if self.spool.ended(run_id):
                self._try_finish(run_id)
        for path in (self.spool.root / "spool").iterdir():
            if path.is_dir() and self.spool.is_done(path.name):  # late duplicates after the run finished
                self._finish_spool(path.name, None)
        if self.config.expire_incomplete_s is not None:
            expired = expire_incomplete(self.home, self.spool, older_than_s=self.config.expire_incomplete_s,
                                        writer=self.config.writer, archive_meta=self._archive_meta())
            if expired:
                self._forget(expired)
                log.warning("expired %d incomplete runs (nothing spooled for %s or more): %s", len(expired),
                            format_age(self.config.expire_incomplete_s), describe_expired(expired))
        self._enforce_bound()  # measures the spool, which other archivers of the home may have grown

    def _enforce_bound(self) -> None:
        bound = self.config.spool_max_bytes
        self._spool_bytes, dropped = enforce_spool_bound(self.spool, bound)
        if dropped:
            self._forget(dropped)
            log.warning("spool over its bound of %s (--spool-max), incomplete runs without metadata go first: %s",
                        format_size(bound), describe_expired(dropped))

    def _forget(self, runs: list[ExpiredRun]) -> None:
        """Expired or dropped runs: close their part files (already synced) and indexes."""
        for run in runs:
            writer = self._writers.pop(run.run_id, None)
            if writer is not None:
                self._drain()
                writer.close()
            self._indexes.pop(run.run_id, None)
            if run.action == "finalised":
                self._done.add(run.run_id)
            self.stats.expired_counts[run.action] += 1
            if len(self.stats.expired) < EXPIRED_KEPT:
                self.stats.expired.append(run)

    def _archive_meta(self) -> dict[str, Any]:
        return {"source": "kafka", "bootstrap": self.config.kafka.bootstrap, "group": self.config.group,
                "topic_prefix": self.config.kafka.topic_prefix}

    def _try_finish(self, run_id: str) -> None:
        index = self._indexes.setdefault(run_id, RunIndex(self.spool.run_dir(run_id)))
        index.update()
        if index.missing():
            return
        with self.spool.locked(run_id) as mine:
            if not mine or self.spool.is_done(run_id):
                return
            out = self.home.run_file(run_id)
            if out.exists():  # written before (crash after the rename) or by a recorder into this home
                self._finish_spool(run_id, {"kept_existing": str(out)})
                return
            done = assemble(self.spool.run_dir(run_id), out, self.config.writer, self._archive_meta())
            run = ArchivedRun(run_id, str(done.path), done.messages, done.duplicates, done.attachments)
            self._finish_spool(run_id, {"path": run.path, "messages": run.messages,
                                        "duplicates": run.duplicates, "attachments": run.attachments})
        if done.past_end:  # junk like any other skipped message, found once the run's end count is known
            if not self.stats.skipped[PAST_END]:
                log.warning("skipping %d message(s) of %s: %s (further ones are only counted)", done.past_end,
                            run_id, PAST_END)
            self.stats.skipped[PAST_END] += done.past_end
        self.stats.runs.append(run)
        log.info("archived %s: %d messages (%d duplicates dropped)", run_id, run.messages, run.duplicates)
        if self.on_run:
            self.on_run(run)

    def _finish_spool(self, run_id: str, summary: dict[str, Any] | None) -> None:
        writer = self._writers.pop(run_id, None)
        if writer is not None:
            self._drain()
            writer.close()
        self._indexes.pop(run_id, None)
        self._done.add(run_id)
        if summary is None:
            shutil.rmtree(self.spool.run_dir(run_id), ignore_errors=True)
        else:
            self.spool.finish(run_id, summary)
