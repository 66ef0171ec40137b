"""drivelog.train: the driving env, PPO/LFPPO, sources, the training loop and the policy driver.

Public names are imported lazily (PEP 562), so ``import drivelog.train.config`` (what ``drivelog --help``
needs) does not load torch or libsumo::

    from drivelog.train import DriveEnv, TrainConfig, Trainer

Importing it registers the gymnasium ids ``drivelog/Urban-v0`` and ``drivelog/Suburban-v0``
(:mod:`drivelog.train.registration`).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DriveEnv": "env", "EnvConfig": "env",
    "PPOConfig": "config", "LevyConfig": "config", "ALGOS": "config",
    "TrainConfig": "run_config", "SimConfig": "run_config",
    "Trainer": "trainer", "TrainResult": "trainer",
    "resolve_resume": "checkpoints", "latest_checkpoint": "checkpoints", "checkpoint_path": "checkpoints",
    "Source": "sources", "SimSource": "sources", "Rollout": "rollout", "make_source": "sources",
    "PolicySnapshot": "rollout", "EpisodeStats": "rollout",
    "PolicyDriver": "policy_driver", "load_policy_driver": "policy_driver",
    "ActorCritic": "policy", "save_checkpoint": "policy", "load_checkpoint": "policy", "state_hash": "policy",
    "PPO": "ppo", "LFPPO": "ppo", "Batch": "ppo", "make_learner": "ppo",
    "demo_train": "demo",
}
__all__ = list(_EXPORTS)


def _register_gym_ids() -> None:
    from .registration import register

    register()


_register_gym_ids()


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'drivelog.train' has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
