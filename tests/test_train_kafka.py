"""The Kafka actor-learner and the replay source: episode assembly, the consumed stream, replays of recordings,
and (``kafka``) real actors feeding a learner whose consumed stream replays to bit-identical weights.

The ``kafka`` tests use ``$DRIVELOG_KAFKA`` with topics of their own (``drivelog.t<random>.``), deleted after.
Actors run as subprocesses (``python -m drivelog actor``): libsumo allows one simulation per process.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from drivelog.errors import ConfigError, FormatError, TrainError
from drivelog.ingest.kafka.client import KafkaConfig
from drivelog.ingest.sim.session import SessionConfig
from drivelog.ingest.sim.shaping import OBS_DIM, REWARD_PRESETS
from drivelog.replay import open_replay
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RunFile
from drivelog.train.base.run_config import ActorConfig, SimConfig, StreamConfig, TrainConfig, train_session
from drivelog.train.core.config import PPOConfig
from drivelog.train.core.policy import ActorCritic, state_hash
from drivelog.train.sources.assembler import EpisodeBatcher, outcome_of
from drivelog.train.sources.consumed_stream import (
    BatchMark,
    ConsumedWriter,
    StreamTick,
    is_consumed,
    read_stream,
)
from drivelog.train.sources.policy_bus import (
    PolicyBoard,
    adopt_session,
    decode_weights,
    encode_weights,
    final_headers,
    policy_topic,
    session_header,
    weights_messages,
)
from drivelog.train.sources.rollout import PolicySnapshot
from drivelog.train.sources.sim import SimSource
from drivelog.train.sources.source import make_source
from drivelog.train.trainer import Trainer

from .support import run_cli
from .support.kafka import ci_kafka

torch.set_num_threads(1)
BATCH_FIELDS = ("obs", "actions", "behaviour_logprobs", "rewards", "terminated", "truncated", "values",
                "next_values")


def snapshot(version: int = 0, seed: int = 0) -> PolicySnapshot:
    state = ActorCritic(OBS_DIM, 8, 128, seed=seed).state_dict()
    return PolicySnapshot(state=state, policy_version=version, version=state_hash(state)[:12])


def ego(episode: int, step: int, *, last: int, version: int = 5, action: int = 3) -> codec.Ego:
    """Tick ``step`` of a synthetic episode that times out at ``last``; reward = step / 10."""
    done = step == last
    return codec.Ego(episode=episode, step=step, sim_time_ns=step * 50_000_000, obs=[step / 100] * OBS_DIM,
                     reward=step / 10, truncated=done, action=-1 if done else action,
                     behaviour_logprob=math.nan if done else -2.0, value=math.nan if done else step / 7,
                     policy_version=-1 if done else version, route_remaining_m=50.0)


# --- no broker ------------------------------------------------------------------------------------------------


def test_batcher_assembles_interleaved_runs_and_drops_duplicates_partial_and_stale() -> None:
    batcher = EpisodeBatcher(episodes=1, max_policy_lag=2)
    batcher.begin(snapshot(version=6))
    stream = [("a", ego(0, 0, last=3)), ("b", ego(0, 0, last=2)), ("a", ego(0, 1, last=3)),
              ("a", ego(0, 1, last=3)),                                   # redelivered: a duplicate
              ("c", ego(0, 2, last=3)), ("c", ego(0, 3, last=3)),         # joined mid-episode: partial
              ("d", ego(0, 0, last=1, version=3)), ("d", ego(0, 1, last=1)),  # lag 3 > 2: stale
              ("b", ego(0, 1, last=2)), ("e", ego(0, 0, last=1, action=-1)), ("e", ego(0, 1, last=1)),
              ("a", ego(0, 2, last=3)), ("b", ego(0, 2, last=2))]           # b ends first: the batch
    done = [batcher.add(run, tick) for run, tick in stream]
    assert done == [False] * 12 + [True]
    with pytest.raises(TrainError, match="full"):
        batcher.add("a", ego(0, 3, last=3))
    rollout = batcher.take(0.0)
    assert [(e.run_id, e.steps, e.outcome) for e in rollout.episodes] == [("b", 3, "timeout")]  # a is open
    assert rollout.run_ids == ["b"]
    stats = batcher.stats
    assert (stats.duplicates, stats.partial, stats.stale, stats.invalid, stats.used) == (1, 1, 1, 1, 1)
    assert batcher.open_episodes == 1


def test_batcher_pairs_each_step_with_the_next_reward_and_bootstraps_truncations() -> None:
    policy = snapshot(version=4, seed=1)
    batcher = EpisodeBatcher(episodes=2, max_policy_lag=0)
    batcher.begin(policy)
    ticks = [("r", ego(0, s, last=3, version=4)) for s in range(4)] + [("r", ego(1, s, last=2, version=4))
                                                                      for s in range(3)]
    assert [batcher.add(run, t) for run, t in ticks][-1] is True
    batch = batcher.take(0.0).batch
    assert batch.actions.tolist() == [3] * 5
    assert batch.rewards.tolist() == pytest.approx([0.1, 0.2, 0.3, 0.1, 0.2])
    assert batch.truncated.tolist() == [False, False, True, False, True]
    model = ActorCritic(OBS_DIM, 8, 128, seed=1)
    final = model.value(torch.full((OBS_DIM,), 0.03)).item()
    assert batch.next_values[2].item() == pytest.approx(final, abs=1e-6)
    assert batch.next_values[0].item() == pytest.approx(1 / 7)


def test_outcome_follows_the_sessions_rule() -> None:
    def final(**flags: object) -> codec.Ego:
        return codec.Ego(episode=0, step=9, sim_time_ns=0, terminated=True, **flags)  # type: ignore[arg-type]

    assert outcome_of(final(collision=True)) == "collision"
    assert outcome_of(final(red_light=True)) == "red_light"
    assert outcome_of(final(route_remaining_m=1.0)) == "success"
    assert outcome_of(final(route_remaining_m=300.0)) == "stalled"
    assert outcome_of(codec.Ego(episode=0, step=9, sim_time_ns=0, truncated=True)) == "timeout"


def test_consumed_stream_keeps_runs_order_and_batch_marks(tmp_path: Path) -> None:
    path = tmp_path / "consumed" / "t.mcap"
    ticks = [("t-a-r0", ego(0, 0, last=1)), ("t-b-r0", ego(0, 0, last=1)), ("t-b-r0", ego(0, 1, last=1)),
             ("t-a-r0", ego(0, 1, last=1))]
    with ConsumedWriter(path, train_run="t", info={"start_iteration": 0}) as writer:
        for run, tick in ticks:
            writer.ego(run, tick, codec.encode(tick), time.time_ns())
            if tick.step == 1 and run == "t-b-r0":
                writer.batch(BatchMark(0, 1, [("t-b-r0", 0)]))
    with RunFile(path) as rf:
        info = rf.run_info()
        assert is_consumed(info) and info["run_id"] == "t-consumed" and info["format_version"] == 1
        assert rf.message_counts() == {Channel.EGO: 4, Channel.EVENTS: 4}  # 3 run switches, 1 batch mark
    with open_replay(path, channels=["ego", "events"]) as replay:
        items = list(read_stream(replay, replay.run_id))
    got = [(i.run_id, i.ego.step) if isinstance(i, StreamTick) else i for i in items]
    assert got == [("t-a-r0", 0), ("t-b-r0", 0), ("t-b-r0", 1), BatchMark(0, 1, [("t-b-r0", 0)]), ("t-a-r0", 1)]


def test_replay_of_a_recorded_run_gives_the_sim_sources_batch(tmp_path: Path) -> None:
    policy = snapshot(version=2, seed=3)
    sim = SimConfig(home=tmp_path, scenario="urban", train_run="t", seed=3, session=SessionConfig(max_steps=40),
                    episodes=2)
    recorded = SimSource(sim).next_batch(policy)
    for rate in (None, 40.0):  # as fast as possible, and paced at 40 x 20 Hz
        stream = StreamConfig(home=tmp_path, train_run="r", episodes=2, replay_rate=rate)
        source = make_source(f"replay:{recorded.run_ids[0]}", sim, stream=stream)
        started = time.perf_counter()
        replayed = source.next_batch(policy)
        if rate is not None:
            assert time.perf_counter() - started >= 0.9 * (recorded.ticks - 1) / (20 * rate)
        for name in BATCH_FIELDS:
            assert torch.equal(getattr(replayed.batch, name), getattr(recorded.batch, name)), name
        assert [e.outcome for e in replayed.episodes] == [e.outcome for e in recorded.episodes]
        with pytest.raises(TrainError, match="ran out after 1 batches"):
            source.next_batch(policy)
        source.close()
    one = StreamConfig(home=tmp_path, train_run="r", episodes=1)  # one episode per batch: two batches
    spec = f"replay:{recorded.run_ids[0]}"
    whole, resumed = make_source(spec, sim, stream=one), make_source(spec, sim, stream=one, start_iteration=1)
    whole.next_batch(policy)
    expected, got = whole.next_batch(policy), resumed.next_batch(policy)  # a resumed source skips batch 0
    for name in BATCH_FIELDS:
        assert torch.equal(getattr(got.batch, name), getattr(expected.batch, name)), name
    whole.close()
    resumed.close()


def test_weights_travel_as_bytes_and_are_checked() -> None:
    model = ActorCritic(OBS_DIM, 8, 128, seed=4)
    data = encode_weights(model.state_dict())
    state = decode_weights(data, state_hash(model))
    assert state_hash(state) == state_hash(model)
    with pytest.raises(FormatError, match="hash"):
        decode_weights(data, "0" * 64)
    with pytest.raises(FormatError, match="not readable"):
        decode_weights(b"junk", state_hash(model))


def test_the_board_joins_parts_of_interleaved_learners_and_keeps_the_newest() -> None:
    old, new = snapshot(version=0, seed=1), snapshot(version=1, seed=2)
    a = weights_messages("a", new, part_bytes=50_000)
    b = weights_messages("b", old, part_bytes=50_000)
    assert len(a) > 2 and [h[-2] for h, _ in a][:2] == [("part", b"0"), ("part", b"1")]
    board = PolicyBoard()
    for (ha, va), (hb, vb) in zip(a, b, strict=True):  # two learners publishing at once
        board.take(dict(hb), vb)
        board.take(dict(ha), va)
    latest = board.current()
    assert latest is not None and (latest.train_run, latest.policy_version) == ("a", 1)
    assert state_hash(latest.state()) == state_hash(new.state)
    board.take(dict(final_headers("a")), b"")
    assert board.current() is None and board.finished == {"a"}
    only_b = PolicyBoard("b")
    for headers, value in a + b:
        only_b.take(dict(headers), value)
    assert only_b.latest is not None and only_b.latest.train_run == "b"


def test_actors_record_the_learners_episode_settings() -> None:
    """The weights carry the learner's decision interval, action set, stall rule and reward weights, and an
    actor records its episodes with them (before, an actor kept its own defaults: a learner with --reward
    legacy or --decision-ticks 5 learned from progress-rewarded episodes decided every 10 ticks)."""
    learner = TrainConfig(session=train_session(decision_ticks=5, action_set="speed", reward="legacy", idle_ticks=120))
    messages = weights_messages("a", snapshot(version=3), session=session_header(learner.session))
    board = PolicyBoard()
    for headers, value in messages:
        board.take(dict(headers), value)
    assert board.latest is not None
    actor = ActorConfig(session=SessionConfig(max_steps=300, actor_radius_m=80.0))
    got = adopt_session(actor.session, board.latest.session)
    assert (got.decision_ticks, got.action_set, got.idle_ticks) == (5, "speed", 120)
    assert got.reward == REWARD_PRESETS["legacy"] and got.reward != actor.session.reward
    assert (got.max_steps, got.actor_radius_m) == (300, 80.0)  # the actor's own
    assert adopt_session(actor.session, b"") == actor.session  # a learner from before the header
    with pytest.raises(FormatError, match="session settings"):
        adopt_session(actor.session, b'{"decision_ticks": 5}')


def test_configs_and_cli_name_the_flag_to_change(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--max-policy-lag"):
        TrainConfig(max_policy_lag=-1)
    with pytest.raises(ConfigError, match="--replay-rate"):
        TrainConfig(replay_rate=0.0)
    with pytest.raises(ConfigError, match="--actor-id"):
        ActorConfig(actor_id="bad id")
    with pytest.raises(ConfigError, match="--until-idle"):
        ActorConfig(until_idle_s=0)
    home = str(tmp_path / "cli")
    env = {k: v for k, v in os.environ.items() if k != "DRIVELOG_KAFKA"}
    for argv, flag in ((("train", "--source", "kafka"), "--kafka"), (("train", "--source", "replay:nope"), "--source"),
                       (("actor",), "--kafka"), (("train", "--replay-rate", "fast"), "--replay-rate")):
        bad = subprocess.run([sys.executable, "-m", "drivelog", *argv, "--home", home, "--quiet"], env=env,
                             capture_output=True, text=True, timeout=120, check=False)
        assert bad.returncode == 2 and flag in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert not (tmp_path / "cli" / "checkpoints").exists()


# --- with the broker ------------------------------------------------------------------------------------------


@pytest.fixture
def kafka() -> Iterator[KafkaConfig]:
    yield from ci_kafka(lambda config: [policy_topic(config)])


def start_actor(kafka: KafkaConfig, home: Path, seed: int, *extra: str) -> subprocess.Popen[str]:
    argv = [sys.executable, "-m", "drivelog", "actor", "--kafka", kafka.bootstrap, "--topic-prefix",
            kafka.topic_prefix, "--seed", str(seed), "--actor-id", f"a{seed}", "--max-steps", "60",
            "--episodes-per-run", "2", "--home", str(home), *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(actors: list[subprocess.Popen[str]], timeout_s: float = 60.0) -> list[str]:
    """Each actor's stdout once it exited by itself (it stops when its learner finishes)."""
    out = []
    for proc in actors:
        try:
            stdout, stderr = proc.communicate(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 0, stderr
        out.append(stdout)
    return out


def consumed_runs(path: Path) -> list[str]:
    with open_replay(path, channels=["ego", "events"]) as replay:
        return list(dict.fromkeys(i.run_id for i in read_stream(replay, "") if isinstance(i, StreamTick)))


@pytest.mark.kafka
def test_kafka_learner_and_a_replay_of_its_consumed_stream_end_bit_identical(tmp_path: Path,
                                                                             kafka: KafkaConfig) -> None:
    actor = start_actor(kafka, tmp_path / "actor", 11, "--no-mcap")
    config = TrainConfig(algo="lfppo", source="kafka", iterations=2, episodes_per_iteration=2, seed=5,
                         run_name="k1", idle_timeout_s=90, ppo=PPOConfig(lr=3e-4))
    try:
        live = Trainer(Home(tmp_path / "learner"), config, kafka=kafka).run()
    finally:
        (out,) = finish([actor])
    consumed = tmp_path / "learner" / "consumed" / "k1.mcap"
    assert consumed_runs(consumed)[0] == "k1+a11-r0000" and "run k1+a11-r0000: 2 episodes" in out
    assert all(run.startswith("k1+a11-r") for run in consumed_runs(consumed))
    assert [r["policy_version"] for r in live.rows] == [0, 1]
    replayed = Trainer(Home(tmp_path / "fresh"), replace(config, source=f"replay:{consumed}", run_name=None,
                                                          replay_rate=50.0)).run()
    assert replayed.state_hash == live.state_hash
    assert [r["env_steps"] for r in replayed.rows] == [r["env_steps"] for r in live.rows]
    assert [r["rollout_run_ids"] for r in replayed.rows] == [r["rollout_run_ids"] for r in live.rows]
    checkpoint = tmp_path / "fresh" / "checkpoints" / replayed.train_run / "iter-0001.pt"
    resumed = Trainer(Home(tmp_path / "fresh"), config, resume=checkpoint).run()  # the replay, resumed
    assert resumed.state_hash == live.state_hash


@pytest.mark.kafka
def test_two_actors_feed_one_cli_learner_and_the_cli_replay_matches(tmp_path: Path, kafka: KafkaConfig) -> None:
    actors = [start_actor(kafka, tmp_path / "actors", seed, "--episodes", "2") for seed in (21, 22)]
    flags = ("--iterations", "2", "--episodes-per-iteration", "2", "--seed", "3", "--lr", "3e-4", "--quiet")
    try:
        live = run_cli("train", "--source", "kafka", "--kafka", kafka.bootstrap, "--topic-prefix",
                       kafka.topic_prefix, "--run-name", "k2", "--home", str(tmp_path / "learner"),
                       "--idle-timeout", "90", *flags, timeout=180)
    finally:
        outs = finish(actors)
    assert live.returncode == 0, live.stderr
    assert all("policy versions" in out for out in outs)
    assert all(out.startswith("waiting for a learner's weights on ") and "--until-idle" in out.splitlines()[0]
               for out in outs)  # an actor that starts first says what it waits for
    runs = consumed_runs(tmp_path / "learner" / "consumed" / "k2.mcap")
    assert sorted(runs) == ["k2+a21-r0000", "k2+a22-r0000"]  # both actors, all four episodes used
    assert "episodes used 4" in live.stdout and "dropped stale 0" in live.stdout
    assert len(list((tmp_path / "actors" / "runs").glob("k2+a2*-r0000.mcap"))) == 2
    again = run_cli("train", "--source", f"replay:{tmp_path / 'learner' / 'consumed' / 'k2.mcap'}",
                    "--home", str(tmp_path / "fresh"), *flags)
    assert again.returncode == 0, again.stderr
    weights = [line for line in live.stdout.splitlines() if line.startswith("weights ")]
    assert weights and weights[0] in again.stdout.splitlines()
