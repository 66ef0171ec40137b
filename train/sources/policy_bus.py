"""Policy weights on Kafka: the learner publishes each version on ``<prefix>policy``; actors follow the latest.

Topic ``<prefix>policy`` (``drivelog.policy``), **one partition** (created so when missing: the latest
version is simply the last message), key = the train run. A version is one or more messages, each with
headers (UTF-8 text) ``kind`` (``weights``), ``train_run``, ``policy_version`` (updates behind the weights),
``hash`` (the full :func:`~drivelog.train.core.policy.state_hash`), ``checkpoint`` (the learner's file of
those weights), ``part`` (0-based) and ``parts``; the values, joined in part order, are ``torch.save`` of the
state_dict (tensors only, so it loads with ``weights_only=True``), split at :data:`PART_BYTES` so no message
nears Kafka's 1 MB default limit. When the learner stops it sends ``kind`` = ``final`` (empty value) for its
train run: its actors stop after their current run.

:class:`PolicyFollower` is the actor's side: a consumer of its own (a fresh group, never committing, reading
from the earliest offset) feeding a :class:`PolicyBoard`, which keeps only the newest complete version (its
bytes; decoded when the actor uses it) and which learners have finished.
"""

from __future__ import annotations

import io
import json
import logging
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, replace

import torch

from drivelog.closing import Closing
from drivelog.errors import FormatError
from drivelog.ingest.kafka.client import KafkaConfig, Producer, ensure_topics
from drivelog.ingest.kafka.consumer import Consumer
from drivelog.ingest.sim.session import SessionConfig
from drivelog.ingest.sim.session_types import POLICY_FIELDS
from drivelog.train.core.policy import state_hash
from drivelog.train.sources.rollout import PolicySnapshot

log = logging.getLogger("drivelog.train")

POLICY_SUFFIX = "policy"
"""Topic suffix: ``<prefix>policy``."""
PART_BYTES = 512 * 1024
"""Weights are split into messages of at most this many bytes."""
H_KIND, H_TRAIN_RUN, H_VERSION, H_HASH, H_CHECKPOINT, H_PART, H_PARTS = (
    "kind", "train_run", "policy_version", "hash", "checkpoint", "part", "parts")
H_SESSION = "session"
"""Header of every weights message: the learner's episode settings (``SessionConfig.to_dict`` as JSON), so its
actors record the episodes it learns from with its decision interval, action set, stall rule and reward weights
(absent: the actor's defaults)."""
KIND_WEIGHTS, KIND_FINAL = "weights", "final"


def session_header(session: SessionConfig) -> bytes:
    """The :data:`H_SESSION` value for a learner's session settings: ``SessionConfig.to_dict`` as JSON."""
    return json.dumps(session.to_dict(), sort_keys=True).encode()


_LATER_FIELDS = ("guard", "lane_changes")
"""Policy fields added after learners first sent their settings: a header without them means its format's."""


def adopt_session(base: SessionConfig, header: bytes) -> SessionConfig:
    """``base`` (an actor's own settings: episode length, actor radius) with the learner's ``POLICY_FIELDS``
    from ``header`` (any session format; learners before the format key sent four of them alone, and no
    ``guard`` or ``lane_changes``: what their format says)."""
    if not header:
        return base
    try:
        wanted = json.loads(header)
        missing = [k for k in POLICY_FIELDS if k not in wanted and k not in _LATER_FIELDS] \
            if isinstance(wanted, dict) else ["a mapping"]
        if missing:
            raise FormatError(f"no {', '.join(missing)}")
        learner = SessionConfig.from_dict(wanted)
    except (ValueError, FormatError) as exc:
        raise FormatError(f"a learner published session settings this actor cannot use: {exc}") from None
    return replace(base, **learner.policy_fields())


def policy_topic(kafka: KafkaConfig) -> str:
    """``<prefix>policy``."""
    return kafka.topic(POLICY_SUFFIX)


def ensure_policy_topic(kafka: KafkaConfig) -> str:
    """Create the policy topic (one partition) when missing; returns its name."""
    topic = policy_topic(kafka)
    ensure_topics(replace(kafka, partitions=1), [topic])
    return topic


def encode_weights(state: Mapping[str, torch.Tensor]) -> bytes:
    """A state_dict as ``torch.save`` bytes (CPU tensors)."""
    buffer = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in state.items()}, buffer)
    return buffer.getvalue()


def decode_weights(data: bytes, expected_hash: str) -> dict[str, torch.Tensor]:
    """The state_dict of :func:`encode_weights` bytes; FormatError unless it hashes to ``expected_hash``."""
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors alike
        raise FormatError(f"policy message is not readable weights ({type(exc).__name__})") from exc
    if not isinstance(state, dict) or state_hash(state) != expected_hash:
        raise FormatError("policy weights do not match their hash header")
    return state


Headers = list[tuple[str, bytes]]


