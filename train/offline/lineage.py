"""Lineage (dataset -> BC checkpoint -> PPO run) and the value-head warm-up of a fine-tuned checkpoint.

Where lineage is recorded:

- every checkpoint of a BC or CQL run and of a run started with ``--init`` carries ``lineage``: ``dataset``,
  ``dataset_sha256`` (of its ``transitions.parquet``), ``dataset_query``, ``init_checkpoint`` (path),
  ``init_hash`` (its weights' state hash), ``init_train_run``; and ``value_head`` (of the BC checkpoint, or of
  the ``--init`` checkpoint a run started from): ``returns`` (fitted on the dataset's discounted returns),
  ``none`` (never trained) or ``ppo``;
- their ``train_iterations`` rows carry the same as columns (:data:`LINEAGE_FIELDS`, beside the table's own),
  so ``drivelog sql "SELECT train_run, algo, dataset, init_train_run FROM train_iterations"`` walks it.

The warm-up (:func:`fit_value`): a checkpoint whose value head was never trained would make PPO's first
advantages noise, so the first iteration of a run started from it fits only the critic, on that iteration's
rollout (discounted returns within each episode, no bootstrap at a truncation), and leaves the policy as it is.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import torch

from drivelog.store.home import Home
from drivelog.store.tables import write_table
from drivelog.train.base import iterations
from drivelog.train.core.policy import ActorCritic, load_checkpoint

LINEAGE_FIELDS: tuple[tuple[str, pa.DataType], ...] = (
    ("dataset", pa.string()), ("dataset_sha256", pa.string()), ("dataset_query", pa.string()),
    ("init_checkpoint", pa.string()), ("init_hash", pa.string()), ("init_train_run", pa.string()),
    ("value_head", pa.string()), ("train_accuracy", pa.float64()), ("val_accuracy", pa.float64()),
    ("td_loss", pa.float64()), ("cql_loss", pa.float64()), ("q_data_mean", pa.float64()),
)
"""Columns a lineage-carrying run adds to its ``train_iterations`` file (null where they do not apply): the
offline learners' figures among them (``train_accuracy``/``val_accuracy`` of BC and CQL, the rest CQL's)."""
SCHEMA = pa.schema([*iterations.SCHEMA, *(pa.field(n, t) for n, t in LINEAGE_FIELDS)])
VALUE_HEADS = ("ppo", "returns", "none")


@dataclass(frozen=True)
class InitPoint:
    """A checkpoint a run starts from: its weights, width, lineage and whether its value head was trained."""

    path: Path
    state: Mapping[str, torch.Tensor]
    hidden: int
    lineage: dict[str, Any]
    value_head: str


def load_init(path: Path, *, action_set: str | None = None) -> InitPoint:
    """The checkpoint ``--init CKPT`` names (NotFoundError / FormatError naming --init), with its lineage
    extended by itself: the run started from it records the dataset it came from and the checkpoint.
    ``action_set``: the run's; a checkpoint whose outputs mean another set's actions (``accel`` and ``skills``
    both have 8) is refused with a ConfigError naming --init."""
    from drivelog.errors import ConfigError, FormatError, NotFoundError
    from drivelog.train.core.policy_driver import hidden_of, resolve_policy
    from drivelog.train.core.session_hints import policy_session

    resolved = resolve_policy(path)
    try:
        payload = load_checkpoint(resolved)
    except NotFoundError as exc:
        raise NotFoundError(f"no checkpoint at {resolved}", flag="--init") from exc
    except FormatError as exc:
        raise FormatError(f"--init: {exc}") from exc
    trained_in = policy_session(dict(payload.get("config") or {}))["action_set"]
    if action_set is not None and trained_in != action_set:
        raise ConfigError(f"{resolved.name} chooses {trained_in!r} actions, this run {action_set!r} ones (the same "
                          f"outputs mean other actions): give --action-set {trained_in}, or another checkpoint",
                          flag="--init")
    state = payload["model"]
    earlier = dict(payload.get("lineage") or {})
    value_head = str(payload.get("value_head", "ppo"))
    lineage: dict[str, Any] = {"dataset": earlier.get("dataset"), "dataset_sha256": earlier.get("dataset_sha256"),
               "dataset_query": earlier.get("dataset_query"), "init_checkpoint": str(resolved),
               "init_hash": str(payload["state_hash"]), "init_train_run": str(payload.get("train_run", "")),
               "value_head": value_head}
    return InitPoint(resolved, state, hidden_of(state), lineage, value_head)


def write_rows(home: Home, train_run: str, rows: Sequence[Mapping[str, Any]], lineage: Mapping[str, Any]) -> Path:
    """Rewrite ``train_run``'s ``train_iterations`` file with ``rows`` and the lineage columns (atomically)."""
    names = SCHEMA.names
    table = pa.Table.from_pylist([{k: {**lineage, **row}.get(k) for k in names} for row in rows], schema=SCHEMA)
    path = iterations.table_path(home, train_run)
    write_table(table, path)
    return path


def discounted_returns(rewards: torch.Tensor, terminated: torch.Tensor, truncated: torch.Tensor,
                       gamma: float) -> torch.Tensor:
    """G_t = r_t + gamma * G_{t+1} within each episode ([T] tensors in time order); an episode ends at a
    terminated or truncated row and nothing is bootstrapped after it."""
    out = torch.zeros_like(rewards, dtype=torch.float32)
    running = 0.0
    ends = (terminated | truncated).tolist()
    values = rewards.double().tolist()
    for t in range(len(values) - 1, -1, -1):
        running = values[t] + (0.0 if ends[t] else gamma * running)
        out[t] = running
    return out


def fit_value(model: ActorCritic, obs: torch.Tensor, returns: torch.Tensor, *, epochs: int, lr: float,
              minibatch_size: int, generator: torch.Generator, max_norm: float = 1.0) -> dict[str, float]:
    """Regress the critic of ``model`` on ``returns`` (Adam on the critic only; the actor is untouched).
    Returns the metrics of a learner update (policy terms 0; entropy of the unchanged policy)."""
    optimizer = torch.optim.Adam(model.critic.parameters(), lr=lr, eps=1e-5)
    n, size = len(returns), max(1, minibatch_size)
    losses, norms = [], []
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, size):
            idx = order[start:start + size]
            loss = torch.nn.functional.mse_loss(model.value(obs[idx]), returns[idx])
            optimizer.zero_grad()
            loss.backward()
            norms.append(float(torch.nn.utils.clip_grad_norm_(model.critic.parameters(), max_norm)))
            optimizer.step()
            losses.append(float(loss.detach()))
    with torch.no_grad():
        entropy = float(model.dist(obs).entropy().mean())
    return {"entropy": entropy, "policy_loss": 0.0, "value_loss": sum(losses) / max(len(losses), 1),
            "approx_kl": 0.0, "clip_fraction": 0.0, "grad_norm": sum(norms) / max(len(norms), 1),
            "levy_beta": float("nan"), "levy_lambda": float("nan")}
