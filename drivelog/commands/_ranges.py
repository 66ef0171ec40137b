"""The range of every numeric flag, checked when the command line is parsed (one line, exit 2).

A :class:`Range` is an argparse ``type``: it parses the text and refuses a value outside its interval (NaN
always, infinities unless the interval reaches them) with an ``ArgumentTypeError``, which argparse turns into
``drivelog: error: argument --max-steps: '99999999999999999999' is not an integer in [1, 100000]``.
Config fields get theirs from :data:`FIELD_RANGES` (``_flags.add_fields`` refuses a numeric field without
one); hand-written flags pass a ``Range`` as ``type``. :func:`show_ranges` writes each range into its
flag's ``--help``. The configs' own validation stays: it checks what one flag cannot (``--sweep-seeds`` <=
``--seeds``) and guards callers that are not the CLI.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivelog.train.base.run_config import MAX_TICKS as MAX_BUDGET_TICKS
from drivelog.train.base.seeds import MAX_ENVS, MAX_RUN_SEED, SPLITS, TRAIN_RUN_SEEDS
from drivelog.train.core.config import MANTEGNA_LAMBDA_MAX, MANTEGNA_LAMBDA_MIN


def _number(value: float) -> str:
    """``1000000`` rather than ``1e+06``; ``0.001``, ``inf``."""
    return str(int(value)) if math.isfinite(value) and value == int(value) and abs(value) < 1e15 else f"{value:g}"


@dataclass(frozen=True)
class Range:
    """Values ``lo``..``hi`` (each end closed unless ``lo_open`` / ``hi_open``); integers unless ``real``."""

    lo: float
    hi: float
    real: bool = False
    lo_open: bool = False
    hi_open: bool = False

    @property
    def __name__(self) -> str:  # argparse names a type by it in some messages
        return "number" if self.real else "integer"

    def __str__(self) -> str:
        lo, hi = (_number(v) for v in (self.lo, self.hi))
        return f"{'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"

    def describe(self) -> str:
        return f"{'a number' if self.real else 'an integer'} in {self}"

    def contains(self, value: float) -> bool:
        if math.isnan(value):
            return False
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        return above and below

    def __call__(self, text: str) -> Any:
        try:
            value: float = float(text) if self.real else int(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {self.describe()}") from None
        if not self.contains(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not {self.describe()}")
        return value


def real(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> Range:
    return Range(lo, hi, real=True, lo_open=lo_open, hi_open=hi_open)


def or_word(word: str, inner: Range, value: Any = None) -> Callable[[str], Any]:
    """A type taking ``word`` (as ``value``) or a number of ``inner``: ``--rate max``."""

    def parse(text: str) -> Any:
        if text.strip().lower() == word:
            return value
        try:
            return inner(text)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {inner.describe()} or {word!r}") from None

    parse.range = inner  # type: ignore[attr-defined]  # for show_ranges
    parse.__name__ = f"{inner.__name__} or {word}"
    return parse


EPISODE_INDICES = Range(0, 998)
"""Episode indices within a run (at most 999 episodes)."""


def episode_list(text: str) -> str:
    """``--episodes 0,3`` or ``0-2``: checked now (each index in :data:`EPISODE_INDICES`); the text is returned
    for ``drivelog.replay.parse_episodes``, which reads it the same way."""
    from drivelog.errors import UsageError
    from drivelog.replay.source import parse_episodes

    try:
        parse_episodes(text)
    except UsageError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list of episodes in {EPISODE_INDICES} such as "
                                         "0,3 or 0-2") from None
    return text


episode_list.range = EPISODE_INDICES  # type: ignore[attr-defined]


def range_of(kind: Any) -> Range | None:
    """The :class:`Range` an argparse ``type`` checks, if any."""
    return kind if isinstance(kind, Range) else getattr(kind, "range", None)


EVAL_SEED_BASES = Range(0, max(end - first for first, end in SPLITS.values()) - 1)
"""Offsets of held-out run seeds within a split (``--seed-base``); ``EvalConfig`` checks them with --split and
--episodes."""
MAX_TICKS = 100_000
"""Longest episode a flag may ask for: 100,000 ticks (5,000 s of sim time)."""
MAX_THREADS = 128
TICKS = Range(1, MAX_TICKS)
THREADS = Range(1, MAX_THREADS)
RUN_SEEDS = Range(0, MAX_RUN_SEED)
"""Run seeds of a recording: SUMO takes seeds up to 2**31 - 1, and run seed r plays r * 1000 + k (k < 1000)."""
TRAIN_SEEDS = Range(0, 2**31 - 1)
EPISODES_PER_RUN = Range(1, 999)
COUNT = Range(1, 1_000_000)
"""Iterations, epochs, evaluation episodes: anything counted that has no tighter bound."""
SECONDS = real(0, 1e7, lo_open=True)
"""Timeouts and idle limits in seconds (up to ~115 days)."""
SIM_SECONDS = real(0, 1e7)
"""Sim time after a run's start (``replay --start``/``--end``)."""
REPLAY_RATES = real(0.001, 1000)
"""Replay speed over real time (``--rate``; ``max``: unpaced)."""
MAX_ROWS = Range(0, 10**9)
PORTS = Range(1, 65535)

