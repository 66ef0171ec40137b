"""Behaviour cloning: a dataset's (obs, action) pairs -> the PPO network, saved as a PPO-format checkpoint.

The network is :class:`~drivelog.train.core.policy.ActorCritic` with PPO's initialisation for the same seed;
the actor is trained by cross-entropy on the dataset's actions, and (``fit_value``, the default) the critic by
mean squared error on the discounted returns of the dataset's episodes (``gamma`` per decision, nothing
bootstrapped at a truncation), so PPO can fine-tune it without a value warm-up. Checkpoints, the validation
hold-out and the rows are :mod:`.learner`'s: ``eval``, ``record --driver policy:``, ``view`` and ``compare``
take the checkpoints as they take PPO's. One ``train_iterations`` row per epoch (algo ``bc``, source
``dataset:<name>``, policy loss = cross-entropy, train and validation accuracy, the lineage columns of
:mod:`.lineage`).

Deterministic: same dataset, config, seed and threads -> bit-identical weights.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM
from drivelog.store.home import Home
from drivelog.train.base.checkpoints import claim_run
from drivelog.train.core.policy import ActorCritic
from drivelog.train.core.ppo import derive_seed, initial_model

from .config import BCConfig
from .learner import (
    SHUFFLE_STREAM,
    OfflineData,
    OfflineResult,
    agreement,
    run_epochs,
    start_run,
)

BCResult = OfflineResult


def train_bc(home: Home, config: BCConfig, on_epoch: Callable[[dict[str, Any]], None] | None = None, *,
             overwrite: bool = False) -> BCResult:
    """Clone the dataset's actions into a new run's checkpoints (module docstring); a run name that exists is
    refused unless ``overwrite`` (``claim_run``), and the name is held until the run ends."""
    ds, data, run = start_run(home, config, "bc", "returns" if config.fit_value else "none")
    with claim_run(home, run.name, new=True, overwrite=overwrite):
        model = initial_model(OBS_DIM, N_ACTIONS, config.ppo.hidden, config.seed)
        params = list(model.actor.parameters()) + (list(model.critic.parameters()) if config.fit_value else [])
        optimizer = torch.optim.Adam(params, lr=config.ppo.lr, eps=config.ppo.adam_eps,
                                     weight_decay=config.ppo.weight_decay)
        generator = torch.Generator().manual_seed(derive_seed(config.seed, SHUFFLE_STREAM))
        return run_epochs(home, run, ds, model, len(data.train),
                          lambda: _epoch(model, optimizer, data, config, generator), on_epoch)


def _epoch(model: ActorCritic, optimizer: torch.optim.Optimizer, data: OfflineData, config: BCConfig,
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
    out["train_accuracy"] = agreement(model, data, data.train)
    out["val_accuracy"] = agreement(model, data, data.val) if len(data.val) else math.nan
    return out
