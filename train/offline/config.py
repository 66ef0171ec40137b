"""Configuration of the offline learners, behaviour cloning and discrete CQL (no torch here, so ``drivelog --help``
stays fast)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivelog.errors import ConfigError
from drivelog.store.home import check_name, fresh_name
from drivelog.train.core.config import PPOConfig


@dataclass(frozen=True, kw_only=True)
class BCConfig:
    """One behaviour-cloning run (``drivelog train --algo bc``)."""

    dataset: str
    """Dataset name (datasets/<name>/, built by drivelog dataset build)."""
    epochs: int = 50
    """Passes over the training episodes' transitions."""
    val_fraction: float = 0.1
    """Share of the dataset's episodes held out to measure validation accuracy (0: none)."""
    fit_value: bool = True
    """Also fit the critic on the dataset's discounted returns (else the value head stays untrained, and
    PPO fine-tuning fits it first)."""
    seed: int = 1
    """Seed of the weights' init, the validation split and the shuffles."""
    threads: int = 1
    """torch threads."""
    run_name: str | None = None
    """Run name (default <dataset>-bc-s<seed>-<UTC time>-<random>)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """Network width (hidden), lr, minibatch_size, gamma, max_norm, adam_eps, weight_decay, value_coef."""

    def __post_init__(self) -> None:
        check_name(self.dataset, flag="--dataset", what="dataset name")
        if self.epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}", flag="--epochs")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"val fraction must be in [0, 1), got {self.val_fraction}", flag="--val-fraction")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}", flag="--seed")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}", flag="--threads")
        if self.run_name is not None:
            check_name(self.run_name, flag="--run-name", what="run name")

    def make_run_name(self) -> str:
        return self.run_name or fresh_name(self.dataset, "bc", f"s{self.seed}")


@dataclass(frozen=True, kw_only=True)
class CQLConfig:
    """One discrete Conservative Q-Learning run (``drivelog train --algo cql``); the network's width, lr, gamma,
    max_norm, adam_eps and weight_decay are ``ppo``'s."""

    dataset: str
    """Dataset name (datasets/<name>/, built by drivelog dataset build)."""
    epochs: int = 50
    """Passes over the training episodes' transitions (each pass: one gradient step per batch)."""
    val_fraction: float = 0.1
    """Share of the dataset's episodes held out to measure validation agreement (0: none)."""
    alpha: float = 1.0
    """Weight of the CQL(H) term, mean of logsumexp_a Q(s, a) - Q(s, a_data) (0: plain double DQN)."""
    tau: float = 0.005
    """Polyak rate of the target network, per gradient step."""
    batch_size: int = 256
    """Transitions per gradient step."""
    seed: int = 1
    """Seed of the weights' init, the validation split and the shuffles."""
    threads: int = 1
    """torch threads."""
    run_name: str | None = None
    """Run name (default <dataset>-cql-s<seed>-<UTC time>-<random>)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """Network width (hidden), lr, gamma, max_norm, adam_eps, weight_decay."""

    def __post_init__(self) -> None:
        BCConfig(dataset=self.dataset, epochs=self.epochs, val_fraction=self.val_fraction, seed=self.seed,
                 threads=self.threads, run_name=self.run_name)  # the fields they share, checked alike
        if not 0.0 <= self.alpha < math.inf:
            raise ConfigError(f"cql alpha must be finite and >= 0, got {self.alpha}", flag="--cql-alpha")
        if not 0.0 < self.tau <= 1.0:
            raise ConfigError(f"cql tau must be in (0, 1], got {self.tau}", flag="--cql-tau")
        if self.batch_size < 1:
            raise ConfigError(f"cql batch size must be >= 1, got {self.batch_size}", flag="--cql-batch-size")

    def make_run_name(self) -> str:
        return self.run_name or fresh_name(self.dataset, "cql", f"s{self.seed}")
