"""Configuration of behaviour cloning (no torch here, so ``drivelog --help`` stays fast)."""

from __future__ import annotations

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
