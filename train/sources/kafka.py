"""The ``kafka`` source: the learner's side of the actor-learner loop over Kafka.

Per iteration (:meth:`KafkaSource.next_batch`): publish the weights that should act on ``<prefix>policy``
(:class:`~drivelog.train.sources.policy_bus.PolicyPublisher`), then consume ``<prefix>ego`` as consumer group
``drivelog-learner-<train_run>`` until the :class:`~drivelog.train.sources.assembler.EpisodeBatcher` has a
batch, then commit. Only ticks of this learner's actors count (run ids ``<train_run>+...``, see
``drivelog.train.sources.actor``); other runs on the topic are skipped by their ``run_id`` header without
decoding, messages that break the contract (``docs/kafka.md``) are skipped and counted.

Order and offsets. Messages are processed one at a time in the order the consumer returns them; the tick that
completes a batch ends it, and the rest of that poll waits, unprocessed, for the next batch. Every processed
tick of this run is appended to the consumed stream (``drivelog.train.sources.consumed_stream``) *before* it
is assembled, so the file holds exactly the processing order, and a ``batch`` mark after each batch. After a
batch the file is flushed and the offsets of the processed messages are committed (synchronously), so a
restarted learner goes on after the last batch; ticks of episodes still open at that point are not read again,
and those episodes are dropped as partial. Nothing is ever used twice.
"""

from __future__ import annotations

import collections
import logging
import time
from collections import Counter

from drivelog.errors import TrainError
from drivelog.ingest.kafka.client import KafkaConfig, TopicOffsets, ensure_topics
from drivelog.ingest.kafka.consumer import Consumer, Received
from drivelog.ingest.kafka.messages import Skip, parse_channel_message
from drivelog.ingest.kafka.sink import H_RUN
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.train.base.run_config import StreamConfig
from drivelog.train.sources.actor import RUN_SEPARATOR
from drivelog.train.sources.assembler import EpisodeBatcher, StreamStats
from drivelog.train.sources.consumed_stream import BatchMark, ConsumedWriter, consumed_path
from drivelog.train.sources.policy_bus import PolicyPublisher
from drivelog.train.sources.rollout import PolicySnapshot, Rollout

log = logging.getLogger("drivelog.train")

POLL_MESSAGES = 500
POLL_TIMEOUT_S = 0.2


def learner_group(train_run: str) -> str:
    """The learner's consumer group."""
    return f"drivelog-learner-{train_run}"


class KafkaSource:
    """Batches from actors over Kafka (module docstring). ``close`` tells the actors the learner is done."""

    name = "kafka"

    def __init__(self, config: StreamConfig, kafka: KafkaConfig, *, start_iteration: int = 0,
                 record_consumed: bool = True) -> None:
        self.config, self.kafka = config, kafka
        self.iteration = start_iteration
        self.topic = kafka.topic(Channel.EGO.value)
        self.group = learner_group(config.train_run)
        self.batcher = EpisodeBatcher(episodes=config.episodes, max_policy_lag=config.max_policy_lag)
        self.skipped: Counter[str] = Counter()
        """Messages not used, by reason: ``other runs`` (not this learner's actors) and contract violations."""
        self._prefix = f"{config.train_run}{RUN_SEPARATOR}".encode()
        self._pending: collections.deque[Received] = collections.deque()
        self._offsets: TopicOffsets = {}
        self._heard_at = time.monotonic()
        self._closed = False
        ensure_topics(kafka, [self.topic])  # also checks that the cluster answers
        self.publisher = PolicyPublisher(kafka, config.train_run, config.session)
        self.writer: ConsumedWriter | None = None
        self._consumer: Consumer | None = None
        try:
            if record_consumed:
                self.writer = ConsumedWriter(
                    consumed_path(Home(config.home), config.train_run, start_iteration),
                    train_run=config.train_run,
                    info={"start_iteration": start_iteration, "bootstrap": kafka.bootstrap, "topic": self.topic,
                          "group": self.group, "episodes_per_batch": config.episodes,
                          "max_policy_lag": config.max_policy_lag})
            self._consumer = Consumer(kafka, self.group, [self.topic])
        except BaseException:
            self.close()
            raise

    @property
    def stats(self) -> StreamStats:
        return self.batcher.stats

    @property
    def consumed_file(self) -> str | None:
        """The consumed stream's path, when one is recorded."""
        return str(self.writer.path) if self.writer is not None else None

    def next_batch(self, policy: PolicySnapshot) -> Rollout:
        """Publish ``policy``, then block until its actors' ticks make a batch (or ``idle_timeout_s`` passes)."""
        started = time.perf_counter()
        self.publisher.publish(policy)
        self.batcher.begin(policy)
        self._heard_at = time.monotonic()
        while True:
            msg = self._next_message()
            if msg is not None and self._feed(msg):
                break
            if time.monotonic() - self._heard_at > self.config.idle_timeout_s:
                raise TrainError(
                    f"no ticks from the actors of {self.config.train_run} on {self.topic} for "
                    f"{self.config.idle_timeout_s:g} s: start some with `drivelog actor --kafka "
                    f"{self.kafka.bootstrap} --topic-prefix {self.kafka.topic_prefix}` (or raise --idle-timeout)")
        rollout = self.batcher.take(time.perf_counter() - started)
        if self.writer is not None:
            self.writer.batch(BatchMark(self.iteration, rollout.env_steps,
                                        [(e.run_id, e.episode) for e in rollout.episodes]))
        assert self._consumer is not None
        self._consumer.commit(self._offsets)
        self.iteration += 1
        return rollout

    def _next_message(self) -> Received | None:
        """The next message in consumption order, polling (up to 0.2 s) when none is pending; None if none came."""
        if not self._pending:
            assert self._consumer is not None
            self._pending.extend(self._consumer.poll(POLL_MESSAGES, POLL_TIMEOUT_S))
        return self._pending.popleft() if self._pending else None

    def _feed(self, msg: Received) -> bool:
        """Process one message; True when it completed the batch."""
        self._offsets[(msg.topic, msg.partition)] = msg.offset + 1
        if not msg.headers.get(H_RUN, b"").startswith(self._prefix):
            self.skipped["other runs"] += 1
            return False
        try:
            run_id, _entry = parse_channel_message(Channel.EGO, msg)
        except Skip as reason:
            self.skipped[str(reason)] += 1
            return False
        ego = codec.decode(Channel.EGO, msg.value)
        assert isinstance(ego, codec.Ego)
        self._heard_at = time.monotonic()
        if self.writer is not None:
            self.writer.ego(run_id, ego, msg.value, msg.receipt_ns)
        return self.batcher.add(run_id, ego)

    def close(self) -> None:
        """Tell the actors to stop, leave the group, finish the consumed stream's file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.publisher.finish()
        except Exception as exc:  # noqa: BLE001 - closing must go on; the actors also stop when idle
            log.warning("could not tell the actors to stop: %s", exc)
        self.publisher.close()
        if self._consumer is not None:
            self._consumer.close()
            self._consumer = None
        if self.writer is not None:
            self.writer.close()
