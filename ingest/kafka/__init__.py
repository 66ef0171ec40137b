"""drivelog.ingest.kafka: runs carried over Kafka, archived back into MCAP files, and the local broker.

:mod:`.client` and :mod:`.consumer` (the only modules that import confluent-kafka: config, producer and
topics; the consumer),
:mod:`.sink` (a recorder's run published as it is recorded, and a recorded file published after the fact),
:mod:`.archiver` (consumes the topics back into MCAP files through the on-disk :mod:`.spool`, each message
read against the contract by :mod:`.messages`;
:mod:`.retention` expires what never completes), :mod:`.broker` and :mod:`.broker_setup` (a single-node
broker run from Maven Central jars; ``pom.xml`` here lists them). Public names are imported lazily (PEP 562)::

    from drivelog.ingest.kafka import KafkaConfig, KafkaRunSink
"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {
    "KafkaConfig": "client", "Producer": "client", "Consumer": "consumer", "KafkaDeliveryError": "client",
    "Received": "consumer",
    "ensure_topics": "client", "check_reachable": "client",
    "KafkaPublisher": "sink", "KafkaRunSink": "sink", "publish_run_file": "sink", "topics": "sink",
    "Archiver": "archiver", "ArchiverConfig": "archiver", "ArchivedRun": "archiver",
    "ArchiveStats": "archiver",
    "Spool": "spool", "expire_incomplete": "retention", "enforce_spool_bound": "retention",
    "BrokerConfig": "broker_setup", "BrokerHandle": "broker",
}

__getattr__, __all__ = exports(__name__, _EXPORTS)