def weights_messages(train_run: str, policy: PolicySnapshot, part_bytes: int = PART_BYTES, *,
                     session: bytes = b"") -> list[tuple[Headers, bytes]]:
    """The (headers, value) messages of one version, in part order; ``session``: :func:`session_header`."""
    data, digest = encode_weights(policy.state), state_hash(policy.state)
    parts = max(1, -(-len(data) // part_bytes))
    extra = [(H_SESSION, session)] if session else []
    return [([(H_KIND, KIND_WEIGHTS.encode()), (H_TRAIN_RUN, train_run.encode()),
              (H_VERSION, b"%d" % policy.policy_version), (H_HASH, digest.encode()),
              (H_CHECKPOINT, str(policy.checkpoint or "").encode()), (H_PART, b"%d" % part),
              (H_PARTS, b"%d" % parts), *extra], data[part * part_bytes:(part + 1) * part_bytes])
            for part in range(parts)]


def final_headers(train_run: str) -> Headers:
    """Headers of a learner's final mark (its value is empty)."""
    return [(H_KIND, KIND_FINAL.encode()), (H_TRAIN_RUN, train_run.encode())]


class PolicyPublisher(Closing):
    """The learner's side: :meth:`publish` each version once, :meth:`finish` at the end. A context manager."""

    def __init__(self, kafka: KafkaConfig, train_run: str, session: SessionConfig | None = None) -> None:
        self.topic = ensure_policy_topic(kafka)
        self.train_run = train_run
        self.session = session_header(session) if session is not None else b""
        self._producer = Producer(kafka)
        self._published: set[int] = set()

    def publish(self, policy: PolicySnapshot) -> bool:
        """Send ``policy`` unless its version was sent already, and wait for the acks; True when sent."""
        if policy.policy_version in self._published:
            return False
        for headers, value in weights_messages(self.train_run, policy, session=self.session):
            self._producer.produce(self.topic, value, self.train_run.encode(), headers)
        self._producer.flush()
        self._published.add(policy.policy_version)
        return True

    def finish(self) -> None:
        """Tell the actors this learner is done."""
        self._producer.produce(self.topic, b"", self.train_run.encode(), final_headers(self.train_run))
        self._producer.flush()

    def close(self) -> None:
        self._producer.flush(10.0)


@dataclass(frozen=True)
class PublishedPolicy:
    """One complete version on the bus; :meth:`state` decodes (and checks) the weights."""

    train_run: str
    policy_version: int
    hash: str
    checkpoint: str
    data: bytes
    session: bytes = b""
    """The learner's :data:`H_SESSION` header (:func:`adopt_session`); empty from learners before it."""

    @property
    def version(self) -> str:
        """The driver version: the hash's first 12 hex digits."""
        return self.hash[:12]

    def state(self) -> dict[str, torch.Tensor]:
        return decode_weights(self.data, self.hash)


class PolicyBoard:
    """What the bus says so far: the newest complete version (of ``train_run`` only, when given), the learners
    that finished, and when either last changed. Fed message by message with :meth:`take`."""

    def __init__(self, train_run: str | None = None) -> None:
        self.train_run = train_run
        self.latest: PublishedPolicy | None = None
        self.finished: set[str] = set()
        self.changed_at = time.monotonic()
        """Monotonic time of the last new version or final mark (the actors' idle clock)."""
        self._parts: dict[tuple[str, int], dict[int, bytes]] = {}
        """Parts of versions not complete yet, by (train run, version): learners may publish concurrently."""

    def take(self, headers: Mapping[str, bytes], value: bytes) -> None:
        """One message of the policy topic, in topic order."""
        try:
            kind, run = headers[H_KIND].decode(), headers[H_TRAIN_RUN].decode()
            if self.train_run is not None and run != self.train_run:
                return
            if kind == KIND_FINAL:
                self.finished.add(run)
                self.changed_at = time.monotonic()
                return
            version, part, parts = (int(headers[h]) for h in (H_VERSION, H_PART, H_PARTS))
            digest, checkpoint = headers[H_HASH].decode(), headers[H_CHECKPOINT].decode()
            session = headers.get(H_SESSION, b"")
        except (KeyError, ValueError, UnicodeDecodeError):
            log.warning("skipped a policy message with bad headers")
            return
        key = (run, version)
        if part == 0:
            self._parts[key] = {}  # a version published again starts over
        got = self._parts.setdefault(key, {})
        got[part] = value
        if set(got) == set(range(parts)):
            data = b"".join(got[p] for p in range(parts))
            for old in [k for k in self._parts if k[0] == run and k[1] <= version]:
                del self._parts[old]
            self.latest = PublishedPolicy(run, version, digest, checkpoint, data, session)
            self.finished.discard(run)  # a resumed learner publishes again under the same name
            self.changed_at = time.monotonic()

    def current(self) -> PublishedPolicy | None:
        """The newest version of a learner that has not finished, or None."""
        latest = self.latest
        return latest if latest is not None and latest.train_run not in self.finished else None


class PolicyFollower(Closing):
    """The actor's side: a :class:`PolicyBoard` fed from the bus by a consumer of its own.

    :meth:`poll` reads what arrived (never blocking longer than ``timeout_s``); :meth:`catch_up` reads the
    topic's history at start. A context manager (closing leaves its consumer group).
    """

    def __init__(self, kafka: KafkaConfig, *, train_run: str | None = None) -> None:
        topic = ensure_policy_topic(kafka)
        self.board = PolicyBoard(train_run)
        self._consumer = Consumer(kafka, f"drivelog-actor-{uuid.uuid4().hex[:12]}", [topic])

    @property
    def latest(self) -> PublishedPolicy | None:
        return self.board.latest

    @property
    def finished(self) -> set[str]:
        return self.board.finished

    @property
    def changed_at(self) -> float:
        return self.board.changed_at

    def current(self) -> PublishedPolicy | None:
        return self.board.current()

    def catch_up(self, timeout_s: float = 30.0) -> None:
        """Read the topic up to its end: until the partition is assigned and a poll finds nothing new."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.poll(0.5) and self._consumer.assignment:
                return

    def poll(self, timeout_s: float = 0.0) -> bool:
        """Read every message that is there (waiting up to ``timeout_s`` for the first); True if any came."""
        got = False
        while True:
            messages = self._consumer.poll(500, timeout_s)
            if not messages:
                return got
            got, timeout_s = True, 0.0
            for msg in messages:
                self.board.take(msg.headers, msg.value)

    def close(self) -> None:
        self._consumer.close()
