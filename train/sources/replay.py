"""The ``replay:<run>`` source: a recording fed to the learner as a stream, paced at 20 Hz x rate or as fast as
possible.

``<run>`` is a consumed stream, a run id in ``runs/`` or an MCAP path of either kind; its ticks go through the
same :class:`~drivelog.train.sources.assembler.EpisodeBatcher` as the Kafka source's, in file order. A consumed
stream yields exactly the live learner's batches (each checked against its ``batch`` mark), so a fresh learner
with the same seed and config ends bit-identical; a resumed learner rebuilds batches before its start from the
file. Running out of episodes is a ``TrainError``. In full: docs/training.md ("Replay source")."""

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
