"""The Kafka client adapter: with :mod:`.consumer`, the only modules of drivelog that talk to ``confluent_kafka``.

Everything above it sees our types: :class:`KafkaConfig`, :class:`Producer`, the consumer side in
:mod:`.consumer` (:class:`~drivelog.ingest.kafka.consumer.Consumer`,
:class:`~drivelog.ingest.kafka.consumer.Received`) and :class:`~drivelog.errors.KafkaError`. (The broker launcher keeps its own small
AdminClient readiness probe.) librdkafka's log lines go to the ``drivelog.kafka`` logger instead of stderr.

Delivery guarantees set here: the producer is idempotent with ``acks=all`` (a broker restart within
``message_timeout_s`` neither loses nor duplicates), and every delivery failure is counted and raised by
:meth:`Producer.flush` as one :class:`KafkaDeliveryError`. A producer that loses every broker logs one warning
(``drivelog.kafka``) when the outage starts and one with its duration when a message gets through again.
Consumers never auto-commit: callers commit offsets after they stored the data.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Self

from confluent_kafka import KafkaError as _RdKafkaError
from confluent_kafka import KafkaException
from confluent_kafka import Producer as _Producer
from confluent_kafka.admin import AdminClient, NewTopic

from drivelog.errors import ConfigError, KafkaError
from drivelog.store.channels import KAFKA_PREFIX

log = logging.getLogger("drivelog.kafka")


class _ClientLog:
    """librdkafka's log sink: its lines become DEBUG records of ``drivelog.kafka.client``.

    Its warnings are routine while a broker restarts ("Connection refused", "Coordinator load in progress");
    what matters reaches the caller as a :class:`KafkaError` (unreachable, undelivered) instead.
    """

    _logger = logging.getLogger("drivelog.kafka.client")

    def log(self, level: int, msg: str, *args: object) -> None:
        self._logger.log(logging.DEBUG if level < logging.CRITICAL else level, msg, *args)


_CLIENT_LOG = _ClientLog()

COMPRESSIONS = ("zstd", "lz4", "gzip", "snappy", "none")
_HOST_PORT = re.compile(r"^[A-Za-z0-9_.\-\[\]:]+:\d{1,5}$")
_TOPIC = re.compile(r"^[A-Za-z0-9._\-]*$")
# Set by drivelog itself; a pass-through option may not change them (they carry the delivery guarantees).
_RESERVED = frozenset({"bootstrap.servers", "enable.idempotence", "acks", "enable.auto.commit", "group.id"})

SESSION_TIMEOUT_S = 6.0
"""Consumer-group session timeout (the broker's minimum): a killed member's partitions move then."""

TopicOffsets = dict[tuple[str, int], int]
"""Next offset to read (last handled + 1) per (topic, partition)."""


@dataclass(frozen=True, kw_only=True)
class KafkaConfig:
    """How drivelog reaches a Kafka cluster: the local broker or an existing one."""

    bootstrap: str
    """Bootstrap servers, ``host:port[,host:port...]``."""
    options: Mapping[str, str] = field(default_factory=dict)
    """librdkafka properties passed through to every client: ``security.protocol``, ``sasl.*``, ``ssl.*``,
    ``client.id``... (``-X KEY=VALUE`` / ``--kafka-config FILE`` on the command line)."""
    topic_prefix: str = KAFKA_PREFIX
    """Topics are ``<prefix><channel>`` (default ``drivelog.ego`` ...) plus ``<prefix>runmeta``."""
    partitions: int = 6
    """Partitions of each topic drivelog creates (existing topics are left as they are)."""
    replication_factor: int = -1
    """Replicas of each created topic; -1 = the cluster's ``default.replication.factor``."""
    connect_timeout_s: float = 5.0
    """Seconds the start-up metadata request may take before the cluster counts as unreachable."""
    linger_ms: float = 1.0
    """Producer batching delay (ms), well under a 50 ms tick. 1 ms: the 10-minute 20 Hz latency run's p99 was
    7.8 ms at 1 ms against 14.1 ms at 5 ms, with the same throughput against raw confluent-kafka at the same
    setting (bench/kafka.py, docs/performance.md)."""
    compression: str = "zstd"
    """Producer batch compression: zstd, lz4, gzip, snappy or none."""
    message_timeout_s: float = 120.0
    """Seconds the producer keeps retrying a message (a broker restart within it loses nothing)."""

    def __post_init__(self) -> None:
        servers = [s.strip() for s in self.bootstrap.split(",") if s.strip()]
        if not servers or not all(_HOST_PORT.match(s) for s in servers):
            raise ConfigError(f"bootstrap {self.bootstrap!r} is not host:port[,host:port...]", flag="--kafka")
        reserved = sorted(_RESERVED & set(self.options))
        if reserved:
            raise ConfigError(f"{', '.join(reserved)} is set by drivelog and cannot be passed through",
                              flag="-X")
        options = MappingProxyType({str(k): str(v) for k, v in self.options.items()})
        object.__setattr__(self, "options", options)
        if not _TOPIC.match(self.topic_prefix):
            raise ConfigError(f"topic prefix {self.topic_prefix!r} has characters Kafka does not allow",
                              flag="--topic-prefix")
        if self.partitions < 1:
            raise ConfigError("partitions must be at least 1")  # a KafkaConfig field, no flag
        if self.compression not in COMPRESSIONS:
            raise ConfigError(f"Kafka compression {self.compression!r}: use one of {', '.join(COMPRESSIONS)}")
        if self.connect_timeout_s <= 0 or self.message_timeout_s <= 0 or self.linger_ms < 0:
            raise ConfigError("Kafka timeouts must be positive", flag="--kafka")

    def topic(self, suffix: str) -> str:
        """Full topic name of a channel (``ego``) or of ``runmeta``."""
        return f"{self.topic_prefix}{suffix}"

    def client_settings(self) -> dict[str, Any]:
        """Settings shared by every client: bootstrap, pass-through options, logging to ``drivelog.kafka``."""
        return {**self.options, "bootstrap.servers": self.bootstrap, "logger": _CLIENT_LOG,
                "error_cb": _log_client_error}

    def producer_settings(self) -> dict[str, Any]:
        return {**self.client_settings(), "enable.idempotence": True, "acks": "all",
                "linger.ms": self.linger_ms, "compression.type": self.compression,
                "message.timeout.ms": int(self.message_timeout_s * 1000)}


class KafkaDeliveryError(KafkaError):
    """``undelivered`` of the ``sent`` messages did not reach the cluster at ``bootstrap``; ``reason`` is the
    first error (``"Local: Message timed out"``, ``"Broker: Message size too large"``...)."""

    def __init__(self, *, bootstrap: str, undelivered: int, sent: int, reason: str) -> None:
        self.bootstrap, self.undelivered, self.sent, self.reason = bootstrap, undelivered, sent, reason
        super().__init__(f"{undelivered} of {sent} messages not delivered to Kafka at {bootstrap}: {reason}")


def _log_client_error(err: _RdKafkaError) -> None:
    # Transport errors are routine while a broker restarts; the client reconnects by itself.
    log.debug("kafka client: %s", err)


def translate_error(exc: KafkaException, what: str) -> KafkaError:
    err = exc.args[0] if exc.args else None
    detail = err.str() if isinstance(err, _RdKafkaError) else str(exc)
    return KafkaError(f"{what}: {detail}")


def check_options(options: Mapping[str, str], *, flag: str) -> None:
    """Refuse pass-through options librdkafka refuses (an unknown property, a bad value, an incomplete SASL
    setup) with a ``ConfigError`` naming ``flag``, before any work. A client is built from ``options`` alone:
    without bootstrap servers it connects to nothing."""
    try:
        settings: dict[str, Any] = {**options, "logger": _CLIENT_LOG}
        AdminClient(settings)
    except KafkaException as exc:
        err = exc.args[0] if exc.args else None
        detail = err.str() if isinstance(err, _RdKafkaError) else str(exc)
        raise ConfigError(f"Kafka client setting refused: {detail}", flag=flag) from exc


def check_reachable(config: KafkaConfig) -> int:
    """Ask the cluster for metadata within ``connect_timeout_s``; return its broker count.

    Raises ``KafkaError("cannot reach Kafka at HOST:PORT ...")`` in seconds when nobody answers.
    """
    admin = AdminClient(config.client_settings())
    try:
        metadata = admin.list_topics(timeout=config.connect_timeout_s)
    except KafkaException as exc:
        raise KafkaError(f"cannot reach Kafka at {config.bootstrap} (no answer in "
                         f"{config.connect_timeout_s:g} s; check --kafka and the security settings)") from exc
    if not metadata.brokers:
        raise KafkaError(f"cannot reach Kafka at {config.bootstrap}: no broker in the metadata")
    return len(metadata.brokers)


def ensure_topics(config: KafkaConfig, topics: Iterable[str]) -> list[str]:
    """Create the topics that do not exist yet (``partitions`` each); return the ones created. Idempotent."""
    admin = AdminClient(config.client_settings())
    try:
        existing = set(admin.list_topics(timeout=config.connect_timeout_s).topics)
    except KafkaException as exc:
        raise KafkaError(f"cannot reach Kafka at {config.bootstrap} to create topics") from exc
    missing = [t for t in dict.fromkeys(topics) if t not in existing]
    if not missing:
        return []
    futures = admin.create_topics([NewTopic(t, num_partitions=config.partitions,
                                            replication_factor=config.replication_factor) for t in missing])
    for topic, future in futures.items():
        try:
            future.result(timeout=30)
        except KafkaException as exc:
            err = exc.args[0] if exc.args else None
            if not (isinstance(err, _RdKafkaError) and err.code() == _RdKafkaError.TOPIC_ALREADY_EXISTS):
                raise translate_error(exc, f"cannot create topic {topic}") from exc
    return missing


def delete_topics(config: KafkaConfig, topics: Iterable[str]) -> None:
    """Delete topics (missing ones are ignored); for tests and benchmarks that made their own."""
    admin = AdminClient(config.client_settings())
    for future in admin.delete_topics(list(topics), operation_timeout=30).values():
        try:
            future.result(timeout=30)
        except KafkaException as exc:
            log.debug("delete topic: %s", exc)


class Producer:
    """An idempotent, ``acks=all`` producer that counts every delivery failure. A context manager.

    ``produce`` never blocks longer than it takes the local queue to make room; :meth:`flush` waits until
    every message is acknowledged or failed and raises :class:`KafkaDeliveryError` ("N of M messages not
    delivered ..."). Outages (librdkafka's "all brokers down") are logged twice at WARNING on
    ``drivelog.kafka``: when one starts and, with its duration, once messages have been acknowledged again
    for :attr:`SETTLE_S` (or at the next :meth:`flush`). A broker that drops out again within that time (a
    restarted broker under load does) continues the same outage instead of starting a new pair of lines.
    """

    SETTLE_S = 30.0
    """Seconds of acknowledged messages after which an outage counts as over."""

    def __init__(self, config: KafkaConfig) -> None:
        self.config = config
        self._producer = _Producer({**config.producer_settings(), "error_cb": self._on_client_error})
        # Bound methods looked up once: produce() is the per-message hot path (see bench/kafka.py).
        self._produce, self._poll = self._producer.produce, self._producer.poll
        self._callback = self._on_delivery
        self.delivered = 0
        self.failed = 0
        self.first_error = ""
        self.outages = 0
        """Outages begun so far (librdkafka reported every broker down); each is warned about once."""
        self._trouble_since: float | None = None  # monotonic s of the first transport error since a delivery
        self._outage_since: float | None = None  # set from "all brokers down" until the outage is reported over
        self._recovered_at: float | None = None  # first acknowledgement since the outage's last relapse

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.flush()
        else:  # already failing: give queued messages a moment, report nothing more
            self._producer.flush(min(5.0, self.config.message_timeout_s))

    def _on_delivery(self, err: _RdKafkaError | None, _msg: object) -> None:
        if err is None:
            self.delivered += 1
            if self._trouble_since is not None:
                self._acknowledged()
            return
        self.failed += 1
        if not self.first_error:  # reported once, by flush(): a failure is one line, not two
            self.first_error = err.str()
            log.debug("kafka delivery failed: %s", self.first_error)

    def _on_client_error(self, err: _RdKafkaError) -> None:
        """librdkafka's error callback (served by poll and flush, on the producing thread)."""
        code = err.code()
        if code in (_RdKafkaError._TRANSPORT, _RdKafkaError._ALL_BROKERS_DOWN) and self._trouble_since is None:
            self._trouble_since = time.monotonic()
        log.debug("kafka client: %s", err.str())
        if code != _RdKafkaError._ALL_BROKERS_DOWN:
            return
        if self._outage_since is None:  # librdkafka repeats this every ~10 s while it lasts: warn once
            self._outage_since = self._trouble_since
            self.outages += 1
            log.warning("Kafka at %s is unreachable (all brokers down); producing goes on, each message is "
                        "retried for up to %g s", self.config.bootstrap, self.config.message_timeout_s)
        self._recovered_at = None  # a relapse before the outage was reported over: still the same outage

    def _acknowledged(self) -> None:
        """A message got through while connection trouble was noted."""
        now = time.monotonic()
        if self._outage_since is None:  # transport errors without an outage: routine reconnects
            self._trouble_since = None
        elif self._recovered_at is None:
            self._recovered_at = now
        elif now - self._recovered_at >= self.SETTLE_S:
            self._outage_over()

    def _outage_over(self) -> None:
        if self._outage_since is not None and self._recovered_at is not None:
            log.warning("Kafka at %s is reachable again after %.1f s unreachable", self.config.bootstrap,
                        self._recovered_at - self._outage_since)
            self._trouble_since = self._outage_since = self._recovered_at = None

    def produce(self, topic: str, value: bytes, key: bytes, headers: list[tuple[str, bytes]],
                timestamp_ms: int = 0) -> None:
        """Queue one message (asynchronous) and serve delivery reports with ``poll(0)``.

        ``timestamp_ms``: the Kafka timestamp (CreateTime); 0 = now. Waits only while the local queue is full.
        """
        try:
            if timestamp_ms:
                self._produce(topic, value, key, on_delivery=self._callback,
                              headers=headers, timestamp=timestamp_ms)  # type: ignore[arg-type]  # list invariance
            else:
                self._produce(topic, value, key, on_delivery=self._callback,
                              headers=headers)  # type: ignore[arg-type]
        except BufferError:
            self._produce_when_room(topic, value, key, headers, timestamp_ms)
        except KafkaException as exc:
            raise translate_error(exc, f"cannot produce to {topic}") from exc
        self._poll(0)

    def _produce_when_room(self, topic: str, value: bytes, key: bytes, headers: list[tuple[str, bytes]],
                           timestamp_ms: int) -> None:
        while True:
            self._poll(0.05)  # local queue full: let librdkafka send, then retry
            try:
                self._producer.produce(topic, value, key, on_delivery=self._callback,
                                       headers=headers, timestamp=timestamp_ms)  # type: ignore[arg-type]
                return
            except BufferError:
                continue
            except KafkaException as exc:
                raise translate_error(exc, f"cannot produce to {topic}") from exc

    def queued(self) -> int:
        """Messages not yet acknowledged or failed."""
        return len(self._producer)

    def flush(self, timeout_s: float | None = None) -> None:
        """Wait for every queued message; raise :class:`KafkaDeliveryError` if any is undelivered or failed."""
        timeout = timeout_s if timeout_s is not None else self.config.message_timeout_s + 15.0
        remaining = self._producer.flush(timeout)
        self._outage_over()  # an outage that ended since the last acknowledgements is reported now
        lost = remaining + self.failed
        if lost:
            reason = self.first_error or f"still queued after {timeout:.0f} s"
            raise KafkaDeliveryError(bootstrap=self.config.bootstrap, undelivered=lost,
                                     sent=self.delivered + lost, reason=reason)
