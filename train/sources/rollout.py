"""Rollouts: record episodes with a sampling policy and turn the recorded ticks into training transitions.

A rollout is one :class:`~drivelog.ingest.recorder.Recorder` run (one MCAP file under the home's ``runs/``,
driver "policy" at the weights' version). The recorder hands every tick it writes to a
:class:`TransitionCollector` (which takes ego records read back from a recording just as well), which pairs ego message k's ``obs``, ``action``, ``behaviour_logprob`` and
``value`` with message k + 1's ``reward``, ``terminated`` and ``truncated`` (docs/telemetry.md, "ego: one
transition step"). So the learner trains on exactly what was recorded: observations as float32 (the wire
type), the actions, log-probs and values as logged.

:func:`run_rollout` is a plain function of a picklable :class:`RolloutTask`, so the sim source runs it in the
learner's process or in a worker process alike; :func:`to_batch` concatenates parts in the order given.
:class:`Rollout` is what every source (:mod:`drivelog.train.sources`) hands the learner for one iteration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from drivelog.errors import FormatError, TrainError
from drivelog.ingest.recorder import EpisodeSummary, Recorder, RunConfig
from drivelog.ingest.sim.scenarios import episode_seed, get_scenario
from drivelog.ingest.sim.session import Session, SessionConfig, Tick
from drivelog.ingest.sim.shaping import OBS_DIM
from drivelog.store.codec import Ego
from drivelog.store.home import Home
from drivelog.store.metrics import Outcome
from drivelog.train.core.policy_driver import PolicyDriver, hidden_of, model_from_state
from drivelog.train.core.ppo import Batch


@dataclass(frozen=True, kw_only=True)
class PolicySnapshot:
    """The weights that act in a rollout, and how recordings name them.

    ``state`` is a CPU state_dict; ``policy_version`` the number of updates behind it (logged per tick);
    ``version`` its state-hash prefix (the driver version); ``checkpoint`` the file holding it (the run's
    driver spec is ``policy:<checkpoint>``).
    """

    state: Mapping[str, torch.Tensor]
    policy_version: int
    version: str
    checkpoint: Path | None = None

    @property
    def driver_spec(self) -> str:
        """``policy:<checkpoint>`` as recorded in the run's config."""
        return f"policy:{self.checkpoint}" if self.checkpoint else "policy:<in-memory>"


@dataclass(frozen=True, kw_only=True)
class RolloutTask:
    """One env's share of an iteration: record ``episodes`` episodes of run ``run_id`` with ``policy``."""

    home: Path
    scenario: str
    run_id: str
    run_seed: int
    episodes: int
    session: SessionConfig
    policy: PolicySnapshot
    sample_seed: int
    """Base seed of the per-episode action-sampling generators (see ``policy_driver``)."""
    threads: int = 1
    """torch threads for the policy's forward passes in this process."""
    overwrite: bool = False
    """Record over ``runs/<run_id>.mcap`` when it exists (a resumed run's own rollout); else refuse."""


@dataclass(frozen=True, slots=True)
class EpisodeStats:
    """One rollout episode's outcome; ``reward_sum`` is its undiscounted return."""

    run_id: str
    episode: int
    seed: int
    outcome: str
    steps: int
    reward_sum: float
    route_completion: float = float("nan")
    """Route progress at the episode's end (0-1)."""

    @property
    def success(self) -> bool:
        return self.outcome == Outcome.SUCCESS

    @property
    def collision(self) -> bool:
        return self.outcome == Outcome.COLLISION


@dataclass
class RolloutPart:
    """Transitions of one rollout run as numpy arrays [n] (obs [n, OBS_DIM] float32), in tick order.

    ``next_values`` is V(s_{t+1}): the next logged value inside an episode, 0 after a terminal step and the
    critic's value of the final observation after a truncation.
    """

    run_id: str
    path: Path | None
    obs: np.ndarray
    actions: np.ndarray
    logprobs: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    next_values: np.ndarray
    episodes: list[EpisodeStats]
    ticks: int
    wall_s: float

    @property
    def size(self) -> int:
        return len(self.actions)


