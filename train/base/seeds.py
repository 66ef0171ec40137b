"""Seed ranges: which SUMO episodes training may draw, and which stay held out for evaluation.

A recorded run with run seed ``r`` plays episodes ``episode_seed(r, k) = r * 1000 + k`` (k < 1000,
``drivelog.ingest.sim.scenarios.episode_seed``), and SUMO takes seeds up to 2**31 - 1, so run seeds live in
[0, 2,147,483]. drivelog splits that range once:

================================  =========================  ==================================================
range of run seeds                episode seeds              used by
================================  =========================  ==================================================
[0, 1,000,000)                    [0, 1e9)                   training rollouts (:func:`rollout_run_seed`)
[1,000,000, 1,600,000)            [1e9, 1.6e9)               ``val``: held out; every design and tuning choice
[1,600,000, 2,147,482]            [1.6e9, 2**31)             ``test``: held out; looked at once per release
================================  =========================  ==================================================

``val`` begins where every held-out figure before the split began (run seed 1,000,000, the episodes the task
was designed on), so ``--split val --seed-base 0`` drives those same episodes. ``test`` is a range no design
decision was read from; its figures are the release's (README, docs/results.md, the shipped policies'
provenance), and ``drivelog eval --split test`` says how often this home has evaluated a checkpoint on it.

Inside the training range, the rollout of iteration ``i`` on env ``e`` of a training run with seed ``s`` uses
run seed ``((s * SEED_STRIDE + i) * MAX_ENVS + e) mod TRAIN_RUN_SEEDS``: distinct for every (i, e) of one training
run up to 15,625 iterations, and a different stretch of the range for each training seed.
"""

from __future__ import annotations

from drivelog.errors import ConfigError

TRAIN_RUN_SEEDS = 1_000_000
"""Training rollouts use run seeds in [0, TRAIN_RUN_SEEDS): episode seeds below 1e9."""
EVAL_RUN_SEED_BASE = 1_000_000
"""Evaluation's held-out run seeds start here (episode seeds >= 1e9); training never reaches them."""
MAX_RUN_SEED = (2**31 - 1 - 999) // 1000
"""Largest run seed whose 1,000 episode seeds all fit SUMO's 32-bit ``--seed`` (2,147,482)."""
MAX_EPISODE_SEED = 2**31 - 1
"""Largest seed SUMO accepts."""
SPLITS: dict[str, tuple[int, int]] = {"val": (1_000_000, 1_600_000), "test": (1_600_000, MAX_RUN_SEED + 1)}
"""Held-out splits: name -> [first, end) of their run seeds. They never overlap each other or training."""
MAX_ENVS = 64
"""Most rollout envs (worker processes) a training run may use."""
SEED_STRIDE = 7_919
"""Iterations between the run-seed stretches of training seeds s and s + 1 (a prime)."""


def rollout_run_seed(train_seed: int, iteration: int, env: int) -> int:
    """The run seed of the rollout that env ``env`` records in iteration ``iteration`` (0-based) of a training
    run seeded ``train_seed``; always in the training range [0, TRAIN_RUN_SEEDS)."""
    if train_seed < 0:
        raise ConfigError(f"seed must be >= 0, got {train_seed}", flag="--seed")
    if not 0 <= env < MAX_ENVS:
        raise ConfigError(f"env index must be in [0, {MAX_ENVS}), got {env}", flag="--envs")
    return ((train_seed * SEED_STRIDE + iteration) * MAX_ENVS + env) % TRAIN_RUN_SEEDS


def split_of(run_seed: int) -> str | None:
    """The held-out split a run seed belongs to (``val``, ``test``), or None (training, or out of range)."""
    return next((name for name, (first, end) in SPLITS.items() if first <= run_seed < end), None)


def is_training_run_seed(run_seed: int) -> bool:
    """True for run seeds training may use (so evaluation can refuse them)."""
    return 0 <= run_seed < TRAIN_RUN_SEEDS
