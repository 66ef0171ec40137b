"""The consumer side of the Kafka client adapter: :class:`Consumer` (a group member that never auto-commits)
and :class:`Received` (one consumed message). Settings, errors and librdkafka's logging are
:mod:`.client`'s. Callers commit offsets after they stored the data.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from confluent_kafka import Consumer as _Consumer
from confluent_kafka import KafkaError as _RdKafkaError
from confluent_kafka import KafkaException, TopicPartition

from drivelog.closing import Closing
from drivelog.errors import KafkaError
from drivelog.ingest.kafka.client import SESSION_TIMEOUT_S, KafkaConfig, TopicOffsets, log, translate_error


@dataclass(frozen=True, slots=True)
class Received:
    """One consumed message. ``receipt_ns``: wall clock (integer ns) when the poll returned it."""

    topic: str
    partition: int
    offset: int
    key: bytes | None
    value: bytes
    headers: dict[str, bytes]
    timestamp_ms: int
    receipt_ns: int


Rebalance = Callable[[list[tuple[str, int]]], None]


def _log_commit(err: _RdKafkaError | None, _partitions: list[TopicPartition]) -> None:
    if err is not None:  # an asynchronous commit: the next one, or a re-read after a restart, covers it
        log.info("offset commit failed: %s", err.str())


def _header_dict(headers: Mapping[str, str | bytes | None] | list[tuple[str, str | bytes | None]] | None,
                 ) -> dict[str, bytes]:
    """A message's headers by name (the last wins), values as bytes (a missing value is b"")."""
    pairs = headers.items() if isinstance(headers, Mapping) else headers or ()
    return {k: v.encode() if isinstance(v, str) else v or b"" for k, v in pairs}


class Consumer(Closing):
    """A consumer-group member that never auto-commits. A context manager (closing leaves the group)."""

    def __init__(self, config: KafkaConfig, group: str, topics: list[str], *,
                 on_assign: Rebalance | None = None, on_revoke: Rebalance | None = None) -> None:
        self.config = config
        settings = {**config.client_settings(), "group.id": group, "enable.auto.commit": False,
                    "auto.offset.reset": "earliest", "enable.partition.eof": False,
                    "session.timeout.ms": int(SESSION_TIMEOUT_S * 1000), "heartbeat.interval.ms": 1_000,
                    "fetch.wait.max.ms": 100, "on_commit": _log_commit}
        self._consumer = _Consumer(settings)
        self._on_assign, self._on_revoke = on_assign, on_revoke
        self._assigned: set[tuple[str, int]] = set()
        self._consumer.subscribe(topics, on_assign=self._assign, on_revoke=self._revoke, on_lost=self._revoke)

    def _assign(self, _consumer: object, partitions: list[TopicPartition]) -> None:
        parts = [(p.topic, p.partition) for p in partitions]
        self._assigned.update(parts)
        if self._on_assign:
            self._on_assign(parts)

    def _revoke(self, _consumer: object, partitions: list[TopicPartition]) -> None:
        parts = [(p.topic, p.partition) for p in partitions]
        if self._on_revoke:
            self._on_revoke(parts)
        self._assigned.difference_update(parts)

    @property
    def assignment(self) -> frozenset[tuple[str, int]]:
        """The (topic, partition) pairs this member owns now."""
        return frozenset(self._assigned)

    def poll(self, max_messages: int = 500, timeout_s: float = 0.1) -> list[Received]:
        """Up to ``max_messages`` messages, waiting at most ``timeout_s`` for the first; errors are logged.

        Returns as soon as one message is there (``consume(n, timeout)`` alone would wait for all ``n`` or the
        whole timeout, adding up to ``timeout_s`` of latency), plus whatever else is already fetched.
        """
        try:
            first = self._consumer.poll(timeout_s)
            batch = [] if first is None else [first]
            if first is not None and max_messages > 1:
                batch += self._consumer.consume(max_messages - 1, 0)
        except KafkaException as exc:
            raise translate_error(exc, "cannot consume") from exc
        now = time.time_ns()
        out: list[Received] = []
        for msg in batch:
            err = msg.error()
            if err is not None:
                if err.fatal():
                    raise KafkaError(f"consumer failed: {err.str()}")
                log.debug("consumer: %s", err.str())
                continue
            _kind, ts = msg.timestamp()
            key, value = msg.key(), msg.value()
            out.append(Received(msg.topic() or "", msg.partition() or 0, msg.offset() or 0,
                                key.encode() if isinstance(key, str) else key,
                                value.encode() if isinstance(value, str) else value or b"",
                                _header_dict(msg.headers()), ts, now))
        return out

    def commit(self, offsets: TopicOffsets, *, asynchronous: bool = False) -> None:
        """Commit ``offsets`` (each the next offset to read). Synchronous: waits and raises ``KafkaError``;
        asynchronous: returns at once, a failure is only logged (``drivelog.kafka``)."""
        if not offsets:
            return
        parts = [TopicPartition(t, p, o) for (t, p), o in offsets.items()]
        try:
            if asynchronous:
                self._consumer.commit(offsets=parts, asynchronous=True)
                return
            done = self._consumer.commit(offsets=parts, asynchronous=False) or []
        except KafkaException as exc:
            raise translate_error(exc, "cannot commit offsets") from exc
        failed = [p for p in done if p.error is not None]
        if failed:
            raise KafkaError(f"cannot commit offsets of {failed[0].topic}[{failed[0].partition}]: "
                             f"{failed[0].error}")

    def close(self) -> None:
        try:
            self._consumer.close()
        except (KafkaException, RuntimeError) as exc:
            log.debug("consumer close: %s", exc)