@dataclass(frozen=True)
class Rollout:
    """What a source hands the learner for one iteration."""

    batch: Batch
    """Transitions [T] in a fixed order (env 0's episodes, then env 1's, ...)."""
    episodes: list[EpisodeStats]
    """Every episode the batch came from, in the same order."""
    run_ids: list[str]
    """The recorded runs holding these transitions (one per env)."""
    run_paths: list[Path]
    """Their MCAP files."""
    ticks: int
    """Ticks recorded (transitions plus one terminal tick per episode)."""
    wall_s: float
    """Wall time of :meth:`Source.next_batch`, seconds."""

    @property
    def env_steps(self) -> int:
        """Transitions in the batch (environment steps with an action)."""
        return self.batch.size


@dataclass
class _Pending:
    obs: list[np.ndarray] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    logprobs: list[float] = field(default_factory=list)
    values: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    next_values: list[float] = field(default_factory=list)


class TransitionCollector:
    """Builds decision transitions from ego records in recording order (live ticks or a recording read back).

    A transition starts at a decision tick (obs, action, log-prob, value) and spans the ticks its action was
    held (``ego.action_held``): its reward is the sum of their rewards, and it ends at the next decision tick
    (whose value is its next value) or at the episode's last tick. So discounting and GAE run per decision;
    with one decision per tick this is the per-tick transition. ``bootstrap`` gives V(obs) of a truncated
    episode's final observation [OBS_DIM] float32 (no value is logged on that tick). An ego record ends its
    episode when it is ``terminated`` or ``truncated`` (the session sets one of them on the last tick).
    """

    def __init__(self, bootstrap: Callable[[np.ndarray], float]) -> None:
        self._bootstrap = bootstrap
        self._data = _Pending()
        self._truncated: list[tuple[int, np.ndarray]] = []
        """(index into next_values, final observation) of truncated episodes, valued in :meth:`arrays`: on the
        thread that asks for the arrays, not the recorder's writer thread that feeds :meth:`on_tick` (there each
        episode's new thread paid torch's per-thread set-up, ~8 ms, on the episode's last tick)."""
        self._open = 0  # 1 while a decision's transition waits for its reward sum and next value
        self._reward = 0.0

    def on_tick(self, tick: Tick) -> None:
        """The recorder's ``on_tick`` callback."""
        self.add(tick.ego)

    def add(self, ego: Ego) -> None:
        """Take the next ego record of the run (episodes in order, steps 0, 1, ... within each)."""
        data, done = self._data, ego.terminated or ego.truncated
        if ego.step > 0 and self._open:
            self._reward += float(ego.reward)
        if done:
            if self._open:
                self._end_transition(bool(ego.terminated), bool(ego.truncated))
            self._close_episode(ego)
            return
        if ego.action_held:
            if not self._open:
                raise TrainError(f"tick {ego.step} of episode {ego.episode} holds an action no decision chose")
            return
        if ego.action < 0 or math.isnan(ego.behaviour_logprob):
            raise TrainError(f"tick {ego.step} of episode {ego.episode} has no policy action to learn from")
        if len(ego.obs) != OBS_DIM:
            raise FormatError(f"tick {ego.step} of episode {ego.episode} holds {len(ego.obs)} observation values; "
                              f"this drivelog's policies take {OBS_DIM} (recorded by an older format: record it "
                              "again)")
        if self._open:
            self._end_transition(False, False)
            data.next_values.append(float(ego.value))
        data.obs.append(np.asarray(ego.obs, dtype=np.float32))
        data.actions.append(int(ego.action))
        data.logprobs.append(float(ego.behaviour_logprob))
        data.values.append(float(ego.value))
        self._open, self._reward = 1, 0.0

    def _end_transition(self, terminated: bool, truncated: bool) -> None:
        data = self._data
        data.rewards.append(self._reward)
        data.terminated.append(terminated)
        data.truncated.append(truncated)

    def _close_episode(self, ego: Ego) -> None:
        if not self._open:  # an episode that ended on its first tick has no transition
            return
        # terminated: no bootstrap (GAE ignores it anyway); truncated: V of the observation it was cut at
        if ego.truncated:
            self._truncated.append((len(self._data.next_values), np.asarray(ego.obs, dtype=np.float32)))
        self._data.next_values.append(0.0)
        self._open = 0

    def arrays(self) -> dict[str, np.ndarray]:
        """The collected transitions; every episode must have ended."""
        d = self._data
        if self._open or not (len(d.actions) == len(d.rewards) == len(d.next_values)):
            raise TrainError("rollout ended inside an episode: transitions are incomplete")
        for index, final in self._truncated:
            d.next_values[index] = self._bootstrap(final)
        self._truncated = []
        obs = np.stack(d.obs).astype(np.float32) if d.obs else np.zeros((0, OBS_DIM), np.float32)
        return {"obs": obs, "actions": np.asarray(d.actions, np.int64),
                "logprobs": np.asarray(d.logprobs, np.float32), "values": np.asarray(d.values, np.float32),
                "rewards": np.asarray(d.rewards, np.float32), "terminated": np.asarray(d.terminated, bool),
                "truncated": np.asarray(d.truncated, bool), "next_values": np.asarray(d.next_values, np.float32)}


