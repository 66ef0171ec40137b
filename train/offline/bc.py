"""Behaviour cloning: a dataset's (obs, action) pairs -> the PPO network, saved as a PPO-format checkpoint.

The network is :class:`~drivelog.train.core.policy.ActorCritic` with PPO's initialisation for the same seed;
the actor is trained by cross-entropy on the dataset's actions, and (``fit_value``, the default) the critic by
mean squared error on the discounted returns of the dataset's episodes (``gamma`` per decision, nothing
bootstrapped at a truncation), so PPO can fine-tune it without a value warm-up. Checkpoints are
``<home>/checkpoints/<run>/iter-<epoch>.pt`` in :mod:`drivelog.train.core.policy`'s format, with the dataset's
decision interval and action set in their config: ``eval``, ``record --driver policy:``, ``view`` and
``compare`` take them as they take PPO's. One ``train_iterations`` row per epoch (algo ``bc``, source
``dataset:<name>``, policy loss = cross-entropy, train and validation accuracy, the lineage columns of
:mod:`.lineage`).

Validation: ``val_fraction`` of the dataset's episodes (whole episodes, drawn from the seed) are held out of
training and only measured. Deterministic: same dataset, config, seed and threads -> bit-identical weights.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from drivelog.errors import FormatError
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM
from drivelog.store.home import Home
from drivelog.train.base.checkpoints import checkpoint_path, claim_run
from drivelog.train.core.policy import ActorCritic, save_checkpoint, state_hash
from drivelog.train.core.ppo import derive_seed

from . import lineage as lin
from .config import BCConfig
from .layout import Dataset, read_dataset

INIT_STREAM = 3
"""The weights' init stream: PPO's (``trainer._INIT_STREAM``), so BC and PPO of one seed start equal."""
SHUFFLE_STREAM = 0
SPLIT_STREAM = 7


@dataclass(frozen=True)
class BCResult:
    train_run: str
    checkpoint: Path
    state_hash: str
    epochs: int
    rows: list[dict[str, Any]]


class _Data:
    """The dataset as tensors, with the training and validation rows."""

    def __init__(self, ds: Dataset, config: BCConfig) -> None:
        m = ds.manifest
        if m["observation_space"]["shape"] != [OBS_DIM] or m["action_space"]["n"] != N_ACTIONS:
            raise FormatError(f"dataset {ds.name!r} has observations {m['observation_space']['shape']} and "
                              f"{m['action_space']['n']} actions; this drivelog's policy has [{OBS_DIM}] and {N_ACTIONS}")
        if ds.table.num_rows == 0:
            raise FormatError(f"dataset {ds.name!r} holds no transitions")
        self.obs = torch.from_numpy(ds.array("obs"))
        self.actions = torch.from_numpy(ds.array("action").astype(np.int64))
        self.returns = lin.discounted_returns(torch.from_numpy(ds.array("reward")),
                                              torch.from_numpy(ds.array("terminated")),
                                              torch.from_numpy(ds.array("truncated")), config.ppo.gamma)
        episodes = ds.episodes()
        n_val = int(round(config.val_fraction * len(episodes))) if len(episodes) > 1 else 0
        rng = np.random.default_rng(derive_seed(config.seed, SPLIT_STREAM))
        held = set(rng.permutation(len(episodes))[:n_val].tolist())
        pick = lambda keep: torch.tensor([r for k, (_, _, s) in enumerate(episodes) if (k in held) == keep  # noqa: E731
                                          for r in range(s.start, s.stop)], dtype=torch.int64)
        self.train, self.val = pick(False), pick(True)
        self.episodes, self.val_episodes = len(episodes), n_val


def train_bc(home: Home, config: BCConfig, on_epoch: Callable[[dict[str, Any]], None] | None = None, *,
             overwrite: bool = False) -> BCResult:
    """Clone the dataset's actions into a new run's checkpoints (module docstring); a run name that exists is
    refused unless ``overwrite`` (``claim_run``), and the name is held until the run ends."""
    ds = read_dataset(home, config.dataset, flag="--dataset")
    data = _Data(ds, config)
    home.ensure_writable()
    torch.set_num_threads(config.threads)
    run = config.make_run_name()
    with claim_run(home, run, new=True, overwrite=overwrite):
        return _clone(home, config, ds, data, run, on_epoch)


def _clone(home: Home, config: BCConfig, ds: Dataset, data: _Data, run: str,
           on_epoch: Callable[[dict[str, Any]], None] | None) -> BCResult:
    model = ActorCritic(OBS_DIM, N_ACTIONS, config.ppo.hidden, seed=derive_seed(config.seed, INIT_STREAM))
    params = list(model.actor.parameters()) + (list(model.critic.parameters()) if config.fit_value else [])
    optimizer = torch.optim.Adam(params, lr=config.ppo.lr, eps=config.ppo.adam_eps,
                                 weight_decay=config.ppo.weight_decay)
    generator = torch.Generator().manual_seed(derive_seed(config.seed, SHUFFLE_STREAM))
    m = ds.manifest
    scenario = m["scenarios"][0] if len(m["scenarios"]) == 1 else "urban"
    # the session it acts in, as a training run's checkpoint carries it: the dataset's interval, set and reward
    ckpt_config = {"algo": "bc", "scenario": scenario, "seed": config.seed, **ds.session.to_flat(),
                   **{k: v for k, v in asdict(config).items() if k not in ("ppo", "seed")},
                   "ppo": asdict(config.ppo)}
    lineage = {"dataset": ds.name, "dataset_sha256": m["files"]["transitions"]["sha256"],
               "dataset_query": m["query"], "value_head": "returns" if config.fit_value else "none"}
    rows: list[dict[str, Any]] = []

    def save(epoch: int) -> Path:
        path = checkpoint_path(home, run, epoch)
        save_checkpoint(path, model, ckpt_config, extra={
            "train_run": run, "algo": "bc", "scenario": scenario, "iteration": epoch, "history": list(rows),
            "lineage": {k: v for k, v in lineage.items() if k != "value_head"}, "value_head": lineage["value_head"]})
        return path

    save(0)
    for epoch in range(1, config.epochs + 1):
        started = time.perf_counter()
        metrics = _epoch(model, optimizer, data, config, generator)
        path = save(epoch)
        wall = time.perf_counter() - started
        rows.append(_row(run, scenario, ds.name, config.seed, epoch, metrics, path, home, model, wall,
                         len(data.train)))
        lin.write_rows(home, run, rows, lineage)
        if on_epoch is not None:
            on_epoch(rows[-1])
    return BCResult(run, checkpoint_path(home, run, config.epochs), state_hash(model), config.epochs, rows)


def _epoch(model: ActorCritic, optimizer: torch.optim.Optimizer, data: _Data, config: BCConfig,
           generator: torch.Generator) -> dict[str, float]:
    size = config.ppo.minibatch_size or max(1, -(-len(data.train) // config.ppo.minibatches))
    order = data.train[torch.randperm(len(data.train), generator=generator)]
    sums = {"policy_loss": 0.0, "value_loss": 0.0, "grad_norm": 0.0, "entropy": 0.0}
    steps = 0
    for start in range(0, len(order), size):
        idx = order[start:start + size]
        dist = model.dist(data.obs[idx])
        ce = F.cross_entropy(dist.logits, data.actions[idx])
        value_loss = F.mse_loss(model.value(data.obs[idx]), data.returns[idx])
        loss = ce + (config.ppo.value_coef * value_loss if config.fit_value else 0.0)
        optimizer.zero_grad()
        loss.backward()  # type: ignore[union-attr]
        norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.ppo.max_norm)
        optimizer.step()
        for key, value in (("policy_loss", ce), ("value_loss", value_loss), ("grad_norm", norm),
                           ("entropy", dist.entropy().mean())):
            sums[key] += float(value.detach())
        steps += 1
    out = {k: v / max(steps, 1) for k, v in sums.items()}
    out["train_accuracy"] = _accuracy(model, data, data.train)
    out["val_accuracy"] = _accuracy(model, data, data.val) if len(data.val) else math.nan
    return out


@torch.no_grad()
def _accuracy(model: ActorCritic, data: _Data, rows: torch.Tensor) -> float:
    return float((model.actor(data.obs[rows]).argmax(-1) == data.actions[rows]).double().mean())


def _row(run: str, scenario: str, dataset: str, seed: int, epoch: int, metrics: dict[str, float], path: Path, home: Home,
         model: ActorCritic, wall_s: float, samples: int) -> dict[str, Any]:
    return {"train_run": run, "algo": "bc", "scenario": scenario, "source": f"dataset:{dataset}", "seed": seed,
            "iteration": epoch, "env_steps": 0, "total_env_steps": 0, "ticks": 0, "total_ticks": 0,
            "episodes": 0, "reward_mean": None, "return_mean": None, "success_rate": None, "collision_rate": None,
            "entropy": metrics["entropy"], "policy_loss": metrics["policy_loss"],
            "value_loss": metrics["value_loss"], "approx_kl": None, "clip_fraction": None,
            "grad_norm": metrics["grad_norm"], "levy_beta": None, "levy_lambda": None,
            "steps_per_s": samples / wall_s if wall_s > 0 else 0.0, "rollout_s": 0.0, "update_s": wall_s,
            "wall_s": wall_s, "rollout_run_ids": [], "checkpoint": str(path.relative_to(home.root)),
            "policy_version": epoch - 1, "policy_hash": "", "state_hash": state_hash(model),
            "train_accuracy": metrics["train_accuracy"], "val_accuracy": metrics["val_accuracy"]}
