"""drivelog.train.core: the learning core, which imports nothing else of ``drivelog.train``.

:mod:`.ppo` (PPO and LFPPO: the update, read top to bottom like the paper), :mod:`.levy` (Mantegna's
Lévy-flight steps and the Gaussian ablation), :mod:`.config` (their hyper-parameters, the paper's Table 1),
:mod:`.policy` (the actor-critic, its weight hash, checkpoint files), :mod:`.policy_driver` (a checkpoint
driving the ego: ``policy:<checkpoint>``), :mod:`.session_hints` (the session a checkpoint was trained in).
Public names are imported lazily (PEP 562): ``import drivelog.train.core.config`` loads no torch::

    from drivelog.train.core import PPOConfig, make_learner, load_policy_driver
"""

from __future__ import annotations

from drivelog.lazy import exports

_EXPORTS = {
    "PPO": "ppo", "LFPPO": "ppo", "Batch": "ppo", "make_learner": "ppo", "derive_seed": "ppo",
    "PPOConfig": "config", "LevyConfig": "config", "ALGOS": "config", "PPO_PRESETS": "config",
    "mantegna_steps": "levy", "gaussian_steps": "levy",
    "ActorCritic": "policy", "save_checkpoint": "policy", "load_checkpoint": "policy", "state_hash": "policy",
    "PolicyDriver": "policy_driver", "load_policy_driver": "policy_driver", "resolve_policy": "policy_driver",
    "BUNDLED_POLICIES": "policy_driver",
    "policy_session": "session_hints",
}

__getattr__, __all__ = exports(__name__, _EXPORTS)
