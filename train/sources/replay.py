"""The ``replay:<run>`` source: a recording fed to the learner as a stream, paced at 20 Hz x rate or as fast as
possible.

``<run>`` is a consumed stream (``<home>/consumed/<name>.mcap``, what a Kafka learner recorded), a run id in
the home's ``runs/``, or the path of an MCAP file of either kind. The ticks go through the same
:class:`~drivelog.train.sources.assembler.EpisodeBatcher` as the Kafka source's, in file order, so:

- a **consumed stream** yields exactly the batches the live learner trained on (same episodes, same order, same
  lag decisions with the same ``max_policy_lag``, same truncation bootstraps given the same weights): a fresh
  learner with the same seed and config ends with bit-identical weights. Each batch is checked against the
  ``batch`` mark the live learner wrote after it, and a mismatch (another ``--episodes-per-iteration`` or
  ``--max-policy-lag``) fails with a message saying so;
- an **ordinary run** (a sim rollout, an archived actor run) is one run's episodes in order; every episode is
  used whatever its policy version (it comes from another training run, so "lag" means nothing there), and
  the logged behaviour log-probs correct the ratio, truncated at ``off_policy_clip``.

A resumed learner (``start_iteration`` k) gets batch k: the source first assembles the batches before it
from the file (checked against the marks, then discarded), which rebuilds the state of the episodes that
were open at that point exactly. A consumed stream of a Kafka learner resumed at s holds batches s, s + 1, ...
The recording must hold enough episodes for the iterations asked; running out is a ``TrainError``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from drivelog.errors import FormatError, NotFoundError, TrainError
from drivelog.replay import open_replay, resolve_run
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.train.base.run_config import StreamConfig
from drivelog.train.sources.assembler import EpisodeBatcher, StreamStats
from drivelog.train.sources.consumed_stream import (
    CONSUMED_DIR,
    FORMAT_VERSION,
    BatchMark,
    StreamTick,
    is_consumed,
    read_stream,
)
from drivelog.train.sources.rollout import PolicySnapshot, Rollout

PREFIX = "replay:"


def resolve_replay(home: Home, spec: str) -> Path:
    """The file ``--source replay:<run>`` names: a path, ``<home>/consumed/<run>.mcap``, or a run id in ``runs/``.

    Raises NotFoundError naming ``--source``.
    """
    name = spec.removeprefix(PREFIX)
    consumed = home.root / CONSUMED_DIR / f"{name}.mcap"
    if "/" not in name and not name.endswith(".mcap") and consumed.is_file():
        return consumed
    try:
        return resolve_run(name, home)
    except NotFoundError as exc:
        raise NotFoundError(f"{spec}: no consumed stream or run {name!r} in {home.root} (or give the path of "
                            f"an .mcap file)", flag="--source") from exc


class ReplaySource:
    """Batches from a recording (module docstring); positioned at ``start_iteration`` of a consumed stream."""

    name = "replay"

    def __init__(self, spec: str, config: StreamConfig, *, start_iteration: int = 0) -> None:
        self.path = resolve_replay(Home(config.home), spec)
        self.config = config
        self._replay = open_replay(self.path, channels=[Channel.EGO, Channel.EVENTS], rate=config.replay_rate)
        try:
            info = self._replay.info
            self.consumed = is_consumed(info)
            first = _check_consumed(self.path, info, start_iteration) if self.consumed else 0
        except BaseException:
            self._replay.close()
            raise
        self.iteration = first
        """The iteration of the next batch in the file."""
        self._start = start_iteration
        lag = config.max_policy_lag if self.consumed else None
        self.batcher = EpisodeBatcher(episodes=config.episodes, max_policy_lag=lag)
        self._items: Iterator[StreamTick | BatchMark] = read_stream(self._replay, self._replay.run_id)

    @property
    def stats(self) -> StreamStats:
        return self.batcher.stats

    def next_batch(self, policy: PolicySnapshot) -> Rollout:
        """The next batch of the recording (blocks while the pacer holds ticks back)."""
        while self.iteration < self._start:  # a resumed learner: rebuild the batches before its position
            self._batch(replace(policy, policy_version=self.iteration))
        return self._batch(policy)

    def _batch(self, policy: PolicySnapshot) -> Rollout:
        started = time.perf_counter()
        self.batcher.begin(policy)
        for item in self._items:
            if isinstance(item, BatchMark):  # the live learner's batch ended before ours did
                raise self._mismatch()
            if self.batcher.add(item.run_id, item.ego):
                break
        else:
            raise TrainError(f"{self.path} ran out after {self.iteration} batches: it holds fewer episodes than "
                             f"--iterations x --episodes-per-iteration need")
        rollout = self.batcher.take(time.perf_counter() - started)
        if self.consumed:
            self._check_mark(rollout)
        self.iteration += 1
        return rollout

    def _check_mark(self, rollout: Rollout) -> None:
        """The live learner's mark comes right after the tick that completed its batch: compare."""
        mark = next(self._items, None)
        if mark is None:
            return  # the live learner stopped before writing it
        ours = BatchMark(self.iteration, rollout.env_steps, [(e.run_id, e.episode) for e in rollout.episodes])
        if not isinstance(mark, BatchMark) or mark != ours:
            raise self._mismatch()

    def _mismatch(self) -> TrainError:
        return TrainError(f"{self.path}: batch {self.iteration} does not match the one the live learner took "
                          f"(replay with its --episodes-per-iteration and --max-policy-lag)")

    def close(self) -> None:
        self._replay.close()


def _check_consumed(path: Path, info: dict[str, object], start_iteration: int) -> int:
    """The consumed stream's first iteration, checked against its format and the learner's position."""
    version = info.get("format_version")
    if version != FORMAT_VERSION:
        raise FormatError(f"{path} is consumed-stream format version {version!r}; this drivelog reads "
                          f"{FORMAT_VERSION}")
    first = info.get("start_iteration", 0)
    if not isinstance(first, int) or first > start_iteration:
        raise TrainError(f"{path} starts at iteration {first}; this learner is at iteration {start_iteration}")
    return first