_SESSION = {"max_steps": TICKS, "decision_ticks": Range(1, 200), "idle_ticks": TICKS,
            "actor_radius_m": real(0, 1e5, lo_open=True)}
_PPO = {"hidden": Range(1, 4096), "lr": real(0, 1, lo_open=True), "gamma": real(0, 1), "gae_lambda": real(0, 1),
        "eps_clip": real(0, 1, lo_open=True, hi_open=True), "k_epochs": Range(1, 1000),
        "minibatch_size": Range(0, 1_000_000), "minibatches": Range(1, 10_000),
        "max_norm": real(0, 1e6, lo_open=True), "entropy_coef": real(0, 100), "value_coef": real(0, 100),
        "weight_decay": real(0, 1), "adam_eps": real(0, 1, lo_open=True), "off_policy_clip": real(1, math.inf)}
_LAMBDAS = real(MANTEGNA_LAMBDA_MIN, MANTEGNA_LAMBDA_MAX)
_LEVY = {"levy_lambda": _LAMBDAS, "beta0": real(0, 1), "decay_rate": real(0, 1, lo_open=True),
         "clip": real(0, 1000, lo_open=True), "lambda_min": _LAMBDAS, "weight_decay": real(0, 1)}
_COMPARE = {"seeds": Range(1, 1000), "iterations": COUNT, "episodes": COUNT,
            "episodes_per_iteration": Range(1, 999 * MAX_ENVS), "max_steps": TICKS, "eval_max_steps": TICKS,
            "sweep_seeds": Range(1, 1000), "seed_base": EVAL_SEED_BASES, "envs": Range(1, MAX_ENVS),
            "threads": THREADS, "bc_epochs": COUNT}

FIELD_RANGES: dict[str, dict[str, Range]] = {
    "SessionConfig": _SESSION,
    "RunConfig": {"seed": RUN_SEEDS, "episodes": EPISODES_PER_RUN},
    "WriterConfig": {"chunk_size": Range(1024, 1 << 30)},
    "TrainConfig": {"ticks": Range(1, MAX_BUDGET_TICKS), "iterations": COUNT, "minutes": real(0, 1e7), "seed": TRAIN_SEEDS,
                    "envs": Range(1, MAX_ENVS), "episodes_per_iteration": Range(1, 999 * MAX_ENVS),
                    "assist": real(0, 1), "assist_until": real(0, 1), "curve_episodes": Range(0, 999),
                    "curve_every": real(0, 1, lo_open=True), "threads": THREADS, "max_policy_lag": Range(0, 1000),
                    "replay_rate": real(0, 1000, lo_open=True), "idle_timeout_s": SECONDS,
                    "init_temperature": real(0.01, 100)},
    "PPOConfig": _PPO,
    "LevyConfig": _LEVY,
    "BCConfig": {"epochs": COUNT, "val_fraction": real(0, 1, hi_open=True), "seed": TRAIN_SEEDS,
                 "threads": THREADS},
    "CQLConfig": {"epochs": COUNT, "val_fraction": real(0, 1, hi_open=True), "seed": TRAIN_SEEDS,
                  "threads": THREADS, "alpha": real(0, 1000), "tau": real(0, 1, lo_open=True),
                  "batch_size": Range(1, 1_000_000)},
    "ActorConfig": {"seed": Range(0, TRAIN_RUN_SEEDS - 1), "episodes": COUNT, "episodes_per_run": EPISODES_PER_RUN,
                    "until_idle_s": SECONDS, "threads": THREADS},
    "EvalConfig": {"episodes": COUNT, "seed_base": EVAL_SEED_BASES},
    "CompareConfig": _COMPARE,
    "ProtocolConfig": {"runs": Range(1, 1000), "episodes_per_run": COUNT, "eval_episodes": COUNT},
}
"""Each config class's numeric fields and their ranges (by class name: the configs live in every layer)."""


def field_range(cls: type, name: str) -> Range:
    """The range of field ``name`` of ``cls``; a numeric field without one is a programming error."""
    try:
        return FIELD_RANGES[cls.__name__][name]
    except KeyError:
        raise TypeError(f"{cls.__name__}.{name} is a numeric flag without a range: add it to FIELD_RANGES") from None


def show_ranges(parser: argparse.ArgumentParser) -> None:
    """Write each ranged flag's range into its ``--help`` (every parser and sub-parser under ``parser``)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                show_ranges(sub)
            continue
        found = range_of(action.type)
        if found is not None and action.help is not None and str(found) not in action.help:
            action.help = f"{action.help} (range {found})"
