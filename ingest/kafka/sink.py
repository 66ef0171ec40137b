"""Live ingest to Kafka: the message contract (topics, keys, headers), a publisher and the recorder's sink.

Contract (``docs/kafka.md`` is the user-facing copy):

- Channel messages go to ``<prefix><channel>`` (``drivelog.ego``, ``drivelog.actors``, ``drivelog.tls``,
  ``drivelog.events``), value = the exact protobuf payload the MCAP file holds, key ``<run_id>/<episode>`` (an
  episode stays ordered on one partition), Kafka timestamp = ``wall_time_ns // 1_000_000`` (ms, the same clock
  reading as the header, never librdkafka's own at ``produce()``).
- Headers (UTF-8 text, integers in decimal): ``run_id``, ``episode``, ``step``, ``sim_time_ns`` (the MCAP log
  time), ``wall_time_ns`` (the MCAP publish time), ``schema`` (``drivelog.v1.Ego`` ...), ``encoding``
  (``protobuf``), ``format`` (telemetry format version), ``seq`` (the run's MCAP write order, 1-based, across
  channels) and, on events only, ``event`` (the event kind).
- Run metadata goes to ``<prefix>runmeta``, key ``<run_id>``, header ``meta`` = ``info`` (value: the
  ``drivelog.run`` metadata as JSON), ``attachment`` (value: one part of an attachment, at most
  :data:`ATTACHMENT_PART_BYTES`; headers ``name``, ``media_type``, ``log_time_ns``, ``index``, ``part``,
  ``parts``, ``after_seq``) or ``end`` (value: JSON ``{"messages": N, "attachments": A}``, sent last).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Self

from drivelog.errors import ConfigError, KafkaError
from drivelog.ingest.kafka.client import (
    KafkaConfig,
    KafkaDeliveryError,
    Producer,
    check_reachable,
    ensure_topics,
)
from drivelog.store import codec
from drivelog.store.channels import ALL_CHANNELS, Channel

META_SUFFIX = "runmeta"
"""Topic suffix of run metadata and attachments: ``drivelog.runmeta``."""
ATTACHMENT_PART_BYTES = 512 * 1024
"""Attachments are split into parts of at most this many bytes (Kafka's default message limit is ~1 MB)."""
H_RUN, H_EPISODE, H_STEP, H_SIM_TIME, H_WALL_TIME = "run_id", "episode", "step", "sim_time_ns", "wall_time_ns"
H_SCHEMA, H_ENCODING, H_FORMAT, H_SEQ, H_EVENT = "schema", "encoding", "format", "seq", "event"
H_META, H_NAME, H_MEDIA, H_LOG_TIME, H_INDEX, H_PART, H_PARTS, H_AFTER = (
    "meta", "name", "media_type", "log_time_ns", "index", "part", "parts", "after_seq")
CHANNEL_HEADERS = (H_RUN, H_EPISODE, H_STEP, H_SIM_TIME, H_WALL_TIME, H_SCHEMA, H_ENCODING, H_FORMAT, H_SEQ)
"""Headers every channel message carries (events add ``event``)."""
META_INFO, META_ATTACHMENT, META_END = "info", "attachment", "end"
RUN_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:+\-]{0,199}$")
"""Run ids that are safe as file names and keys."""

_SCHEMAS = {channel: codec.schema_name(channel).encode() for channel in ALL_CHANNELS}
_ENCODING, _FORMAT = codec.ENCODING.encode(), codec.FORMAT_VERSION.encode()


def topics(config: KafkaConfig) -> list[str]:
    """Every topic drivelog uses under ``config.topic_prefix``: the four channels, then runmeta."""
    return [config.topic(c.value) for c in ALL_CHANNELS] + [config.topic(META_SUFFIX)]


def check_run_id(run_id: str) -> str:
    if not RUN_ID_PATTERN.match(run_id):
        raise ConfigError(f"run id {run_id!r} must be 1-200 of A-Z a-z 0-9 . _ : + - (not starting with one "
                          "of . _ : + -)", flag="--run-id")
    return run_id


