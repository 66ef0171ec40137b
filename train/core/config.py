"""Configuration of the learning core: PPO hyper-parameters and the Lévy-flight perturbation of LFPPO.

Each field's docstring is its ``--help`` text; a field ``foo_bar`` of :class:`PPOConfig` is the flag
``--foo-bar``, a field of :class:`LevyConfig` is ``--levy-foo-bar`` (``levy_lambda`` stays ``--levy-lambda``), and
validation errors name that flag. Defaults are CleanRL-style PPO settings measured to learn drivelog's task
(docs/training.md); the paper's Table 1 (Sensors 2025, 25(6):1941) is the ``table1`` preset
(:data:`PPO_PRESETS`, ``--preset table1``).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal

from drivelog.errors import ConfigError

DecayTarget = Literal["scale", "lambda"]


class Algo(enum.StrEnum):
    """Learners: PPO, LFPPO (Lévy-flight jumps after each update) and ppo_gauss (Gaussian jumps, the ablation).
    A str, so a config's ``algo`` may be given as the plain name."""

    PPO = "ppo"
    LFPPO = "lfppo"
    PPO_GAUSS = "ppo_gauss"


ALGOS: tuple[str, ...] = tuple(Algo)

MANTEGNA_LAMBDA_MIN = 0.3
"""Smallest Lévy index for which Mantegna (1994) validated his algorithm (0.3 <= lambda <= 1.99)."""
MANTEGNA_LAMBDA_MAX = 1.99
"""Largest Lévy index Mantegna validated; at 2.0 sigma_u is 0 (sin(pi) = 0) and the steps vanish."""


def ppo_flag(name: str) -> str:
    """The command-line flag of a :class:`PPOConfig` field, e.g. ``eps_clip`` -> ``--eps-clip``."""
    return "--" + name.replace("_", "-")


def levy_flag(name: str) -> str:
    """The command-line flag of a :class:`LevyConfig` field, e.g. ``beta0`` -> ``--levy-beta0``."""
    bare = name.removeprefix("levy_")
    return "--levy-" + bare.replace("_", "-")


def _check(ok: bool, message: str, flag: str) -> None:
    if not ok:
        raise ConfigError(message, flag=flag)


def _check_not_nan(config: PPOConfig | LevyConfig, flag_of: Callable[[str], str]) -> None:
    """No float field may be NaN; checked first so the message says NaN rather than "out of range"."""
    for field in fields(config):
        value = getattr(config, field.name)
        if isinstance(value, float) and math.isnan(value):
            raise ConfigError(f"{field.name} is NaN", flag=flag_of(field.name))


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """Proximal Policy Optimization (clipped surrogate, GAE, value loss, entropy bonus, grad-norm clip, Adam)."""

    hidden: int = 128
    """Width of each of the two tanh hidden layers of the actor and of the critic (paper: 128)."""
    lr: float = 3e-4
    """Adam learning rate (paper: 3e-5)."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly from lr to 0 over the run's budget (its iterations, or --minutes);
    --no-anneal-lr keeps it constant (the table1 preset does)."""
    gamma: float = 0.99
    """Discount factor per decision (one held action: ``--decision-ticks`` ticks)."""
    gae_lambda: float = 0.95
    """GAE lambda: 0 is one-step TD, 1 is Monte-Carlo returns."""
    eps_clip: float = 0.2
    """PPO clip range: the ratio pi_new / pi_old is clipped to [1 - eps_clip, 1 + eps_clip] (paper: 0.15)."""
    k_epochs: int = 10
    """Passes over each batch per update (paper: 10)."""
    minibatch_size: int = 128
    """Transitions per minibatch: each epoch shuffles the batch and steps Adam once per this many; 0 uses
    ``minibatches`` instead (the paper's Table 1 split)."""
    minibatches: int = 4
    """Minibatches per epoch when ``minibatch_size`` is 0: the batch is split into this many near-equal parts."""
    max_norm: float = 1.0
    """Global L2 norm the gradient is clipped to before each Adam step (paper: 1.0)."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus in the loss (nats)."""
    value_coef: float = 0.5
    """Weight of the value loss, the mean squared error between V(s) and the GAE return."""
    weight_decay: float = 0.0
    """Adam (L2) weight decay of plain PPO; LFPPO uses ``LevyConfig.weight_decay`` instead."""
    adam_eps: float = 1e-5
    """Adam epsilon; 1e-5 as in CleanRL's PPO (PyTorch's 1e-8 makes tiny-gradient steps jumpy)."""
    off_policy_clip: float = 2.0
    """Upper clip c on the importance weight pi_old / mu of data collected by an older or perturbed policy mu
    (V-trace style truncation, see ``PPO.update``); must be >= 1, ``inf`` disables the truncation."""

    def __post_init__(self) -> None:
        _check_not_nan(self, ppo_flag)
        _check(self.hidden >= 1, f"hidden must be >= 1, got {self.hidden}", ppo_flag("hidden"))
        _check(self.lr > 0 and math.isfinite(self.lr), f"lr must be > 0, got {self.lr}", ppo_flag("lr"))
        _check(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}", ppo_flag("gamma"))
        _check(
            0.0 <= self.gae_lambda <= 1.0,
            f"gae_lambda must be in [0, 1], got {self.gae_lambda}",
            ppo_flag("gae_lambda"),
        )
        _check(
            0.0 < self.eps_clip < 1.0,
            f"eps_clip must be in (0, 1), got {self.eps_clip}",
            ppo_flag("eps_clip"),
        )
        _check(self.k_epochs >= 1, f"k_epochs must be >= 1, got {self.k_epochs}", ppo_flag("k_epochs"))
        _check(self.minibatch_size >= 0, f"minibatch_size must be >= 0, got {self.minibatch_size}",
               ppo_flag("minibatch_size"))
        _check(
            self.minibatches >= 1,
            f"minibatches must be >= 1, got {self.minibatches}",
            ppo_flag("minibatches"),
        )
        _check(self.max_norm > 0, f"max_norm must be > 0, got {self.max_norm}", ppo_flag("max_norm"))
        for name in ("entropy_coef", "value_coef", "weight_decay"):
            value = getattr(self, name)
            _check(0.0 <= value < math.inf, f"{name} must be finite and >= 0, got {value}", ppo_flag(name))
        _check(self.adam_eps > 0, f"adam_eps must be > 0, got {self.adam_eps}", ppo_flag("adam_eps"))
        _check(
            self.off_policy_clip >= 1.0,
            f"off_policy_clip must be >= 1 (or inf), got {self.off_policy_clip}",
            ppo_flag("off_policy_clip"),
        )


