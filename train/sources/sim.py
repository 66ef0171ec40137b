"""The ``sim`` source: rollouts recorded from SUMO with the current weights, in the learner's process or in
worker processes (the :class:`~drivelog.train.sources.source.Source` interface).

libsumo allows one simulation per process, so ``envs`` > 1 runs each env's rollout in its own worker process;
workers are spawned, not forked, because torch and fork do not mix.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import torch

from drivelog.closing import Closing
from drivelog.errors import TrainError
from drivelog.train.core.ppo import derive_seed
from drivelog.train.run_config import SimConfig
from drivelog.train.seeds import rollout_run_seed
from drivelog.train.sources.rollout import (
    PolicySnapshot,
    Rollout,
    RolloutPart,
    RolloutTask,
    run_rollout,
    to_batch,
)

_SAMPLE_STREAM = 2
"""``derive_seed`` stream of the rollouts' action sampling (0 and 1 are the learner's shuffle and noise)."""


class SimSource(Closing):
    """Rollouts recorded from SUMO with the current weights; iteration ``start_iteration`` comes first."""

    name = "sim"

    def __init__(self, config: SimConfig, *, start_iteration: int = 0) -> None:
        self.config = config
        self.iteration = start_iteration
        self.sample_seed = derive_seed(config.seed, _SAMPLE_STREAM)
        """Base seed of the rollout policies' action sampling."""
        self._pool: ProcessPoolExecutor | None = None

    def tasks(self, policy: PolicySnapshot, iteration: int) -> list[RolloutTask]:
        """The rollout tasks of ``iteration``, one per env, in env order."""
        cfg = self.config
        return [RolloutTask(home=cfg.home, scenario=cfg.scenario, run_id=f"{cfg.train_run}-i{iteration:04d}-e{e:02d}",
                            run_seed=rollout_run_seed(cfg.seed, iteration, e), episodes=n,
                            session=cfg.session_at(iteration), policy=policy, sample_seed=self.sample_seed,
                            threads=cfg.threads)
                for e, n in enumerate(cfg.env_episodes)]

    def next_batch(self, policy: PolicySnapshot) -> Rollout:
        """Record this iteration's episodes with ``policy``; returns them as one batch (env order)."""
        started = time.perf_counter()
        tasks = self.tasks(policy, self.iteration)
        parts = self._run(tasks) if self.config.use_processes else [run_rollout(t) for t in tasks]
        self.iteration += 1
        return _assemble(parts, time.perf_counter() - started)

    def _run(self, tasks: Sequence[RolloutTask]) -> list[RolloutPart]:
        if self._pool is None:
            context = multiprocessing.get_context("spawn")
            self._pool = ProcessPoolExecutor(max_workers=self.config.envs, mp_context=context,
                                             initializer=torch.set_num_threads, initargs=(self.config.threads,))
        futures: list[Future[RolloutPart]] = [self._pool.submit(run_rollout, t) for t in tasks]
        try:
            return [f.result() for f in futures]  # env order, whatever order they finish in
        except BrokenProcessPool as exc:
            self.close()
            raise TrainError(f"a rollout worker process died ({exc})") from exc

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None



def _assemble(parts: Sequence[RolloutPart], wall_s: float) -> Rollout:
    return Rollout(batch=to_batch(parts), episodes=[e for p in parts for e in p.episodes],
                   run_ids=[p.run_id for p in parts], run_paths=[p.path for p in parts if p.path is not None],
                   ticks=sum(p.ticks for p in parts), wall_s=wall_s)
