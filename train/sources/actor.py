"""The Kafka actor: drive with the learner's latest weights and publish every tick for it to learn from.

Loop: wait for weights on ``<prefix>policy`` (:class:`~drivelog.train.sources.policy_bus.PolicyFollower`),
then record a run of ``episodes_per_run`` episodes through the :class:`~drivelog.ingest.recorder.Recorder`
with a :class:`~drivelog.ingest.kafka.sink.KafkaRunSink` (and, unless told otherwise, the run's MCAP file),
driven by a sampling policy driver; repeat. Before every episode the driver takes the newest version of the
same learner (:class:`FollowingDriver`), so each ego tick's ``policy_version`` and ``behaviour_logprob`` are
those of the weights that chose its action. A run belongs to one learner: its id is
``<train_run>+<actor_id>-r<k>`` (``+`` cannot occur in a train run's name, so no learner mistakes another's
actors for its own), which is how that learner recognises its actors' ticks on the shared ``drivelog.ego``
topic.

Stops (always between runs) when ``episodes`` episodes are done, when the learner it follows publishes its
``final`` mark, or after ``until_idle_s`` seconds without a new version; ``stop`` (an Event) ends it too.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from drivelog.errors import TrainError
from drivelog.ingest.kafka.client import KafkaConfig
from drivelog.ingest.kafka.sink import KafkaPublisher, KafkaRunSink, check_run_id
from drivelog.ingest.recorder import Recorder, RunConfig, RunSummary
from drivelog.ingest.sim.drivers import Decision
from drivelog.store.codec import Ego
from drivelog.store.home import Home
from drivelog.train.base.run_config import ActorConfig
from drivelog.train.base.seeds import TRAIN_RUN_SEEDS, rollout_run_seed
from drivelog.train.core.policy_driver import PolicyDriver, hidden_of, model_from_state
from drivelog.train.core.ppo import derive_seed
from drivelog.train.sources.policy_bus import PolicyFollower, PublishedPolicy, adopt_session

_SAMPLE_STREAM = 2
"""``derive_seed`` stream of the actor's action sampling (as for the sim source)."""
RUN_SEPARATOR = "+"
"""Between the train run and the actor in an actor's run ids."""


class FollowingDriver:
    """A sampling policy driver that moves to the newest weights of its learner before every episode."""

    name = "policy"
    controls = True
    session_hints: dict[str, object] = {}  # noqa: RUF012 - the actor's own session config decides

    def __init__(self, follower: PolicyFollower, policy: PublishedPolicy, sample_seed: int) -> None:
        self.follower, self.train_run, self.sample_seed = follower, policy.train_run, sample_seed
        self.versions: list[int] = []
        """Policy version of each episode driven, in order."""
        self._load(policy)

    def _load(self, policy: PublishedPolicy) -> None:
        state = policy.state()
        self.policy = policy
        self._inner = PolicyDriver(model_from_state(state, hidden_of(state)), policy_version=policy.policy_version,
                                   mode="sample", sample_seed=self.sample_seed, version=policy.version)

    @property
    def version(self) -> str:
        """The current weights' hash prefix (the run records the one it started with)."""
        return self.policy.version

    def reset(self, episode_seed: int) -> None:
        self.follower.poll(0.0)
        newest = self.follower.latest
        if (newest is not None and newest.train_run == self.train_run
                and newest.policy_version > self.policy.policy_version):
            self._load(newest)
        self.versions.append(self.policy.policy_version)
        self._inner.reset(episode_seed)

    def act(self, ego: Ego) -> Decision:
        return self._inner.act(ego)


@dataclass
class ActorResult:
    """What an actor did: its seed, runs (in order), episodes, ticks, wall time (s) and why it stopped."""

    seed: int
    train_run: str | None = None
    """The learner followed last."""
    runs: list[RunSummary] = field(default_factory=list)
    versions: list[list[int]] = field(default_factory=list)
    """Per run, the policy version of each episode."""
    wall_s: float = 0.0
    stopped: str = ""

    @property
    def episodes(self) -> int:
        return sum(len(r.episodes) for r in self.runs)

    @property
    def ticks(self) -> int:
        return sum(r.ticks for r in self.runs)