def open_prepared(task: RolloutTask, on_open: Callable[[Session], None]) -> Session:
    """A session for ``task``'s run, opened, with its first episode loaded and warmed up
    (``Session.prepare_episode``): what :func:`run_rollout` would do first, done ahead. ``on_open`` gets the
    session before it starts the simulation (to mark it as held ahead)."""
    scenario = get_scenario(task.scenario)
    home = Home(task.home)
    session = Session(scenario, scenario.network(home.networks), task.session, scratch_root=home.session_tmp)
    on_open(session)
    try:
        session.__enter__()
        session.prepare_episode(0, episode_seed(task.run_seed, 0), controlled=True)  # a policy drives the ego
    except BaseException:
        session.close()
        raise
    return session


def run_rollout(task: RolloutTask, session: Session | None = None) -> RolloutPart:
    """Record ``task``'s run with a sampling policy driver; returns its transitions and episode outcomes.
    ``session``: one from :func:`open_prepared` for this task (the recording closes it)."""
    torch.set_num_threads(task.threads)
    snap = task.policy
    model = model_from_state(snap.state, hidden_of(snap.state))
    driver = PolicyDriver(model, policy_version=snap.policy_version, mode="sample",
                          sample_seed=task.sample_seed, version=snap.version)
    collector = TransitionCollector(driver.value_of)
    config = RunConfig(scenario=task.scenario, driver=snap.driver_spec, seed=task.run_seed,
                       episodes=task.episodes, session=task.session, run_id=task.run_id, overwrite=task.overwrite)
    summary = Recorder(Home(task.home), config, driver, on_tick=collector.on_tick, session=session).record()
    return RolloutPart(run_id=summary.run_id, path=summary.path, **collector.arrays(),
                       episodes=[_stats(summary.run_id, e) for e in summary.episodes],
                       ticks=summary.ticks, wall_s=summary.wall_s)


def _stats(run_id: str, ep: EpisodeSummary) -> EpisodeStats:
    m = ep.metrics
    return EpisodeStats(run_id=run_id, episode=ep.episode, seed=ep.seed, outcome=m.outcome, steps=m.steps,
                        reward_sum=float(m.reward_sum), route_completion=float(m.route_completion))


def to_batch(parts: Sequence[RolloutPart]) -> Batch:
    """One [T] batch of all parts' transitions, concatenated in the given order (episodes never straddle a
    part, and each ends terminated or truncated, so GAE never flows from one episode into another)."""
    if not parts or sum(p.size for p in parts) == 0:
        raise TrainError("the rollout produced no transitions (every episode ended on its first tick)")

    def cat(name: str) -> torch.Tensor:
        return torch.from_numpy(np.concatenate([getattr(p, name) for p in parts]))

    return Batch(obs=cat("obs"), actions=cat("actions"), behaviour_logprobs=cat("logprobs"),
                 rewards=cat("rewards"), terminated=cat("terminated"), truncated=cat("truncated"),
                 values=cat("values"), next_values=cat("next_values"))
