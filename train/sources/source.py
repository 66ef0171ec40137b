"""Sources: where the learner's batches come from, behind one interface.

The learner calls ``source.next_batch(policy)`` once per iteration with the weights that should act (a
:class:`~drivelog.train.sources.rollout.PolicySnapshot`) and gets a
:class:`~drivelog.train.sources.rollout.Rollout`: a PPO :class:`~drivelog.train.core.ppo.Batch` plus the
episodes it came from and the runs that recorded them. A source owns its position (the sim source its
iteration counter, a Kafka source its consumer offsets, a replay source its place in the recording), so a
resumed trainer builds its source at the position it stopped.

``sim`` (:class:`~drivelog.train.sources.sim.SimSource`) records rollouts in the learner's process
(``envs=1``) or in ``envs`` worker processes. ``kafka`` (:class:`~drivelog.train.sources.kafka.KafkaSource`:
actor processes over Kafka) and ``replay:<run>`` (:class:`~drivelog.train.sources.replay.ReplaySource`: a
recording, such as the stream a Kafka learner consumed) batch whole episodes from a stream of ticks
(:mod:`drivelog.train.sources.assembler`); all three come from :func:`make_source`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from drivelog.errors import UsageError
from drivelog.train.base.run_config import SimConfig, StreamConfig, check_source_spec
from drivelog.train.sources.rollout import PolicySnapshot, Rollout
from drivelog.train.sources.sim import SimSource

if TYPE_CHECKING:
    from drivelog.ingest.kafka.client import KafkaConfig


class Source(Protocol):
    """Batches for the learner. ``next_batch`` blocks until one is ready; ``close`` releases workers."""

    name: str

    def next_batch(self, policy: PolicySnapshot) -> Rollout: ...

    def close(self) -> None: ...


def make_source(spec: str, sim: SimConfig, *, start_iteration: int = 0, start_ticks: int = 0,
                stream: StreamConfig | None = None, kafka: KafkaConfig | None = None,
                replace_runs: bool = False) -> Source:
    """The source a ``--source`` value names, positioned at ``start_iteration`` (``start_ticks`` ticks into the
    run's budget: the sim source's curriculum).

    ``kafka`` and ``replay:<run>`` take ``stream`` (default: built from ``sim`` with the default lag limit and
    no pacing); ``kafka`` needs the cluster (``kafka``), else a UsageError naming ``--kafka``. ``replace_runs``:
    the sim source may replace rollout run files of its own ids (a resumed run's), else it refuses to.
    """
    check_source_spec(spec)
    if spec == "sim":
        return SimSource(sim, start_iteration=start_iteration, start_ticks=start_ticks, replace_runs=replace_runs)
    stream = stream or StreamConfig(home=sim.home, train_run=sim.train_run, episodes=sim.episodes)
    if spec == "kafka":
        if kafka is None:
            raise UsageError("--source kafka needs the cluster the actors publish to: give --kafka HOST:PORT",
                             flag="--kafka")
        from drivelog.train.sources.kafka import KafkaSource  # confluent-kafka loads only for this source

        return KafkaSource(stream, kafka, start_iteration=start_iteration)
    from drivelog.train.sources.replay import ReplaySource

    return ReplaySource(spec, stream, start_iteration=start_iteration)
