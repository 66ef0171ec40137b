"""The training loop: rollout -> update (LFPPO jumps inside the learner) -> metrics -> checkpoint, per iteration.

Reading order: :class:`TrainConfig` (every field is a ``drivelog train`` flag), :class:`Trainer` (set-up,
:meth:`Trainer.run`, one :meth:`Trainer.iterate` per iteration), then the checkpoint helpers.

Per iteration i (0-based; ``policy_version`` i = updates behind the acting weights):
  1. the source records the rollout with the weights of ``iter-<i>.pt`` (sampling, seeded per episode);
  2. the learner updates on that batch (PPO; LFPPO adds its Lévy jump and decays its scale);
  3. ``iter-<i+1>.pt`` is written (weights, config, versions, learner state, history), atomically;
  4. the run's ``train_iterations`` Parquet file is rewritten with one more row; the rollout runs are indexed.

Determinism: the weights' init, the learner's shuffles and jumps, the rollouts' SUMO seeds and action sampling
all derive from ``seed`` and the iteration (``drivelog.train.base.seeds``); nothing reads the global RNG. So the
same config gives bit-identical weights, and a run resumed from ``iter-<k>.pt`` ends where the uninterrupted
run ends (same ``threads`` and the same machine: float reductions depend on both).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM
from drivelog.store.home import Home
from drivelog.train.base import iterations
from drivelog.train.base.checkpoints import checkpoint_path, claim_run
from drivelog.train.base.run_config import TrainConfig, check_source_spec
from drivelog.train.core.config import Algo
from drivelog.train.core.policy import ActorCritic, load_checkpoint, save_checkpoint, state_hash
from drivelog.train.core.policy_driver import VERSION_DIGITS
from drivelog.train.core.ppo import PPO, derive_seed, initial_model, make_learner
from drivelog.train.evaluation.curve import curve_due
from drivelog.train.offline import lineage as offline_lineage
from drivelog.train.sources.rollout import PolicySnapshot, Rollout
from drivelog.train.sources.source import Source, make_source

if TYPE_CHECKING:
    from drivelog.ingest.kafka.client import KafkaConfig
    from drivelog.train.evaluation.curve import CurveProbe

_VALUE_STREAM = 8
"""``derive_seed`` stream of the value warm-up's shuffles (a run started from a value-less ``--init``)."""
"""Indexes recorded runs into the store (filled by the CLI from ``drivelog.store``)."""
IterationCallback = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class TrainResult:
    """What a finished :meth:`Trainer.run` leaves: the run, its last checkpoint and the weights' hash."""

    train_run: str
    checkpoint: Path
    state_hash: str
    iterations: int
    rows: list[dict[str, Any]]


