"""Discrete Conservative Q-Learning, CQL(H) of Kumar et al. (2020): a dataset's transitions -> Q(s, .) as the
actor of a PPO-format checkpoint.

The Q-network is the actor MLP of :class:`~drivelog.train.core.policy.ActorCritic` (PPO's init for the seed):
its outputs are Q(s, a), so the greedy policy (argmax of the logits, as ``eval`` and ``record --driver
policy:`` drive) is the greedy Q policy, and ``train --init`` takes the checkpoint as any other. Each gradient
step, on ``batch_size`` training transitions: the double-DQN target y = r + gamma (1 - terminated)
Q_target(s', argmax_a Q(s', a)) (``gamma`` per decision; a truncated row bootstraps from its next_obs), the
Huber loss of Q(s, a_data) against y plus ``alpha`` * mean(logsumexp_a Q(s, a) - Q(s, a_data)); Adam, the
gradient clipped to ``max_norm``; then the target moves by Polyak averaging, theta' += tau (theta - theta').
``epochs`` passes over the training rows: epochs * ceil(training transitions / batch_size) steps.

The critic is not trained (``value_head`` ``none``): a PPO run started from the checkpoint with ``--init`` fits
it first. ``policy_driver``'s ``sample`` mode draws from softmax(Q), a Boltzmann policy at temperature 1.
Rows (:mod:`.learner`; means over the epoch's steps): policy_loss = td_loss + alpha * cql_loss (the loss
minimised), td_loss, cql_loss, q_data_mean (Q(s, a_data)), entropy of softmax(Q), grad_norm, and the share
of greedy actions equal to the dataset's on the training and validation rows (train_accuracy, val_accuracy).
Deterministic as :mod:`.bc`: same dataset, config, seed and threads -> bit-identical weights.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM
from drivelog.store.home import Home
from drivelog.train.base.checkpoints import claim_run
from drivelog.train.core.policy import ActorCritic
from drivelog.train.core.ppo import derive_seed, initial_model

from .config import CQLConfig
from .learner import (
    SHUFFLE_STREAM,
    OfflineData,
    OfflineResult,
    agreement,
    run_epochs,
    start_run,
)

METRICS = ("td_loss", "cql_loss", "q_data_mean", "entropy", "grad_norm")
"""The per-step figures an epoch's row averages."""


def train_cql(home: Home, config: CQLConfig, on_epoch: Callable[[dict[str, Any]], None] | None = None, *,
              overwrite: bool = False) -> OfflineResult:
    """Learn Q from the dataset into a new run's checkpoints (module docstring); a run name that exists is
    refused unless ``overwrite`` (``claim_run``), and the name is held until the run ends."""
    ds, data, run = start_run(home, config, "cql", "none")
    with claim_run(home, run.name, new=True, overwrite=overwrite):
        model = initial_model(OBS_DIM, N_ACTIONS, config.ppo.hidden, config.seed)
        learner = QLearner(model.actor, config)
        return run_epochs(home, run, ds, model, len(data.train), lambda: learner.epoch(data, model), on_epoch)


@torch.no_grad()
def td_targets(q: nn.Module, target: nn.Module, rewards: torch.Tensor, next_obs: torch.Tensor,
               terminated: torch.Tensor, gamma: float) -> torch.Tensor:
    """Double-DQN targets [B]: r + gamma * target(s')[argmax_a q(s', a)], the second term 0 where
    ``terminated`` ([B] bool); a truncated transition bootstraps like any other."""
    best = q(next_obs).argmax(-1, keepdim=True)
    return rewards + gamma * (~terminated).to(rewards.dtype) * target(next_obs).gather(-1, best).squeeze(-1)


class QLearner:
    """The updates of ``q`` (obs [B, OBS_DIM] -> Q [B, N_ACTIONS]) and of its Polyak-averaged target."""

    def __init__(self, q: nn.Module, config: CQLConfig) -> None:
        self.q, self.config = q, config
        self.target = copy.deepcopy(q).requires_grad_(False)
        self.optimizer = torch.optim.Adam(q.parameters(), lr=config.ppo.lr, eps=config.ppo.adam_eps,
                                          weight_decay=config.ppo.weight_decay)
        self.generator = torch.Generator().manual_seed(derive_seed(config.seed, SHUFFLE_STREAM))

    def epoch(self, data: OfflineData, model: ActorCritic) -> dict[str, float]:
        """One pass over ``data``'s training rows in a shuffled order; the row's metrics (module docstring)."""
        order = data.train[torch.randperm(len(data.train), generator=self.generator)]
        sums = dict.fromkeys(METRICS, 0.0)
        steps = 0
        for start in range(0, len(order), self.config.batch_size):
            for key, value in self.step(data, order[start:start + self.config.batch_size]).items():
                sums[key] += value
            steps += 1
        out = {k: v / max(steps, 1) for k, v in sums.items()}
        out["policy_loss"] = out["td_loss"] + self.config.alpha * out["cql_loss"]
        out["train_accuracy"] = agreement(model, data, data.train)
        out["val_accuracy"] = agreement(model, data, data.val) if len(data.val) else math.nan
        return out

    def step(self, data: OfflineData, idx: torch.Tensor) -> dict[str, float]:
        """One gradient step on the transitions ``idx`` [B], then the target's Polyak step."""
        cfg = self.config
        y = td_targets(self.q, self.target, data.rewards[idx], data.next_obs[idx], data.terminated[idx],
                       cfg.ppo.gamma)
        q_all = self.q(data.obs[idx])
        q_data = q_all.gather(-1, data.actions[idx, None]).squeeze(-1)
        td = F.smooth_l1_loss(q_data, y)
        cql = (torch.logsumexp(q_all, -1) - q_data).mean()
        self.optimizer.zero_grad()
        (td + cfg.alpha * cql).backward()
        norm = torch.nn.utils.clip_grad_norm_(self.q.parameters(), cfg.ppo.max_norm)
        self.optimizer.step()
        with torch.no_grad():
            for target, online in zip(self.target.parameters(), self.q.parameters(), strict=True):
                target.lerp_(online, cfg.tau)
            entropy = torch.distributions.Categorical(logits=q_all).entropy().mean()
        return {"td_loss": float(td.detach()), "cql_loss": float(cql.detach()),
                "q_data_mean": float(q_data.detach().mean()), "entropy": float(entropy), "grad_norm": float(norm)}
