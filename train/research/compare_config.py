"""What a comparison is: :class:`CompareConfig` (arms x training seeds x settings; each field a ``drivelog
compare`` flag), its arms, and the names of its training runs and evaluations.

:mod:`drivelog.train.research.compare` runs a comparison, :mod:`drivelog.train.research.report` writes its
report; both read the comparison from here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from drivelog.errors import ConfigError
from drivelog.ingest.sim.scenarios import get_scenario
from drivelog.ingest.sim.session import SessionConfig
from drivelog.store.metrics import MAX_EPISODE_TICKS
from drivelog.store.tables import MAX_STEPS_LIMIT
from drivelog.train.base.run_config import TrainConfig, train_session
from drivelog.train.core.config import ALGOS, PPOConfig
from drivelog.train.evaluation.evaluate import held_out_run_seeds
from drivelog.train.offline.config import BCConfig

TABLE1_LR = 3e-5
"""The paper's Table 1 learning rate: every comparison's first setting (the sweep adds others)."""
OFFLINE_ARMS = ("bc", "bc+ppo")
"""Arms that learn from ``--dataset``: behaviour cloning, and behaviour cloning then PPO."""
ARMS = (*ALGOS, *OFFLINE_ARMS)
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


@dataclass(frozen=True, kw_only=True)
class CompareConfig:
    """One comparison: arms x training seeds x settings, evaluated on shared held-out episodes."""

    algos: tuple[str, ...] = ALGOS
    """Arms, comma-separated: ppo, lfppo, ppo_gauss (the Gaussian-noise ablation), bc and bc+ppo (need
    --dataset)."""
    scenario: str = "urban"
    """Scenario to train and evaluate in (default urban; --protocol paper runs urban and suburban unless one is
    given)."""
    seeds: int = 10
    """Training seeds per arm and setting: 1..SEEDS."""
    iterations: int = 50
    """Training iterations per run."""
    episodes: int = 100
    """Held-out evaluation episodes per final checkpoint (the same episodes for every run)."""
    episodes_per_iteration: int = 8
    """Rollout episodes per training iteration."""
    max_steps: int = MAX_EPISODE_TICKS
    """Ticks before a training episode is truncated."""
    eval_max_steps: int = MAX_EPISODE_TICKS
    """Ticks before an evaluation episode times out (default 2,000 = 100 s, the success deadline; --protocol
    paper uses --max-steps for both)."""
    sweep_lr: tuple[float, ...] = ()
    """Learning rates of the one sweep (comma-separated), run on every arm equally; empty: Table 1 only."""
    sweep_seeds: int = 1
    """Training seeds (1..N) the sweep trains before it chooses the tuned lr."""
    seed_base: int = 0
    """Held-out evaluation seed base (see drivelog eval --seed-base)."""
    sample: bool = False
    """Evaluate the sampling policy (seeded per episode) instead of the greedy one; report in <name>-sample/."""
    envs: int = 1
    """Rollout envs per training run (1 runs in this process)."""
    threads: int = 1
    """torch threads."""
    name: str | None = None
    """Comparison name: run-name prefix and reports/<name>/ (default <scenario>-<algos>-s<seeds>-i<iterations>)."""
    dataset: str | None = None
    """Dataset of the bc and bc+ppo arms (drivelog dataset build)."""
    bc_epochs: int = 50
    """Behaviour-cloning epochs of the bc arm (and of the start of bc+ppo)."""

    def __post_init__(self) -> None:
        bad = [a for a in self.algos if a not in ARMS]
        if not self.algos or bad:
            raise ConfigError(f"unknown algorithm {bad[0] if bad else '(none)'}; choose from {', '.join(ARMS)}",
                              flag="--algos")
        if any(a in OFFLINE_ARMS for a in self.algos):
            if self.dataset is None:
                raise ConfigError("the bc and bc+ppo arms learn from a dataset: give --dataset NAME",
                                  flag="--dataset")
            self.bc_config(1)  # validates --dataset, --bc-epochs
        if len(set(self.algos)) != len(self.algos):
            raise ConfigError("an algorithm is listed twice", flag="--algos")
        get_scenario(self.scenario)
        for flag, value in (("--seeds", self.seeds), ("--iterations", self.iterations),
                            ("--episodes", self.episodes), ("--sweep-seeds", self.sweep_seeds)):
            if value < 1:
                raise ConfigError(f"must be >= 1, got {value}", flag=flag)
        if self.sweep_seeds > self.seeds:
            raise ConfigError(f"sweep seeds ({self.sweep_seeds}) must be <= seeds ({self.seeds})",
                              flag="--sweep-seeds")
        if any(not lr > 0 for lr in self.sweep_lr):
            raise ConfigError("learning rates must be > 0", flag="--sweep-lr")
        if self.name is not None and not _NAME.fullmatch(self.name):
            raise ConfigError(f"name {self.name!r} must be letters, digits, '.', '_' or '-'", flag="--name")
        if not 1 <= self.eval_max_steps <= MAX_STEPS_LIMIT:
            raise ConfigError(f"must be in [1, {MAX_STEPS_LIMIT}] (what the store holds), got {self.eval_max_steps}",
                              flag="--eval-max-steps")
        held_out_run_seeds(self.seed_base, self.episodes)
        self.train_config("ppo", 1, TABLE1_LR)  # validates --max-steps, --envs, --episodes-per-iteration

    @property
    def label(self) -> str:
        return self.name or f"{self.scenario}-{'-'.join(self.algos)}-s{self.seeds}-i{self.iterations}"

    @property
    def lrs(self) -> tuple[float, ...]:
        """Table 1's lr first, then the sweep's others."""
        return (TABLE1_LR, *[lr for lr in self.sweep_lr if lr != TABLE1_LR])

    def run_name(self, algo: str, seed: int, lr: float) -> str:
        if algo == "bc":  # no lr of the settings applies: one BC run per seed
            return f"{self.label}-bc-s{seed}"
        return f"{self.label}-lr{lr:g}-{algo.replace('+', '-')}-s{seed}"

    @property
    def online_algos(self) -> tuple[str, ...]:
        """The arms with training rollouts (all but bc)."""
        return tuple(a for a in self.algos if a != "bc")

    def bc_config(self, seed: int) -> BCConfig:
        """The behaviour cloning of the bc arm (and of bc+ppo's start) for ``seed``."""
        assert self.dataset is not None
        return BCConfig(dataset=self.dataset, epochs=self.bc_epochs, seed=seed, threads=self.threads,
                        run_name=self.run_name("bc", seed, TABLE1_LR))

    def eval_id(self, algo: str, seed: int, lr: float) -> str:
        mode = "-sample" if self.sample else ""
        return f"eval-{self.run_name(algo, seed, lr)}-b{self.seed_base}-n{self.episodes}{mode}"

    @property
    def report_name(self) -> str:
        """Folder of the report under reports/: the name, plus -sample for a sampling-policy evaluation."""
        return self.label + ("-sample" if self.sample else "")

    @property
    def eval_session(self) -> SessionConfig:
        """The held-out episodes' session: ``eval_max_steps`` long (the rest is each checkpoint's own)."""
        return SessionConfig(max_steps=self.eval_max_steps)

    def train_config(self, algo: str, seed: int, lr: float) -> TrainConfig:
        """Table 1 with ``lr``: the one thing a setting changes (bc+ppo trains with ppo)."""
        return TrainConfig(algo="ppo" if algo == "bc+ppo" else algo, scenario=self.scenario, iterations=self.iterations, seed=seed,
                           envs=self.envs, episodes_per_iteration=self.episodes_per_iteration,
                           session=train_session(max_steps=self.max_steps), threads=self.threads,
                           run_name=self.run_name(algo, seed, lr), ppo=PPOConfig(lr=lr))
