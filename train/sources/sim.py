"""The ``sim`` source: rollouts recorded from SUMO with the current weights, in the learner's process or in
worker processes (the :class:`~drivelog.train.sources.source.Source` interface).

libsumo allows one simulation per process, so ``envs`` > 1 runs each env's rollout in its own worker process;
workers are spawned, not forked, because torch and fork do not mix.

In the learner's process, the next iteration's session is opened and its first episode loaded and warmed up
(SUMO alone: no policy is needed until the ego is in) on a thread of its own while the learner updates:
:class:`_Prepared`. The GIL-free step lets that run on the second core; the episodes, transitions and files
are the same as without it (tests/test_train.py). Another simulation opened in the process meanwhile (an
evaluation, a ``DriveEnv``) closes the prepared one first and the rollout then opens its own.
"""

from __future__ import annotations

import multiprocessing
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import torch

from drivelog.closing import Closing
from drivelog.errors import TrainError
from drivelog.ingest.sim.session import Session
from drivelog.train.base.run_config import SimConfig
from drivelog.train.base.seeds import rollout_run_seed
from drivelog.train.core.ppo import derive_seed
from drivelog.train.sources.rollout import (
    PolicySnapshot,
    Rollout,
    RolloutPart,
    RolloutTask,
    open_prepared,
    run_rollout,
    to_batch,
)

_SAMPLE_STREAM = 2
"""``derive_seed`` stream of the rollouts' action sampling (0 and 1 are the learner's shuffle and noise)."""


class SimSource(Closing):
    """Rollouts recorded from SUMO with the current weights; iteration ``start_iteration`` comes first, after
    ``start_ticks`` ticks of the run (the curriculum's position in the budget)."""

    name = "sim"

    def __init__(self, config: SimConfig, *, start_iteration: int = 0, start_ticks: int = 0,
                 replace_runs: bool = False) -> None:
        """``replace_runs``: record over rollout run files that exist (a resumed run's own, of iterations after
        its checkpoint); else such a file is refused (a run file is never silently replaced)."""
        self.config = config
        self.iteration = start_iteration
        self.ticks = start_ticks
        """Ticks recorded by the run so far (this source's rollouts and, when resumed, the ones before)."""
        self.replace_runs = replace_runs
        self.sample_seed = derive_seed(config.seed, _SAMPLE_STREAM)
        """Base seed of the rollout policies' action sampling."""
        self._pool: ProcessPoolExecutor | None = None
        self._prepared: _Prepared | None = None

    def share(self) -> float:
        """The share of the run's budget spent before the next rollout."""
        return self.config.budget.share(self.iteration, self.ticks)

    def tasks(self, policy: PolicySnapshot, iteration: int) -> list[RolloutTask]:
        """The rollout tasks of ``iteration`` (the next one: the curriculum's assist is the budget's present
        share's), one per env, in env order."""
        cfg = self.config
        session = cfg.session_at(self.share())
        return [RolloutTask(home=cfg.home, scenario=cfg.scenario, run_id=f"{cfg.train_run}-i{iteration:04d}-e{e:02d}",
                            run_seed=rollout_run_seed(cfg.seed, iteration, e), episodes=n,
                            session=session, policy=policy, sample_seed=self.sample_seed, threads=cfg.threads,
                            overwrite=self.replace_runs)
                for e, n in enumerate(cfg.env_episodes)]

    def next_batch(self, policy: PolicySnapshot) -> Rollout:
        """Record this iteration's episodes with ``policy``; returns them as one batch (env order)."""
        started = time.perf_counter()
        tasks = self.tasks(policy, self.iteration)
        if self.config.use_processes:
            parts = self._run(tasks)
        else:
            prepared, self._prepared = self._prepared, None
            first = prepared.take(tasks[0]) if prepared is not None else None
            parts = [run_rollout(t, first if k == 0 else None) for k, t in enumerate(tasks)]
        rollout = _assemble(parts, time.perf_counter() - started)
        self.iteration += 1
        self.ticks += rollout.ticks
        if not self.config.use_processes and self.config.prepare_ahead and self.share() < 1.0:
            (task, *_) = self.tasks(policy, self.iteration)  # only the policy differs, unused until then
            self._prepared = _Prepared(task)
        return rollout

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
        prepared, self._prepared = self._prepared, None
        if prepared is not None:
            prepared.release()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None



class _Prepared:
    """The session of a rollout task, opened and its first episode prepared on a thread of its own."""

    def __init__(self, task: RolloutTask) -> None:
        self.task = task
        self._session: Session | None = None
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._open, name="drivelog-prepare", daemon=True)
        self._thread.start()

    def _open(self) -> None:
        try:
            session = open_prepared(self.task, lambda s: s.hold_yielding(self.release))
        except Exception:  # noqa: BLE001 - not prepared: the rollout opens its own session and meets the error
            return
        with self._lock:
            self._session = session

    def take(self, task: RolloutTask) -> Session | None:
        """The prepared session if it was prepared for ``task`` (now the caller's to close), else None."""
        self._thread.join()
        with self._lock:
            session, self._session = self._session, None
        if session is None:
            return None
        session.hold_yielding(None)
        if _key(task) != _key(self.task):
            session.close()
            return None
        return session

    def release(self) -> None:
        """Close the prepared session (once the thread preparing it is done)."""
        if threading.current_thread() is not self._thread:
            self._thread.join()
        with self._lock:
            session, self._session = self._session, None
        if session is not None:
            session.close()


def _key(task: RolloutTask) -> tuple[object, ...]:
    """What a prepared session and its first episode depend on."""
    return task.home, task.scenario, task.run_seed, task.session


def _assemble(parts: Sequence[RolloutPart], wall_s: float) -> Rollout:
    return Rollout(batch=to_batch(parts), episodes=[e for p in parts for e in p.episodes],
                   run_ids=[p.run_id for p in parts], run_paths=[p.path for p in parts if p.path is not None],
                   ticks=sum(p.ticks for p in parts), wall_s=wall_s)
