"""drivelog.train: reinforcement learning on recorded driving: the env, the learners, their experience, and
their evaluation.

- :mod:`drivelog.train.core`: the learning core (PPO, LFPPO and its Lévy flights, their config, the
  actor-critic and its checkpoints, the policy as an ego driver);
- :mod:`drivelog.train.base`: the ground floor (a training run's config, seeds, checkpoints and
  iterations table);
- :mod:`drivelog.train.sources`: experience (sim rollouts, the Kafka actor-learner and its policy bus, replay
  of a recording, the episode batcher, the consumed-stream format);
- :mod:`drivelog.train.evaluation`: held-out evaluation, re-simulation, the learning curve, statistics;
- :mod:`drivelog.train.research`: comparisons of learners and the paper's protocol, with their reports;
- :mod:`drivelog.train.offline`: datasets from the store and learning from them;
- here: the gymnasium env (:mod:`.env`, :mod:`.registration`), the training loop (:mod:`.trainer`), the demo
  and the bundled policy (:mod:`.demo`, :mod:`.bundle`).

Floors: ``core`` <- ``base`` <- ``sources``, ``evaluation``, ``offline`` <- the trainer <- ``research``
(tests/test_layering.py).
Public names are imported lazily (PEP 562), so ``import drivelog.train.core.config`` (what ``drivelog --help``
needs) does not load torch or libsumo::

    from drivelog.train import DriveEnv, TrainConfig, Trainer

Importing it registers the gymnasium ids ``drivelog/Urban-v0`` and ``drivelog/Suburban-v0``
(:mod:`drivelog.train.registration`).
"""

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