RunCallback = Callable[[RunSummary, list[int]], None]


def run_actor(home: Home, config: ActorConfig, kafka: KafkaConfig, *, stop: threading.Event | None = None,
              on_run: RunCallback | None = None) -> ActorResult:
    """Drive and publish until a stop condition (module docstring); returns what was done.

    Raises KafkaError when the cluster is unreachable or a run's messages were not all delivered.
    """
    torch.set_num_threads(config.threads)
    home.ensure_writable()
    seed = config.seed if config.seed is not None else secrets.randbelow(TRAIN_RUN_SEEDS)
    started, result = time.monotonic(), ActorResult(seed)
    stop = stop or threading.Event()
    with KafkaPublisher(kafka) as publisher, PolicyFollower(kafka, train_run=config.train_run) as follower:
        sink = KafkaRunSink(publisher)
        follower.catch_up()
        while not (stopped := _stop_reason(config, result, stop, follower)):
            policy = _wait_for_policy(follower, config, stop, result.train_run)
            if policy is None:
                idle = f"no new weights for {config.until_idle_s:g} s"
                stopped = _stop_reason(config, result, stop, follower) or idle
                break
            summary, versions = _record_run(home, config, policy, follower, sink, seed, result)
            result.train_run = policy.train_run
            result.runs.append(summary)
            result.versions.append(versions)
            if on_run is not None:
                on_run(summary, versions)
            follower.poll(0.0)
    result.stopped = stopped
    result.wall_s = time.monotonic() - started
    return result


def _stop_reason(config: ActorConfig, result: ActorResult, stop: threading.Event, follower: PolicyFollower) -> str:
    """Why the actor should stop now ("" = go on)."""
    if stop.is_set():
        return "stopped"
    if config.episodes is not None and result.episodes >= config.episodes:
        return f"{result.episodes} episodes done"
    if result.train_run is not None and result.train_run in follower.finished:
        return f"learner {result.train_run} finished"
    return ""


def _wait_for_policy(follower: PolicyFollower, config: ActorConfig, stop: threading.Event,
                     followed: str | None) -> PublishedPolicy | None:
    """The newest weights of a running learner; None on ``stop``, when the ``followed`` learner finished, or
    after ``until_idle_s`` without news."""
    while True:
        policy, idle = follower.current(), _idle(follower, config)
        if policy is not None and not idle:
            return policy
        if stop.is_set() or idle or (followed is not None and followed in follower.finished):
            return None
        follower.poll(0.5)


def _idle(follower: PolicyFollower, config: ActorConfig) -> bool:
    return config.until_idle_s is not None and time.monotonic() - follower.changed_at > config.until_idle_s


def _record_run(home: Home, config: ActorConfig, policy: PublishedPolicy, follower: PolicyFollower,
                sink: KafkaRunSink, seed: int, done: ActorResult) -> tuple[RunSummary, list[int]]:
    """Record this actor's next run for ``policy``'s learner; returns it and its episodes' policy versions."""
    index = len(done.runs)
    run_id = f"{policy.train_run}{RUN_SEPARATOR}{config.name}-r{index:04d}"
    if len(run_id) > 200:
        raise TrainError(f"run id {run_id!r} is too long: use a shorter --actor-id or training run name")
    check_run_id(run_id)
    driver = FollowingDriver(follower, policy, derive_seed(seed, _SAMPLE_STREAM))
    episodes = config.episodes_per_run
    if config.episodes is not None:
        episodes = min(episodes, config.episodes - done.episodes)
    spec = f"policy:{policy.checkpoint}" if policy.checkpoint else "policy:kafka"
    run = RunConfig(scenario=config.scenario, driver=spec, seed=rollout_run_seed(seed, index, 0),
                    episodes=episodes, session=adopt_session(config.session, policy.session), run_id=run_id)
    summary = Recorder(home, run, driver, sinks=[sink], write_mcap=config.write_mcap).record()
    return summary, list(driver.versions)
