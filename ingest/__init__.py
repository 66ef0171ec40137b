"""drivelog.ingest: SUMO sessions recorded tick by tick into MCAP, and the Kafka side that carries them.

- :mod:`drivelog.ingest.sim`: libsumo, networks, scenarios, sessions (observation, reward, shaping), drivers.
- :mod:`drivelog.ingest.recorder`: drives a session with a driver and writes every tick to the run's MCAP
  file and to extra :class:`~drivelog.ingest.recorder.RunSink` s (Kafka's among them, given by the caller).
- :mod:`drivelog.ingest.kafka`: the Kafka client, the run sink and publisher, the archiver and its spool, and
  the local broker.

``sim`` and ``kafka`` do not import each other (tests/test_layering.py). Public names are imported lazily
(PEP 562), so importing one sub-package loads neither libsumo nor confluent-kafka for the other::

    from drivelog.ingest import Recorder, RunConfig
"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {"Recorder": "recorder", "RunConfig": "recorder", "RunSummary": "recorder",
            "EpisodeSummary": "recorder", "RunSink": "recorder"}

__getattr__, __all__ = exports(__name__, _EXPORTS)
