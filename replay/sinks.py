"""Where replayed records go: one small interface (``send`` and ``close``) and three sinks.

- :class:`NullSink` counts records and bytes (benchmarks, dry runs).
- :class:`StdoutSink` writes one JSON object per line: ``run_id``, ``channel``, ``log_time_ns`` (replayed time),
  then the record's fields by name; numpy columns become lists; NaN and ±inf become ``null`` (strict JSON).
- :class:`KafkaReplaySink` republishes through a :class:`Publisher` (``drivelog.ingest.kafka.sink.KafkaPublisher``)
  the recorded payload bytes with the live contract's key and headers, the recorded ``seq`` and wall clock,
  the run's metadata and its attachments at their recorded positions, so archiving the topics gives back the
  recording's messages.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping
from typing import Any, Protocol, TextIO

import numpy as np

from drivelog.closing import Closing
from drivelog.replay.source import ReplayRecord
from drivelog.store import codec
from drivelog.store.channels import Channel


class ReplaySink(Protocol):
    """Receives replayed records in order. ``close`` flushes and releases; a sink is not reused after it."""

    def send(self, rec: ReplayRecord) -> None: ...

    def close(self) -> None: ...


class NullSink(Closing):
    """Drops records; counts them (``records``) and their payload bytes (``bytes``)."""

    def __init__(self) -> None:
        self.records = 0
        self.bytes = 0

    def send(self, rec: ReplayRecord) -> None:
        self.records += 1
        self.bytes += len(rec.payload)


# ------------------------------------------------------------------------------------------------- stdout
def _json_value(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            return [_json_value(v) for v in value.tolist()]
        return value.tolist()
    if isinstance(value, list) and value and isinstance(value[0], float):
        return [_json_value(v) for v in value]
    return value


def record_json(rec: ReplayRecord) -> dict[str, Any]:
    """The JSON-safe dict of one record: ``run_id``, ``channel``, ``log_time_ns``, then its fields by name."""
    out: dict[str, Any] = {"run_id": rec.run_id, "channel": rec.channel.value, "log_time_ns": rec.log_time_ns}
    record = rec.record
    for name in codec.field_names(rec.channel):
        out[name] = _json_value(getattr(record, name))
    return out


class StdoutSink(Closing):
    """One JSON line per record on ``stream`` (default stdout)."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self._stream = stream if stream is not None else sys.stdout
        self.records = 0

    def send(self, rec: ReplayRecord) -> None:
        self._stream.write(json.dumps(record_json(rec), allow_nan=False, separators=(",", ":")) + "\n")
        self.records += 1

    def close(self) -> None:
        self._stream.flush()


# -------------------------------------------------------------------------------------------------- kafka
class Publisher(Protocol):
    """The publishing API the Kafka sink needs: ``drivelog.ingest.kafka.sink.KafkaPublisher`` provides it."""

    def publish(self, run_id: str, channel: Channel, payload: bytes, *, episode: int, step: int,
                sim_time_ns: int, sequence: int, wall_time_ns: int | None = None, event: str = "") -> None: ...

    def publish_info(self, run_id: str, info: Mapping[str, Any]) -> None: ...

    def publish_attachment(self, run_id: str, *, index: int, name: str, data: bytes, media_type: str,
                           log_time_ns: int, after_sequence: int) -> None: ...

    def publish_end(self, run_id: str, *, messages: int, attachments: int) -> None: ...

    def flush(self, timeout_s: float | None = None) -> None: ...


def _route_name(episode: int) -> str:
    return f"episode-{episode:04d}.rou.xml"


def _media_type(name: str) -> str:
    return "application/xml" if name.endswith(".xml") else "application/octet-stream"


class KafkaReplaySink(Closing):
    """Republishes a replayed run through a :class:`Publisher`, one published run per replay pass.

    Pass 0 is published under the recorded run id with the recorded key and headers: ``wall_time_ns`` = the
    MCAP publish time, ``sim_time_ns`` = the recorded log time, ``seq`` = 1, 2, ... in replay order — which,
    for a whole run, is exactly the MCAP sequence (a replay is in write order), and for a partial selection
    numbers the published run 1..N so an archiver can complete it. Pass ``i ≥ 1`` of a ``--loop`` replay is
    the same copy under run id ``<run_id>+loop<i>`` (its info adds ``replay_of`` and ``loop``), so downstream
    dedup on (run, channel, episode, step) keeps every pass. Attachments follow the recorder's order: the
    network before the first message, ``episode-NNNN.rou.xml`` just before that episode's ``episode_start``
    event. :meth:`close` sends each pass's ``end`` record and flushes (``KafkaError`` if anything was lost).
    """

    def __init__(self, publisher: Publisher, *, info: Mapping[str, Any], attachments: Mapping[str, bytes]) -> None:
        self.publisher = publisher
        self._info = dict(info)
        self._attachments = dict(attachments)
        self._pass: tuple[str, int] | None = None  # (published run id, loop)
        self._sent = self._attached = 0
        self.records = 0

    def _begin(self, run_id: str, loop: int) -> None:
        self._end_pass()
        published = run_id if loop == 0 else f"{run_id}+loop{loop}"
        info = self._info if loop == 0 else {**self._info, "run_id": published, "replay_of": run_id, "loop": loop}
        self.publisher.publish_info(published, info)
        self._pass, self._sent, self._attached = (published, loop), 0, 0
        for name, data in self._attachments.items():
            if name.endswith(".net.xml"):
                self._attach(name, data, log_time_ns=0, after_sequence=0)

    def _attach(self, name: str, data: bytes, *, log_time_ns: int, after_sequence: int) -> None:
        assert self._pass is not None
        self.publisher.publish_attachment(self._pass[0], index=self._attached, name=name, data=data,
                                          media_type=_media_type(name), log_time_ns=log_time_ns,
                                          after_sequence=after_sequence)
        self._attached += 1

    def send(self, rec: ReplayRecord) -> None:
        if self._pass is None or self._pass[1] != rec.loop:
            self._begin(rec.run_id, rec.loop)
        assert self._pass is not None
        record = rec.record
        event = record.kind if isinstance(record, codec.Event) else ""
        if event == "episode_start" and _route_name(record.episode) in self._attachments:
            self._attach(_route_name(record.episode), self._attachments[_route_name(record.episode)],
                         log_time_ns=rec.original_log_time_ns, after_sequence=self._sent)
        self._sent += 1
        self.publisher.publish(self._pass[0], rec.channel, rec.payload, episode=record.episode, step=record.step,
                               sim_time_ns=rec.original_log_time_ns, sequence=self._sent,
                               wall_time_ns=rec.publish_time_ns, event=event)
        self.records += 1

    def _end_pass(self) -> None:
        if self._pass is not None:
            self.publisher.publish_end(self._pass[0], messages=self._sent, attachments=self._attached)
            self._pass = None

    def close(self) -> None:
        self._end_pass()
        self.publisher.flush()
