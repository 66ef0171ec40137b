"""What every offline learner (:mod:`.bc`, :mod:`.cql`) shares: the dataset as tensors with its validation
hold-out, and the run it writes, one checkpoint and one ``train_iterations`` row per epoch.

Validation: ``val_fraction`` of the dataset's episodes (whole episodes, drawn from the seed) are held out of
training and only measured. Checkpoints are ``<home>/checkpoints/<run>/iter-<epoch>.pt`` (``iter-0000.pt``: the
initial weights) in :mod:`drivelog.train.core.policy`'s format, with the dataset's decision interval, action
set and guard in their config, so ``eval``, ``record --driver policy:`` and ``train --init`` take them as they
take PPO's. Rows: algo, source ``dataset:<name>``, the learner's metrics and the lineage columns of
:mod:`.lineage`; the simulator's columns (episodes, returns, ticks) are null or 0.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivelog.errors import FormatError
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM
from drivelog.store.home import Home
from drivelog.train.base.checkpoints import checkpoint_path
from drivelog.train.core.policy import ActorCritic, save_checkpoint, state_hash
from drivelog.train.core.ppo import derive_seed

from . import lineage as lin
from .layout import Dataset, read_dataset

SHUFFLE_STREAM = 0
SPLIT_STREAM = 7


@dataclass(frozen=True)
class OfflineResult:
    train_run: str
    checkpoint: Path
    state_hash: str
    epochs: int
    rows: list[dict[str, Any]]


class OfflineData:
    """The dataset as tensors (rows in file order), with the training and validation rows."""

    def __init__(self, ds: Dataset, *, val_fraction: float, seed: int, gamma: float) -> None:
        m = ds.manifest
        if m["observation_space"]["shape"] != [OBS_DIM] or m["action_space"]["n"] != N_ACTIONS:
            raise FormatError(f"dataset {ds.name!r} has observations {m['observation_space']['shape']} and "
                              f"{m['action_space']['n']} actions; this drivelog's policy has [{OBS_DIM}] and {N_ACTIONS}")
        if ds.table.num_rows == 0:
            raise FormatError(f"dataset {ds.name!r} holds no transitions")
        self.obs = torch.from_numpy(ds.array("obs"))
        self.next_obs = torch.from_numpy(ds.array("next_obs"))
        self.actions = torch.from_numpy(ds.array("action").astype(np.int64))
        self.rewards = torch.from_numpy(ds.array("reward"))
        self.terminated = torch.from_numpy(ds.array("terminated"))
        self.returns = lin.discounted_returns(self.rewards, self.terminated, torch.from_numpy(ds.array("truncated")),
                                              gamma)
        episodes = ds.episodes()
        n_val = int(round(val_fraction * len(episodes))) if len(episodes) > 1 else 0
        rng = np.random.default_rng(derive_seed(seed, SPLIT_STREAM))
        held = set(rng.permutation(len(episodes))[:n_val].tolist())
        pick = lambda keep: torch.tensor([r for k, (_, _, s) in enumerate(episodes) if (k in held) == keep  # noqa: E731
                                          for r in range(s.start, s.stop)], dtype=torch.int64)
        self.train, self.val = pick(False), pick(True)
        self.episodes, self.val_episodes = len(episodes), n_val


@torch.no_grad()
def agreement(model: ActorCritic, data: OfflineData, rows: torch.Tensor) -> float:
    """Share of ``rows`` whose greedy action (argmax of the actor's logits) is the dataset's action."""
    return float((model.actor(data.obs[rows]).argmax(-1) == data.actions[rows]).double().mean())


@dataclass(frozen=True)
class OfflineRun:
    """One offline learner's run: its name, its algo, its config (plain data, as the checkpoint carries it),
    its seed and epochs, whether it trains the critic (``value_head``: ``returns`` or ``none``)."""

    name: str
    algo: str
    config: dict[str, Any]
    seed: int
    epochs: int
    value_head: str


def start_run(home: Home, config: Any, algo: str, value_head: str) -> tuple[Dataset, OfflineData, OfflineRun]:
    """What a learner's run stands on, from its config (``BCConfig``, ``CQLConfig``: dataset, val_fraction, seed,
    threads, epochs, ppo, make_run_name): the dataset, its tensors with the hold-out, and the run; the home
    checked writable and torch's threads set."""
    ds = read_dataset(home, config.dataset, flag="--dataset")
    data = OfflineData(ds, val_fraction=config.val_fraction, seed=config.seed, gamma=config.ppo.gamma)
    home.ensure_writable()
    torch.set_num_threads(config.threads)
    run = OfflineRun(name=config.make_run_name(), algo=algo, seed=config.seed, epochs=config.epochs,
                     config={**{k: v for k, v in asdict(config).items() if k not in ("ppo", "seed")},
                             "ppo": asdict(config.ppo)}, value_head=value_head)
    return ds, data, run


