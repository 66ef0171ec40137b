"""drivelog.ingest.sim: the simulated world a run is recorded from.

:mod:`.sumo` (the one module that imports libsumo; :mod:`.capture` reads a tick's state through it),
:mod:`.networks` and :mod:`.roadnet` (the road networks, built and read), :mod:`.scenarios` (which network,
traffic and ego route an episode seed means), :mod:`.session` (one SUMO episode stepped tick by tick),
:mod:`.shaping` (actions, observation and reward), :mod:`.drivers` (who chooses the ego's actions).
Public names are imported lazily (PEP 562): ``import drivelog.ingest.sim`` starts nothing::

    from drivelog.ingest.sim import SessionConfig, get_scenario, make_driver
"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {
    "SumoSim": "sumo", "sumo_version": "sumo",
    "Scenario": "scenarios", "get_scenario": "scenarios", "episode_seed": "scenarios",
    "NetworkFiles": "networks", "build_network": "networks", "RoadNet": "roadnet",
    "Session": "session", "SessionConfig": "session", "Tick": "session",
    "RewardConfig": "shaping", "reward_preset": "shaping", "observe": "shaping", "OBS_DIM": "shaping",
    "N_ACTIONS": "shaping",
    "Decision": "drivers", "Driver": "drivers", "BUILTIN_DRIVERS": "drivers", "make_driver": "drivers",
    "TickState": "capture",
}

__getattr__, __all__ = exports(__name__, _EXPORTS)
