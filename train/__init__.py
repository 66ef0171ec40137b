"""drivelog.train: reinforcement learning on recorded driving, in floors (tests/test_layering.py):

- :mod:`drivelog.train.core`: PPO, LFPPO and its Lévy flights, their config, the actor-critic, the policy driver;
- :mod:`drivelog.train.base`: a training run's config, seeds, checkpoints and iterations table (on ``core``);
- :mod:`drivelog.train.sources`, :mod:`drivelog.train.evaluation`, :mod:`drivelog.train.offline`: experience,
  held-out evaluation and statistics, datasets and BC (on ``base``);
- here: the gymnasium env (:mod:`.env`, :mod:`.registration`), the training loop (:mod:`.trainer`), the demo
  and the bundled policy (:mod:`.demo`, :mod:`.bundle`); above them :mod:`drivelog.train.research` (comparisons
  and the paper's protocol, imported by the CLI only).

Public names are imported lazily (PEP 562), so ``import drivelog.train.core.config`` (what ``drivelog --help``
needs) loads neither torch nor libsumo; importing this package registers the gymnasium ids
``drivelog/Urban-v1`` (release r3's task), ``drivelog/Urban-v0`` and ``drivelog/Suburban-v0``
(:mod:`.registration`)::

    from drivelog.train import DriveEnv, TrainConfig, Trainer"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {
    "DriveEnv": "env", "EnvConfig": "env",
    "PPOConfig": "core.config", "LevyConfig": "core.config", "ALGOS": "core.config",
    "TrainConfig": "base.run_config", "SimConfig": "base.run_config",
    "Trainer": "trainer", "TrainResult": "trainer",
    "resolve_resume": "base.checkpoints", "latest_checkpoint": "base.checkpoints",
    "checkpoint_path": "base.checkpoints",
    "Source": "sources.source", "make_source": "sources.source", "SimSource": "sources.sim",
    "Rollout": "sources.rollout", "PolicySnapshot": "sources.rollout", "EpisodeStats": "sources.rollout",
    "PolicyDriver": "core.policy_driver", "load_policy_driver": "core.policy_driver",
    "ActorCritic": "core.policy", "save_checkpoint": "core.policy", "load_checkpoint": "core.policy",
    "state_hash": "core.policy",
    "PPO": "core.ppo", "LFPPO": "core.ppo", "Batch": "core.ppo", "make_learner": "core.ppo",
    "demo_train": "demo",
}


def _register_gym_ids() -> None:
    from drivelog.train.registration import register

    register()


_register_gym_ids()

__getattr__, __all__ = exports(__name__, _EXPORTS)