def run_epochs(home: Home, run: OfflineRun, ds: Dataset, model: ActorCritic, samples: int,
               epoch: Callable[[], dict[str, float]], on_epoch: Callable[[dict[str, Any]], None] | None
               ) -> OfflineResult:
    """Save ``model`` as epoch 0, then for each epoch call ``epoch`` (one pass of updates; returns the row's
    metrics, named as the table's columns) and write its checkpoint and the run's rows."""
    m = ds.manifest
    scenario = m["scenarios"][0] if len(m["scenarios"]) == 1 else "urban"
    # the session it acts in, as a training run's checkpoint carries it: the dataset's interval, set and reward
    ckpt_config = {"algo": run.algo, "scenario": scenario, "seed": run.seed, **ds.session.to_flat(), **run.config}
    lineage = {"dataset": ds.name, "dataset_sha256": m["files"]["transitions"]["sha256"],
               "dataset_query": m["query"], "value_head": run.value_head}
    rows: list[dict[str, Any]] = []

    def save(number: int) -> Path:
        path = checkpoint_path(home, run.name, number)
        save_checkpoint(path, model, ckpt_config, extra={
            "train_run": run.name, "algo": run.algo, "scenario": scenario, "iteration": number,
            "history": list(rows), "lineage": {k: v for k, v in lineage.items() if k != "value_head"},
            "value_head": run.value_head})
        return path

    save(0)
    for number in range(1, run.epochs + 1):
        started = time.perf_counter()
        metrics = epoch()
        path = save(number)
        wall = time.perf_counter() - started
        rows.append(_row(run, scenario, ds.name, number, metrics, str(path.relative_to(home.root)), model, wall,
                         samples))
        lin.write_rows(home, run.name, rows, lineage)
        if on_epoch is not None:
            on_epoch(rows[-1])
    return OfflineResult(run.name, checkpoint_path(home, run.name, run.epochs), state_hash(model), run.epochs, rows)


def _row(run: OfflineRun, scenario: str, dataset: str, epoch: int, metrics: dict[str, float], checkpoint: str,
         model: ActorCritic, wall_s: float, samples: int) -> dict[str, Any]:
    return {"train_run": run.name, "algo": run.algo, "scenario": scenario, "source": f"dataset:{dataset}",
            "seed": run.seed, "iteration": epoch, "env_steps": 0, "total_env_steps": 0, "ticks": 0,
            "total_ticks": 0, "episodes": 0, "reward_mean": None, "return_mean": None, "success_rate": None,
            "collision_rate": None, "approx_kl": None, "clip_fraction": None, "levy_beta": None,
            "levy_lambda": None, "steps_per_s": samples / wall_s if wall_s > 0 else 0.0, "rollout_s": 0.0,
            "update_s": wall_s, "wall_s": wall_s, "rollout_run_ids": [], "checkpoint": checkpoint,
            "policy_version": epoch - 1, "policy_hash": "", "state_hash": state_hash(model), **metrics}