class KafkaPublisher:
    """Publishes drivelog payloads and run metadata under the contract above. A context manager.

    Opening checks that the cluster answers (``KafkaError`` "cannot reach Kafka at ..." within
    ``connect_timeout_s``) and creates missing topics. The recorder's :class:`KafkaRunSink` and a replay's
    ``--to kafka`` both publish through it, so a replayed run carries the live run's bytes and headers.
    """

    def __init__(self, config: KafkaConfig, *, create_topics: bool = True) -> None:
        self.config = config
        check_reachable(config)
        if create_topics:
            ensure_topics(config, topics(config))
        self._topics = {c: config.topic(c.value) for c in ALL_CHANNELS}
        self._meta_topic = config.topic(META_SUFFIX)
        self._constant_headers = {c: ((H_SCHEMA, _SCHEMAS[c]), (H_ENCODING, _ENCODING), (H_FORMAT, _FORMAT))
                                  for c in ALL_CHANNELS}
        self._producer = Producer(config)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        self._producer.__exit__(exc_type)

    @property
    def delivered(self) -> int:
        """Messages acknowledged by the cluster so far."""
        return self._producer.delivered

    def publish(self, run_id: str, channel: Channel, payload: bytes, *, episode: int, step: int,
                sim_time_ns: int, sequence: int, wall_time_ns: int | None = None, event: str = "") -> None:
        """Queue one channel payload (the bytes MCAP holds) with its key and headers.

        ``sequence``: the message's 1-based position in the run's MCAP write order (across channels);
        ``sim_time_ns``: its log time; ``wall_time_ns``: its publish time (default now; also the Kafka
        timestamp); ``event``: the kind of an events message.
        """
        self._send(run_id.encode(), channel, payload, episode, step, sim_time_ns, sequence, wall_time_ns,
                   event)

    def publish_record(self, run_id: str, record: codec.Record, payload: bytes, *, sequence: int,
                       wall_time_ns: int | None = None) -> None:
        """:meth:`publish` with channel, episode, step, time and event kind taken from the record."""
        self._send(run_id.encode(), codec.channel_of(record), payload, record.episode, record.step,
                   record.sim_time_ns, sequence, wall_time_ns,
                   record.kind if isinstance(record, codec.Event) else "")

    def _send(self, rid: bytes, channel: Channel, payload: bytes, episode: int, step: int, sim_time_ns: int,
              sequence: int, wall_time_ns: int | None, event: str) -> None:
        # The per-message hot path (bench/kafka.py): positional arguments, constant header tuples.
        wall = time.time_ns() if wall_time_ns is None else wall_time_ns
        schema, encoding, version = self._constant_headers[channel]
        headers = [(H_RUN, rid), (H_EPISODE, b"%d" % episode), (H_STEP, b"%d" % step),
                   (H_SIM_TIME, b"%d" % sim_time_ns), (H_WALL_TIME, b"%d" % wall), schema, encoding, version,
                   (H_SEQ, b"%d" % sequence)]
        if event:
            headers.append((H_EVENT, event.encode()))
        self._producer.produce(self._topics[channel], payload, b"%s/%d" % (rid, episode), headers,
                               wall // 1_000_000)  # the Kafka timestamp is wall_time_ns, not the moment of produce

    def _meta(self, run_id: str, kind: str, value: bytes, extra: Iterable[tuple[str, bytes]] = ()) -> None:
        headers = [(H_RUN, run_id.encode()), (H_META, kind.encode()), *extra]
        self._producer.produce(self._meta_topic, value, run_id.encode(), headers)

    def publish_info(self, run_id: str, info: Mapping[str, Any]) -> None:
        """The run's ``drivelog.run`` metadata (id and provenance), sent before its first message."""
        self._meta(run_id, META_INFO, json.dumps(dict(info), sort_keys=True).encode())

    def publish_attachment(self, run_id: str, *, index: int, name: str, data: bytes, media_type: str,
                           log_time_ns: int, after_sequence: int) -> None:
        """Attachment number ``index`` (0-based) of the run, written after message ``after_sequence``."""
        parts = max(1, -(-len(data) // ATTACHMENT_PART_BYTES))
        for part in range(parts):
            chunk = data[part * ATTACHMENT_PART_BYTES:(part + 1) * ATTACHMENT_PART_BYTES]
            self._meta(run_id, META_ATTACHMENT, chunk, [
                (H_NAME, name.encode()), (H_MEDIA, media_type.encode()), (H_LOG_TIME, b"%d" % log_time_ns),
                (H_INDEX, b"%d" % index), (H_PART, b"%d" % part), (H_PARTS, b"%d" % parts),
                (H_AFTER, b"%d" % after_sequence)])

    def publish_end(self, run_id: str, *, messages: int, attachments: int) -> None:
        """The run is complete: ``messages`` channel messages (seq 1..N) and ``attachments`` attachments."""
        body = {"messages": messages, "attachments": attachments}
        self._meta(run_id, META_END, json.dumps(body, sort_keys=True).encode())

    def flush(self, timeout_s: float | None = None) -> None:
        """Wait until everything is acknowledged; :class:`KafkaDeliveryError` "N of M messages not delivered"
        otherwise."""
        self._producer.flush(timeout_s)


class KafkaRunSink:
    """The recorder's Kafka :class:`~drivelog.ingest.recorder.RunSink`: every payload, in MCAP write order.

    It numbers the run's messages (``seq`` = the MCAP file's sequence), forwards attachments, and at
    ``end_run`` sends the ``end`` record and flushes: a run is only reported done once the cluster has it all.
    Kafka never stops the recording: a message the client refuses is counted, not raised, and ``end_run``
    raises one :class:`KafkaDeliveryError` for everything that did not arrive; :meth:`delivery_report` then
    describes it for the run's metadata.
    """

    def __init__(self, publisher: KafkaPublisher) -> None:
        self.publisher = publisher
        # send() is the per-message hot path (bench/kafka.py): it inlines KafkaPublisher._send with the
        # per-run, per-episode and per-tick parts (key, headers) built once. Same key and headers as _send.
        self._produce = publisher._producer.produce
        self._channels = {c: (publisher._topics[c], *publisher._constant_headers[c]) for c in ALL_CHANNELS}
        self._run_id, self._rid = "", b""
        self._run_header: tuple[str, bytes] = (H_RUN, b"")
        self._episode = -1
        self._key, self._episode_header = b"", (H_EPISODE, b"")
        self._tick_time_ns, self._tick_step = -1, -1
        self._tick_headers = ((H_STEP, b""), (H_SIM_TIME, b""))
        self._sequence = 0
        self._attachments = 0
        self._refused, self._refusal = 0, ""  # messages the client refused to queue (KafkaError on produce)
        self.failure: KafkaDeliveryError | None = None
        """Set by ``end_run`` when the run's Kafka copy is incomplete."""

    @property
    def messages(self) -> int:
        """Channel messages sent in the current (or last) run."""
        return self._sequence

    def start_run(self, run_id: str, info: dict[str, Any]) -> None:
        self._run_id, self._sequence, self._attachments = check_run_id(run_id), 0, 0
        self._rid, self._episode, self._tick_time_ns = run_id.encode(), -1, -1
        self._run_header = (H_RUN, self._rid)
        self._refused, self._refusal, self.failure = 0, "", None
        try:
            self.publisher.publish_info(run_id, info)
        except KafkaError as exc:
            self._refuse(exc)

    def send(self, channel: Channel, record: codec.Record, payload: bytes) -> None:
        self._sequence += 1
        if record.episode != self._episode:
            self._episode = record.episode
            self._key = b"%s/%d" % (self._rid, record.episode)
            self._episode_header = (H_EPISODE, b"%d" % record.episode)
        if record.sim_time_ns != self._tick_time_ns or record.step != self._tick_step:
            # ego, actors, tls and the tick's events share step and time: format them once per tick
            self._tick_time_ns, self._tick_step = record.sim_time_ns, record.step
            self._tick_headers = ((H_STEP, b"%d" % record.step), (H_SIM_TIME, b"%d" % record.sim_time_ns))
        topic, schema, encoding, version = self._channels[channel]
        step, sim_time = self._tick_headers
        wall = time.time_ns()
        headers = [self._run_header, self._episode_header, step, sim_time,
                   (H_WALL_TIME, b"%d" % wall), schema, encoding, version,
                   (H_SEQ, b"%d" % self._sequence)]
        if channel is Channel.EVENTS:
            headers.append((H_EVENT, record.kind.encode()))  # type: ignore[union-attr]
        try:
            self._produce(topic, payload, self._key, headers, wall // 1_000_000)  # as _send: the same clock
        except KafkaError as exc:
            self._refuse(exc)

    def _refuse(self, exc: KafkaError) -> None:
        self._refused += 1
        self._refusal = self._refusal or str(exc)

    def attach(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> None:
        try:
            self.publisher.publish_attachment(self._run_id, index=self._attachments, name=name, data=data,
                                              media_type=media_type, log_time_ns=log_time_ns,
                                              after_sequence=self._sequence)
        except KafkaError as exc:
            self._refuse(exc)
        self._attachments += 1

    def end_run(self, run_id: str) -> None:
        """Send the ``end`` record and wait for every message; :class:`KafkaDeliveryError` if any is missing."""
        try:
            self.publisher.publish_end(run_id, messages=self._sequence, attachments=self._attachments)
        except KafkaError as exc:
            self._refuse(exc)
        try:
            self.publisher.flush()
        except KafkaDeliveryError as exc:
            self.failure = KafkaDeliveryError(bootstrap=exc.bootstrap, undelivered=exc.undelivered + self._refused,
                                              sent=exc.sent + self._refused, reason=self._refusal or exc.reason)
        else:
            if self._refused:
                self.failure = KafkaDeliveryError(bootstrap=self.publisher.config.bootstrap,
                                                  undelivered=self._refused,
                                                  sent=self.publisher.delivered + self._refused,
                                                  reason=self._refusal)
        if self.failure is not None:
            raise self.failure

    def delivery_report(self) -> dict[str, Any]:
        """The run's Kafka copy for its metadata: ``complete``, and when not, ``undelivered`` of ``sent``
        messages (channel messages, run metadata and attachment parts), ``bootstrap``, ``topic_prefix`` and
        the first ``error``."""
        config = self.publisher.config
        if self.failure is None:
            return {"complete": True, "bootstrap": config.bootstrap, "topic_prefix": config.topic_prefix}
        return {"complete": False, "undelivered": self.failure.undelivered, "sent": self.failure.sent,
                "bootstrap": config.bootstrap, "topic_prefix": config.topic_prefix,
                "error": self.failure.reason}


def publish_run_file(publisher: KafkaPublisher, path: Path, *, run_id: str | None = None,
                     keep_publish_time: bool = False) -> int:
    """Republish a recorded run file as the recorder would have: metadata, attachments, every message in the
    file's write order (MCAP sequence order, renumbered 1..N as ``seq``), the end record; flush.
    Returns the message count.

    ``run_id`` renames the run (the metadata's ``run_id`` follows); ``keep_publish_time`` sends the file's
    publish times as ``wall_time_ns`` (and Kafka timestamps) instead of now. Attachments go first
    (``after_seq`` 0): a file does not record where between the messages they were written.
    """
    from drivelog.store.mcap_io import RunFile

    with RunFile(path) as run_file:
        info = run_file.run_info()
        rid = check_run_id(run_id or str(info["run_id"]))
        publisher.publish_info(rid, {**info, "run_id": rid})
        attachments = run_file.attachments()
        for index, (name, data) in enumerate(attachments.items()):
            media = "application/xml" if name.endswith(".xml") else "application/octet-stream"
            publisher.publish_attachment(rid, index=index, name=name, data=data, media_type=media,
                                         log_time_ns=0, after_sequence=0)
        messages = sorted(run_file.messages(), key=lambda m: m.sequence)  # stable: ties keep log-time order
        for seq, msg in enumerate(messages, start=1):  # contiguous 1..N even if the file's sequences are not
            record = codec.decode(msg.channel, msg.data)
            publisher.publish_record(rid, record, msg.data, sequence=seq,
                                     wall_time_ns=msg.publish_time_ns if keep_publish_time else None)
    publisher.publish_end(rid, messages=len(messages), attachments=len(attachments))
    publisher.flush()
    return len(messages)
