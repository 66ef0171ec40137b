"""Configuration of a training run and of its sim source (no torch here, so ``drivelog --help`` stays fast).

Each :class:`TrainConfig` field is a ``drivelog train`` flag named after it (``episodes_per_iteration`` is
``--episodes-per-iteration``; ``actor_radius_m`` is ``--actor-radius`` as in ``drivelog record``); the field's
docstring is its ``--help``. The learner's own hyper-parameters are :class:`~drivelog.train.config.PPOConfig`
and :class:`~drivelog.train.config.LevyConfig`, whose defaults are the paper's Table 1.
"""

from __future__ import annotations

import re
import secrets
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from drivelog.errors import ConfigError, UsageError
from drivelog.ingest.scenarios import get_scenario
from drivelog.ingest.session import SessionConfig
from drivelog.store.metrics import MAX_EPISODE_TICKS

from .config import ALGOS, LevyConfig, PPOConfig
from .seeds import MAX_ENVS

SOURCE_KINDS = ("sim", "kafka", "replay:<run>")
_RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def check_source_spec(spec: str) -> str:
    """Validate a ``--source`` value (``sim``, ``kafka``, ``replay:<run>``); returns it."""
    if spec in ("sim", "kafka") or (spec.startswith("replay:") and len(spec) > len("replay:")):
        return spec
    raise ConfigError(f"unknown source {spec!r}; choose one of: {', '.join(SOURCE_KINDS)}", flag="--source")


def require_available(spec: str) -> str:
    """``spec`` when this build has that source; UsageError naming ``--source`` otherwise."""
    if check_source_spec(spec) != "sim":
        raise UsageError(f"source {spec!r} is not available in this build yet (sim is)", flag="--source")
    return spec


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """The simulator source: ``episodes`` per iteration split over ``envs`` recorded runs."""

    home: Path
    """Data home the rollout runs are written to."""
    scenario: str
    train_run: str
    """Training run name; rollout run ids are ``<train_run>-i<iteration>-e<env>``."""
    seed: int
    """Training seed: run seeds and sampling seeds derive from it (``drivelog.train.seeds``)."""
    session: SessionConfig
    envs: int = 1
    episodes: int = 8
    threads: int = 1
    """torch threads per rollout process."""
    processes: bool | None = None
    """Run envs in worker processes; None means "when envs > 1". False runs them one after another here (the
    same tasks, so the same batches: a check that results do not depend on process timing)."""

    def __post_init__(self) -> None:
        if not 1 <= self.envs <= MAX_ENVS:
            raise ConfigError(f"envs must be in [1, {MAX_ENVS}], got {self.envs}", flag="--envs")
        if self.episodes < self.envs:
            raise ConfigError(f"episodes per iteration ({self.episodes}) must be >= envs ({self.envs})",
                              flag="--episodes-per-iteration")
        if -(-self.episodes // self.envs) > 999:
            raise ConfigError("at most 999 episodes per env and iteration", flag="--episodes-per-iteration")

    @property
    def env_episodes(self) -> tuple[int, ...]:
        """Episodes each env records per iteration: near-equal, the first ones get the remainder."""
        base, extra = divmod(self.episodes, self.envs)
        return tuple(base + (1 if e < extra else 0) for e in range(self.envs))

    @property
    def use_processes(self) -> bool:
        return self.envs > 1 if self.processes is None else self.processes


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One training run. Field ``foo_bar`` is the flag ``--foo-bar``; ``ppo`` and ``levy`` have their own."""

    algo: str = "ppo"
    """Learner: ppo, lfppo (PPO + Lévy-flight jumps) or ppo_gauss (Gaussian jumps, the ablation)."""
    scenario: str = "urban"
    """Scenario to train in (see drivelog scenarios)."""
    source: str = "sim"
    """Where batches come from: sim (SUMO here), kafka (actors), replay:<run> (a recording)."""
    iterations: int = 100
    """Iterations (rollout + update) in total; a resumed run continues up to this many."""
    seed: int = 1
    """Training seed: weights, shuffles, jumps, rollout traffic and action sampling derive from it."""
    envs: int = 1
    """Rollout envs: 1 runs in this process, K > 1 in K worker processes (one SUMO each)."""
    episodes_per_iteration: int = 8
    """Episodes recorded per iteration (split over the envs); the batch is all their transitions."""
    max_steps: int = MAX_EPISODE_TICKS
    """Ticks (0.05 s) before a rollout episode is truncated; 2,000 is the success time limit (100 s)."""
    actor_radius_m: float | None = None
    """Record only actors within this many metres of the ego in rollout runs (default: all)."""
    threads: int = 1
    """torch threads in the learner and in each rollout process."""
    run_name: str | None = None
    """Training run name (default <scenario>-<algo>-s<seed>-<UTC time>-<random>)."""
    index_after: bool = True
    """Index each iteration's rollout runs into the store's catalog when an indexer is wired."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    levy: LevyConfig = field(default_factory=LevyConfig)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"unknown algorithm {self.algo!r}; choose one of {', '.join(ALGOS)}", flag="--algo")
        get_scenario(self.scenario)
        check_source_spec(self.source)
        if self.iterations < 1:
            raise ConfigError(f"iterations must be >= 1, got {self.iterations}", flag="--iterations")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}", flag="--seed")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}", flag="--threads")
        if self.run_name is not None and not _RUN_NAME.fullmatch(self.run_name):
            raise ConfigError(f"run name {self.run_name!r} must be letters, digits, '.', '_' or '-'",
                              flag="--run-name")
        self.sim_config(Path("."), "check")  # validates --max-steps, --actor-radius, --envs, --episodes-...

    @property
    def session(self) -> SessionConfig:
        """Session config of the rollout episodes."""
        return SessionConfig(max_steps=self.max_steps, actor_radius_m=self.actor_radius_m)

    def sim_config(self, home_root: Path, train_run: str) -> SimConfig:
        """Config of the sim source for this run."""
        return SimConfig(home=home_root, scenario=self.scenario, train_run=train_run, seed=self.seed,
                         session=self.session, envs=self.envs, episodes=self.episodes_per_iteration,
                         threads=self.threads)

    def make_run_name(self) -> str:
        """``run_name``, or a fresh ``<scenario>-<algo>-s<seed>-<UTC time>-<random>``."""
        if self.run_name:
            return self.run_name
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        return f"{self.scenario}-{self.algo}-s{self.seed}-{stamp}-{secrets.token_hex(2)}"

    def to_dict(self) -> dict[str, Any]:
        """Plain data (what checkpoints store as ``config``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The inverse of :meth:`to_dict`."""
        values = dict(data)
        values["ppo"] = PPOConfig(**values.get("ppo", {}))
        values["levy"] = LevyConfig(**values.get("levy", {}))
        return cls(**values)