def temper_actor(model: ActorCritic, temperature: float) -> None:
    """Divide ``model``'s action logits by ``temperature`` (its last actor layer's weights and bias scaled by
    1/T, in place): the argmax, so every greedy action, is unchanged; the entropy rises for T > 1."""
    if temperature == 1.0:
        return
    last = [m for m in model.actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.div_(temperature)
        last.bias.div_(temperature)


class Trainer:
    """Trains one run into ``home``: new, or resumed from a checkpoint of the run (``resume``).

    A resumed trainer takes its config from the checkpoint; only ``iterations`` (the new total),
    ``index_after`` and ``threads`` come from ``config``. The trainer holds its run's name from before its first
    write until :meth:`run` ends (:func:`~drivelog.train.base.checkpoints.claim_run`): a new run with the name of
    one that exists is refused unless ``overwrite``, and a second process on the same run is refused. With
    ``index`` (as ``drivelog train`` runs it) each iteration's rollout runs go into the store's catalog while
    ``config.index_after`` holds.
    """

    def __init__(self, home: Home, config: TrainConfig, *, resume: Path | None = None,
                 index: bool = False, source: Source | None = None,
                 kafka: KafkaConfig | None = None, init: Path | None = None, overwrite: bool = False) -> None:
        if source is None:
            check_source_spec(config.source)  # before anything is written
        self.home = home.ensure_writable()
        self.index = index
        payload = load_checkpoint(resume) if resume is not None else None
        if payload is not None:  # the run's own config; a budget given now replaces its budget
            given = config.ticks is not None or config.iterations is not None
            saved = TrainConfig.from_dict(payload["config"])
            config = replace(saved, index_after=config.index_after, threads=config.threads,
                             ticks=config.ticks if given else saved.ticks,
                             iterations=config.iterations if given else saved.iterations)
        # --init: start from another run's weights (BC or any checkpoint); its width wins over --hidden
        start = (offline_lineage.load_init(init, action_set=config.session.action_set)
                 if init is not None and payload is None else None)
        if start is not None:
            config = replace(config, ppo=replace(config.ppo, hidden=start.hidden))
        torch.set_num_threads(config.threads)
        self.train_run: str = payload["train_run"] if payload else config.make_run_name()
        self.config = replace(config, run_name=self.train_run)
        self.model = initial_model(OBS_DIM, N_ACTIONS, config.ppo.hidden, config.seed)
        if start is not None:
            self.model.load_state_dict(dict(start.state))
            temper_actor(self.model, config.init_temperature)
        elif payload is None and config.init_temperature != 1.0:
            from drivelog.errors import ConfigError

            raise ConfigError("--init-temperature tempers an --init checkpoint: give --init CKPT too",
                              flag="--init-temperature")
        self.lineage: dict[str, Any] | None = start.lineage if start else (payload or {}).get("lineage")
        """Where the initial weights came from (None for a run from scratch), see ``offline.lineage``."""
        self.value_head: str = start.value_head if start else str((payload or {}).get("value_head", "ppo"))
        self.learner: PPO = make_learner(config.algo, self.model, config.ppo, config.levy, config.seed)
        self.rows: list[dict[str, Any]] = []
        self.iteration = 0
        self._probe: CurveProbe | None = None
        if payload is not None:
            self.model.load_state_dict(payload["model"])
            self.learner.load_state_dict(payload["learner"])
            self.iteration, self.rows = int(payload["iteration"]), list(payload["history"])
        self._claim = claim_run(self.home, self.train_run, new=payload is None, overwrite=overwrite)
        try:
            if payload is None:
                self._save(0)
            # a resumed run re-records the rollouts of the iterations after its checkpoint, if it had begun them
            self.source = source or make_source(config.source, config.sim_config(self.home.root, self.train_run),
                                                start_iteration=self.iteration, start_ticks=self.ticks,
                                                kafka=kafka, stream=config.stream_config(self.home.root, self.train_run),
                                                replace_runs=payload is not None)
        except BaseException:
            self._claim.release()
            raise

    def checkpoint_path(self, iteration: int) -> Path:
        """``<home>/checkpoints/<train_run>/iter-<iteration>.pt``."""
        return checkpoint_path(self.home, self.train_run, iteration)

    @property
    def ticks(self) -> int:
        """Env ticks the run has recorded so far (every iteration's rollout)."""
        return int(self.rows[-1].get("total_ticks") or 0) if self.rows else 0

    def spent(self) -> float:
        """The share of the run's budget (``config.budget``: ticks or iterations) used so far, in [0, 1]: what
        every schedule runs over. Wall time is not in it."""
        return self.config.budget.share(self.iteration, self.ticks)

    def wall_minutes(self) -> float:
        """The iterations' summed wall time so far, in minutes (what ``--minutes`` stops at)."""
        return sum(float(r["wall_s"]) for r in self.rows) / 60.0

    def done(self) -> bool:
        """The budget is spent, or the ``--minutes`` stop is reached."""
        return self.spent() >= 1.0 or (self.config.minutes > 0 and self.wall_minutes() >= self.config.minutes)

    def run(self, on_iteration: IterationCallback | None = None) -> TrainResult:
        """Iterate until the budget is spent (or the ``--minutes`` stop is reached); ``on_iteration`` gets each
        new row."""
        try:
            self._redo_missed_curve_point()
            while not self.done():
                row = self.iterate()
                if on_iteration is not None:
                    on_iteration(row)
        finally:
            self.close()
        return TrainResult(self.train_run, self.checkpoint_path(self.iteration), state_hash(self.model),
                           self.iteration, list(self.rows))

    def _redo_missed_curve_point(self) -> None:
        """A run resumed from a checkpoint saved before its curve evaluation finished (the process died during
        it) evaluates that point first: the curve keeps every point the budget made due."""
        if not (self.config.curve_episodes and self.rows) or self.rows[-1].get("val_success") is not None:
            return
        before = self.config.budget.share(self.iteration - 1, int(self.rows[-2].get("total_ticks") or 0)
                                          if len(self.rows) > 1 else 0)
        if not curve_due(before, self.spent(), self.config.curve_every):
            return
        self._curve_point(self.rows[-1])
        self._write_rows()

    def close(self) -> None:
        """Close the source and give the run's name up (:meth:`run` does this when it ends)."""
        try:
            self.source.close()
        finally:
            self._claim.release()

    def iterate(self) -> dict[str, Any]:
        """One iteration: rollout with the current weights, update, checkpoint, metrics row, index."""
        started = time.perf_counter()
        i, share = self.iteration, self.spent()  # the schedules' position: the budget spent before this rollout
        acting = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        snapshot = PolicySnapshot(state=acting, policy_version=i, version=state_hash(acting)[:VERSION_DIGITS],
                                  checkpoint=self.checkpoint_path(i))
        rollout = self.source.next_batch(snapshot)
        if self.config.ppo.anneal_lr:
            self.learner.set_lr_fraction(1.0 - share)
        update_started = time.perf_counter()
        if self.value_head == "none":  # an --init checkpoint with an untrained critic: fit it first
            metrics = self._fit_value(rollout.batch)
        else:
            metrics = self.learner.update(rollout.batch)
        update_s = time.perf_counter() - update_started
        self.iteration = i + 1
        row = self._row(rollout, metrics, snapshot, update_s, time.perf_counter() - started, share)
        self.rows.append(row)
        self._save(self.iteration)
        if self.config.curve_episodes and curve_due(share, self.spent(), self.config.curve_every):
            self._curve_point(row)
        self._write_rows()
        if self.index and self.config.index_after and rollout.run_paths:
            from drivelog.store.indexer import index_runs  # DuckDB loads only for a run that indexes

            index_runs(self.home, rollout.run_paths)
        return row

    def _row(self, rollout: Rollout, metrics: dict[str, float], acted: PolicySnapshot, update_s: float,
             wall_s: float, share: float) -> dict[str, Any]:
        cfg, episodes = self.config, rollout.episodes
        n = max(len(episodes), 1)
        total = (self.rows[-1]["total_env_steps"] if self.rows else 0) + rollout.env_steps
        total_ticks = (self.rows[-1].get("total_ticks") or 0 if self.rows else 0) + rollout.ticks
        sim = self.config.sim_config(self.home.root, self.train_run)
        levy = cfg.algo != "ppo"
        return {
            "train_run": self.train_run, "algo": cfg.algo, "scenario": cfg.scenario, "source": cfg.source,
            "seed": cfg.seed, "iteration": self.iteration, "env_steps": rollout.env_steps,
            "total_env_steps": total, "episodes": len(episodes), "ticks": rollout.ticks,
            "total_ticks": total_ticks,
            "route_completion": float(np.mean([e.route_completion for e in episodes])) if episodes else None,
            "assist": sim.session_at(share).assist if cfg.source == "sim" else None,
            "reward_mean": float(rollout.batch.rewards.double().mean()),
            "return_mean": float(np.mean([e.reward_sum for e in episodes])) if episodes else float("nan"),
            "success_rate": sum(e.success for e in episodes) / n,
            "collision_rate": sum(e.collision for e in episodes) / n,
            **{k: float(metrics[k]) for k in ("entropy", "policy_loss", "value_loss", "approx_kl",
                                               "clip_fraction", "grad_norm")},
            "levy_beta": float(metrics["levy_beta"]) if levy else None,
            "levy_lambda": float(metrics["levy_lambda"]) if cfg.algo == Algo.LFPPO else None,
            "steps_per_s": rollout.env_steps / wall_s if wall_s > 0 else 0.0,
            "rollout_s": rollout.wall_s, "update_s": update_s, "wall_s": wall_s,
            "rollout_run_ids": list(rollout.run_ids),
            "checkpoint": str(self.checkpoint_path(self.iteration).relative_to(self.home.root)),
            "policy_version": acted.policy_version, "policy_hash": acted.version,
            "state_hash": state_hash(self.model),
        }

    def _curve_point(self, row: dict[str, Any]) -> None:
        """Evaluate the current checkpoint on the curve's episodes into ``row`` (the last one), and save the
        history with it again, for a resumed run's curve."""
        row.update(self._curve_probe()(self.checkpoint_path(self.iteration), self.iteration))
        self._save(self.iteration)

    def _write_rows(self) -> None:
        if self.lineage is None:
            iterations.write_rows(self.home, self.train_run, self.rows)
        else:
            offline_lineage.write_rows(self.home, self.train_run, self.rows, self.lineage)

    def _curve_probe(self) -> CurveProbe:
        if self._probe is None:
            from drivelog.train.evaluation.curve import CurveProbe

            self._probe = CurveProbe(self.home, self.train_run, self.config.scenario, self.config.curve_episodes,
                                     self.config.session.max_steps)
        return self._probe

    def _fit_value(self, batch: Any) -> dict[str, float]:
        """The value warm-up of ``offline.lineage``: one iteration that fits only the critic."""
        cfg = self.config.ppo
        returns = offline_lineage.discounted_returns(batch.rewards, batch.terminated, batch.truncated, cfg.gamma)
        generator = torch.Generator().manual_seed(derive_seed(self.config.seed, _VALUE_STREAM))
        metrics = offline_lineage.fit_value(self.model, batch.obs, returns, epochs=cfg.k_epochs, lr=cfg.lr,
                                            minibatch_size=cfg.minibatch_size or 128, generator=generator,
                                            max_norm=cfg.max_norm)
        self.value_head = "returns"
        return metrics

    def _save(self, iteration: int) -> Path:
        path = self.checkpoint_path(iteration)
        lineage = {} if self.lineage is None else {"lineage": self.lineage, "value_head": self.value_head}
        save_checkpoint(path, self.model, self.config.to_dict(), extra={
            "train_run": self.train_run, "algo": self.config.algo, "scenario": self.config.scenario,
            "iteration": iteration, "learner": self.learner.state_dict(), "history": list(self.rows),
            **lineage})
        return path
