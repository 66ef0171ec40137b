"""Batches of whole episodes from a stream of ego ticks of many runs: the core the Kafka and replay sources share.

Input is ``(run id, ego record)`` in consumption order, each episode's ticks in step order. :class:`EpisodeBatcher`
pairs them per ``(run, episode)`` exactly as the sim source does, and a batch is the **first** ``episodes``
finished episodes that pass the checks (duplicate, partial, invalid, stale: counted in :class:`StreamStats`,
never raised), in the order they finished. The same stream into a learner with the same seed gives the same
batches. The rules: docs/training.md ("Sources")."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from drivelog.errors import TrainError
from drivelog.store.codec import Ego
from drivelog.store.metrics import Outcome
from drivelog.train.core.policy_driver import PolicyDriver, hidden_of, model_from_state
from drivelog.train.sources.rollout import (
    EpisodeStats,
    PolicySnapshot,
    Rollout,
    RolloutPart,
    TransitionCollector,
    to_batch,
)

_SUCCESS_MARGIN_M = 3.0
"""The session's arrival rule: within max(3 m, two ticks of travel) of the route's end is success."""


def outcome_of(final: Ego) -> str:
    """An episode's outcome from its terminal tick, by the session's own rule (``ingest/sim/session.py``)."""
    if final.truncated:
        return Outcome.TIMEOUT
    if final.collision:
        return Outcome.COLLISION
    if final.red_light:
        return Outcome.RED_LIGHT
    if final.route_remaining_m <= max(_SUCCESS_MARGIN_M, 2 * final.speed_mps * 0.05):
        return Outcome.SUCCESS
    return Outcome.STALLED


@dataclass
class StreamStats:
    """Counts over a source's life (ticks and episodes)."""

    ticks: int = 0
    """Ego ticks fed in (duplicates included)."""
    duplicates: int = 0
    """Ticks seen before (at-least-once redelivery), ignored."""
    used: int = 0
    """Episodes that went into batches."""
    stale: int = 0
    """Episodes dropped because their policy lagged more than ``max_policy_lag`` (or was unknown)."""
    partial: int = 0
    """Episodes dropped because they did not start at step 0 or skipped a step."""
    invalid: int = 0
    """Episodes dropped because a tick had no policy action (an ``idm`` run, say)."""
    empty: int = 0
    """Episodes that ended on their first tick (no transition to learn from)."""
    lags: dict[int, int] = field(default_factory=dict)
    """Used episodes per policy lag."""

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(slots=True)
class _Open:
    """An episode being assembled."""

    collector: TransitionCollector | None
    """None once the episode is known to be unusable (it is then only waited out)."""
    next_step: int
    policy_version: int = -1
    reward_sum: float = 0.0
    reason: str = ""
    """Why it will be dropped: "partial" or "invalid" ("" while it is fine)."""


class EpisodeBatcher:
    """Turns interleaved ``(run id, ego)`` ticks into batches of ``episodes`` whole episodes (module docstring)."""

    def __init__(self, *, episodes: int, max_policy_lag: int | None) -> None:
        if episodes < 1:
            raise TrainError(f"a batch needs at least one episode, got {episodes}")
        self.episodes = episodes
        self.max_policy_lag = max_policy_lag
        self.stats = StreamStats()
        self._open: dict[tuple[str, int], _Open] = {}
        self._finished: set[tuple[str, int]] = set()
        self._parts: list[RolloutPart] = []
        self._version = 0
        self._driver: PolicyDriver | None = None

    def begin(self, policy: PolicySnapshot) -> None:
        """Start a batch for the learner at ``policy`` (its version judges lag, its critic bootstraps)."""
        self._version = policy.policy_version
        model = model_from_state(policy.state, hidden_of(policy.state))
        self._driver = PolicyDriver(model, policy_version=policy.policy_version, version=policy.version)

    @property
    def full(self) -> bool:
        return len(self._parts) >= self.episodes

    def add(self, run_id: str, ego: Ego) -> bool:
        """Feed the next tick; True when it completed the batch (take it with :meth:`take`)."""
        if self.full:
            raise TrainError("the batch is full: take() it before adding more ticks")
        self.stats.ticks += 1
        key = (run_id, ego.episode)
        state = self._open.get(key)
        if state is None:
            if key in self._finished:
                self.stats.duplicates += 1
                return False
            state = self._open[key] = _Open(self._new_collector(), 0)
            state.policy_version = ego.policy_version
        if ego.step < state.next_step:
            self.stats.duplicates += 1
            return False
        if ego.step > state.next_step and not state.reason:
            state.collector, state.reason = None, "partial"
        state.next_step = ego.step + 1
        state.reward_sum += float(ego.reward)
        if state.collector is not None:
            try:
                state.collector.add(ego)
            except TrainError:
                state.collector, state.reason = None, "invalid"
        if ego.terminated or ego.truncated:
            return self._finish(run_id, ego, state)
        return False

    def _new_collector(self) -> TransitionCollector:
        return TransitionCollector(self._bootstrap)

    def _bootstrap(self, obs: np.ndarray) -> float:
        if self._driver is None:
            raise TrainError("EpisodeBatcher.begin() was not called")
        return self._driver.value_of(obs)

    def _finish(self, run_id: str, final: Ego, state: _Open) -> bool:
        key = (run_id, final.episode)
        del self._open[key]
        self._finished.add(key)
        if state.collector is None:
            if state.reason == "partial":
                self.stats.partial += 1
            else:
                self.stats.invalid += 1
            return False
        lag = self._version - state.policy_version
        if self.max_policy_lag is not None and not (state.policy_version >= 0 and 0 <= lag <= self.max_policy_lag):
            self.stats.stale += 1
            return False
        arrays = state.collector.arrays()
        if not len(arrays["actions"]):  # ended on its first tick: nothing to learn from
            self.stats.empty += 1
            return False
        stats = EpisodeStats(run_id=run_id, episode=final.episode, seed=-1, outcome=outcome_of(final),
                             steps=final.step + 1, reward_sum=state.reward_sum,
                             route_completion=float(final.route_progress))
        self._parts.append(RolloutPart(run_id=run_id, path=None, **arrays, episodes=[stats],
                                       ticks=final.step + 1, wall_s=0.0))
        self.stats.used += 1
        self.stats.lags[lag] = self.stats.lags.get(lag, 0) + 1
        return self.full

    def take(self, wall_s: float) -> Rollout:
        """The finished batch, its episodes in the order they finished; the next batch starts empty."""
        if not self.full:
            raise TrainError(f"the batch has {len(self._parts)} of {self.episodes} episodes")
        parts, self._parts = self._parts, []
        run_ids = list(dict.fromkeys(p.run_id for p in parts))
        return Rollout(batch=to_batch(parts), episodes=[e for p in parts for e in p.episodes], run_ids=run_ids,
                       run_paths=[], ticks=sum(p.ticks for p in parts), wall_s=wall_s)

    @property
    def open_episodes(self) -> int:
        """Episodes started but not finished yet."""
        return len(self._open)
