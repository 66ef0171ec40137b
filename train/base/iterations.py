"""The ``train_iterations`` table: one row per training iteration, one Parquet file per training run.

Path: ``<home>/tables/train_iterations/<train_run>.parquet``, rewritten whole after every iteration (written
next to it and renamed over it, so a reader never sees half a file). The store's SQL view
``train_iterations`` reads every file with ``union_by_name``; :data:`SCHEMA` is the column contract
(docs/training.md explains each column).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from drivelog.errors import StoreError
from drivelog.store.home import Home
from drivelog.store.tables import write_table

TABLE = "train_iterations"

SCHEMA = pa.schema([
    ("train_run", pa.string()),       # training run name: <scenario>-<algo>-s<seed>-<UTC time>
    ("algo", pa.string()),            # ppo, lfppo, ppo_gauss
    ("scenario", pa.string()),
    ("source", pa.string()),          # sim, kafka, replay:<run>
    ("seed", pa.int64()),             # training seed
    ("iteration", pa.int64()),        # 1-based: updates done after this row
    ("env_steps", pa.int64()),        # transitions (decisions) in this iteration's batch
    ("total_env_steps", pa.int64()),  # transitions since the run started
    ("ticks", pa.int64()),            # simulation ticks (0.05 s) recorded in this iteration's rollout
    ("total_ticks", pa.int64()),      # ticks since the run started
    ("route_completion", pa.float64()),  # mean route progress at the end of the rollout's episodes
    ("assist", pa.float64()),         # curriculum: probability a rollout episode was assisted
    ("episodes", pa.int64()),         # episodes in this iteration's rollout
    ("reward_mean", pa.float64()),    # mean per-tick reward over the batch
    ("return_mean", pa.float64()),    # mean undiscounted episode return (reward_sum)
    ("success_rate", pa.float64()),   # share of the rollout's episodes with outcome success
    ("collision_rate", pa.float64()),  # share with outcome collision
    ("entropy", pa.float64()),        # policy entropy, nats, mean over the update's minibatches
    ("policy_loss", pa.float64()),
    ("value_loss", pa.float64()),
    ("approx_kl", pa.float64()),      # k3 estimate of KL(pi_old || pi_new)
    ("clip_fraction", pa.float64()),  # share of ratios outside [1 - eps, 1 + eps]
    ("grad_norm", pa.float64()),      # before clipping
    ("levy_beta", pa.float64()),      # step scale of the jump after this update (null for ppo)
    ("levy_lambda", pa.float64()),    # Lévy index of that jump (null for ppo and ppo_gauss)
    ("steps_per_s", pa.float64()),    # env_steps / wall_s
    ("rollout_s", pa.float64()),      # seconds collecting the batch
    ("update_s", pa.float64()),       # seconds in the learner's update (and jump)
    ("wall_s", pa.float64()),         # seconds of the whole iteration (rollout, update, checkpoint)
    ("rollout_run_ids", pa.list_(pa.string())),  # the runs (MCAP files) the batch was recorded in
    ("checkpoint", pa.string()),      # checkpoint written after the update, relative to the home
    ("policy_version", pa.int64()),   # version of the policy that collected the batch (ego.policy_version)
    ("policy_hash", pa.string()),     # its driver version: state-hash prefix of those weights
    ("state_hash", pa.string()),      # full state hash of the weights after the update
    ("val_success", pa.float64()),    # the learning curve (--curve-episodes): greedy success on the fixed val
    ("val_expert_success", pa.float64()),  # episodes, SUMO's on the same ones; null between curve points
    ("val_eval_id", pa.string()),     # that evaluation's id (its rows: the evaluations view)
    ("val_s", pa.float64()),          # the evaluation's seconds (off the training clock: not in wall_s)
])
COLUMNS = tuple(SCHEMA.names)
OPTIONAL = ("val_success", "val_expert_success", "val_eval_id", "val_s")
"""Columns only a curve point's row has."""


def table_path(home: Home, train_run: str) -> Path:
    """Where a training run's rows live."""
    return home.tables / TABLE / f"{train_run}.parquet"


def write_rows(home: Home, train_run: str, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Rewrite ``train_run``'s file with ``rows`` (every iteration so far) atomically; returns its path."""
    missing = sorted(set(COLUMNS) - set(OPTIONAL) - {k for row in rows for k in row})
    if rows and missing:
        raise StoreError(f"train_iterations rows miss columns {missing}")
    table = pa.Table.from_pylist([{k: row.get(k) for k in COLUMNS} for row in rows], schema=SCHEMA)
    path = table_path(home, train_run)
    write_table(table, path)
    return path


def read_rows(home: Home, train_run: str) -> list[dict[str, Any]]:
    """The rows written so far (empty when none)."""
    path = table_path(home, train_run)
    if not path.exists():
        return []
    return pq.read_table(path).to_pylist()
