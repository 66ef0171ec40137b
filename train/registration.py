"""Gymnasium ids for drivelog's tasks: ``gymnasium.make("drivelog/Urban-v1")`` (release r3's task, the shipped
policies'), ``"drivelog/Urban-v0"`` (release r2's: every default) and ``"drivelog/Suburban-v0"``.

Importing :mod:`drivelog.train` registers them (gymnasium has no plugin discovery, so the import is the
hook); ``gymnasium.make("drivelog.train:drivelog/Urban-v1")`` does the import itself. Keyword arguments are
:class:`~drivelog.ingest.sim.session.SessionConfig` fields (:meth:`~drivelog.train.env.EnvConfig.of`):
``decision_ticks``, ``max_steps``, ``reward`` (a preset name or a ``RewardConfig``), ``action_set``,
``lane_changes``, ``actor_radius_m``, ``assist``, ...; plus ``networks_dir``. An id's version changes when its
task does (gymnasium's convention): ``v1`` is ``v0`` with :data:`TASKS`' settings, which keyword arguments
still override.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

ENV_IDS = {"drivelog/Urban-v0": "urban", "drivelog/Suburban-v0": "suburban", "drivelog/Urban-v1": "urban"}
"""Each id's scenario."""
TASKS: dict[str, dict[str, str]] = {"drivelog/Urban-v1": {"action_set": "gentle", "lane_changes": "sumo",
                                                          "reward": "smooth"}}
"""The settings an id's task has beside ``drivelog train``'s defaults (an id not here: none). ``Urban-v1`` is
release r3's task: the ``gentle`` target speeds, SUMO's own lane changes, the ``smooth`` reward."""


def make_env(scenario: str, networks_dir: Any = None, **config: Any) -> Any:
    """The entry point behind the ids: a :class:`DriveEnv` on ``scenario`` with ``config``'s fields."""
    from drivelog.train.env import DriveEnv, EnvConfig

    return DriveEnv(EnvConfig.of(scenario, **config), networks_dir=networks_dir)


def register() -> None:
    """Register every id in :data:`ENV_IDS` (idempotent)."""
    for env_id, scenario in ENV_IDS.items():
        if env_id not in gym.registry:
            # max_episode_steps stays None: the env truncates at max_steps ticks itself
            gym.register(id=env_id, entry_point="drivelog.train.registration:make_env",
                         kwargs={"scenario": scenario, **TASKS.get(env_id, {})}, disable_env_checker=False)