@dataclass(frozen=True, kw_only=True)
class LevyConfig:
    """The Lévy-flight perturbation of LFPPO: after each PPO update, theta <- theta + beta_t * clip(L(lambda))."""

    levy_lambda: float = 1.5
    """Lévy index lambda of the Mantegna steps (paper: 1.5, sigma_u ~ 0.6966); smaller is heavier-tailed."""
    beta0: float = 1e-3
    """Initial step scale beta_0, in parameter units. With lr 3e-5 and 10 epochs x 4 minibatches an update moves
    each weight by at most ~1.2e-3 (Adam steps are ~lr each), so 1e-3 makes a typical Lévy jump (median |L| ~ 0.6)
    about the size of one update: large enough to matter, ~1% of a hidden weight (orthogonal init, gain sqrt 2,
    width 128: |w| ~ 0.12), while a clipped tail jump (10 beta) stays below a hidden weight's magnitude."""
    decay_rate: float = 0.95
    """Per-iteration decay factor (paper: 0.95, "for levy_lambda"); what it decays is ``decay_target``."""
    clip: float = 10.0
    """Steps are clipped to [-clip, clip] before scaling by beta: Lévy steps have infinite variance."""
    decay_target: DecayTarget = "scale"
    """"scale": beta_{t+1} = beta_t * decay_rate, lambda fixed (annealed exploration; the default and the one the
    results use). "lambda": the paper table's literal reading, lambda_{t+1} = max(lambda_t * decay_rate,
    lambda_min) with beta fixed at beta0; note that a smaller lambda means heavier tails, so this reading makes
    the jumps wilder over time rather than calmer."""
    lambda_min: float = MANTEGNA_LAMBDA_MIN
    """Floor for lambda under ``decay_target="lambda"``; at least 0.3, the bottom of Mantegna's validated range."""
    weight_decay: float = 1e-4
    """Adam (L2) weight decay of LFPPO and of its Gaussian ablation (paper: 1e-4)."""

    def __post_init__(self) -> None:
        _check_not_nan(self, levy_flag)
        _check(
            MANTEGNA_LAMBDA_MIN <= self.lambda_min <= MANTEGNA_LAMBDA_MAX,
            f"lambda_min must be in [{MANTEGNA_LAMBDA_MIN}, {MANTEGNA_LAMBDA_MAX}], got {self.lambda_min}",
            levy_flag("lambda_min"),
        )
        _check(
            self.lambda_min <= self.levy_lambda <= MANTEGNA_LAMBDA_MAX,
            f"levy_lambda must be in [lambda_min={self.lambda_min}, {MANTEGNA_LAMBDA_MAX}], got {self.levy_lambda}",
            levy_flag("levy_lambda"),
        )
        _check(
            0.0 <= self.beta0 < math.inf,
            f"beta0 must be finite and >= 0, got {self.beta0}",
            levy_flag("beta0"),
        )
        _check(
            0.0 < self.decay_rate <= 1.0,
            f"decay_rate must be in (0, 1], got {self.decay_rate}",
            levy_flag("decay_rate"),
        )
        _check(0.0 < self.clip < math.inf, f"clip must be finite and > 0, got {self.clip}", levy_flag("clip"))
        _check(
            self.decay_target in ("scale", "lambda"),
            f"decay_target must be 'scale' or 'lambda', got {self.decay_target!r}",
            levy_flag("decay_target"),
        )
        _check(
            0.0 <= self.weight_decay < math.inf,
            f"weight_decay must be finite and >= 0, got {self.weight_decay}",
            levy_flag("weight_decay"),
        )


PPO_PRESETS: dict[str, dict[str, object]] = {
    "default": {},
    "table1": {"lr": 3e-5, "eps_clip": 0.15, "k_epochs": 10, "minibatch_size": 0, "minibatches": 4,
               "anneal_lr": False},
}
"""Named PPO settings applied under the flags: ``default`` (the field defaults) and ``table1`` (the paper's
Table 1 values: lr 3e-5, clip 0.15, 10 epochs, 4 minibatches per epoch)."""


def ppo_preset(name: str) -> dict[str, object]:
    try:
        return dict(PPO_PRESETS[name])
    except KeyError:
        raise ConfigError(f"unknown PPO preset {name!r}; choose one of: {', '.join(PPO_PRESETS)}",
                          flag="--preset") from None
