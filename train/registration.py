"""Gymnasium ids for drivelog's tasks: ``gymnasium.make("drivelog/Urban-v0")`` and ``"drivelog/Suburban-v0"``.

Importing :mod:`drivelog.train` registers them (gymnasium has no plugin discovery, so the import is the
hook); ``gymnasium.make("drivelog.train:drivelog/Urban-v0")`` does the import itself. Keyword arguments are
:class:`~drivelog.ingest.sim.session.SessionConfig` fields (:meth:`~drivelog.train.env.EnvConfig.of`):
``decision_ticks``, ``max_steps``, ``reward`` (a preset name or a ``RewardConfig``), ``action_set``,
``actor_radius_m``, ``assist``, ...; plus ``networks_dir``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

ENV_IDS = {"drivelog/Urban-v0": "urban", "drivelog/Suburban-v0": "suburban"}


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
                         kwargs={"scenario": scenario}, disable_env_checker=False)
