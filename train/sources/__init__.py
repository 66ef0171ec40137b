"""drivelog.train.sources: the learner's experience, behind one interface (:mod:`.source`: ``Source``,
``make_source``).

:mod:`.sim` (rollouts recorded from SUMO, in-process or in worker processes; :mod:`.rollout` turns recorded
ticks into transitions), :mod:`.kafka` (actor processes over Kafka: :mod:`.actor` records and publishes,
:mod:`.policy_bus` carries the weights), :mod:`.replay` (a recording, such as the stream a Kafka learner
consumed: :mod:`.consumed_stream`), and :mod:`.assembler` (whole episodes batched from interleaved ticks).
Public names are imported lazily (PEP 562)::

    from drivelog.train.sources import make_source, PolicySnapshot
"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {
    "Source": "source", "make_source": "source",
    "SimSource": "sim",
    "KafkaSource": "kafka",
    "ReplaySource": "replay",
    "Rollout": "rollout", "PolicySnapshot": "rollout", "EpisodeStats": "rollout", "RolloutTask": "rollout",
    "run_rollout": "rollout",
    "EpisodeBatcher": "assembler",
    "ConsumedWriter": "consumed_stream", "read_stream": "consumed_stream",
    "run_actor": "actor",
    "PolicyPublisher": "policy_bus", "PolicyFollower": "policy_bus",
}

__getattr__, __all__ = exports(__name__, _EXPORTS)
