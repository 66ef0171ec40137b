"""Training throughput: bare env stepping vs ``drivelog train --source sim``, and LFPPO's cost over PPO.

(a) bare: one ``DriveEnv`` in this process with ``drivelog train``'s session (``skills`` actions, ``signal``
    reward) stepped with uniform random actions (no policy, no recording, no learner), the same scenario,
    episode length and number of episodes as one training iteration;
(b) train: ``Trainer`` with ``--source sim`` and ``drivelog train``'s other defaults (2 rollout envs in worker
    processes, the assist curriculum; policy forward passes, every tick recorded to MCAP, the PPO update, a
    checkpoint and the train_iterations row per iteration): environment steps / wall time;
    learner_overhead_ratio = time per step of (b) / time per step of (a);
(c) PPO and LFPPO trained with the same config, one iteration of each in turn: wall time per iteration and
    lfppo_over_ppo_ratio (target <= 1.05; the paper's LFPPO took 4.46x PPO's time), plus the update alone on one
    identical batch (lfppo_over_ppo_update_ratio).
(d) kafka: ``train --source kafka`` fed by ``drivelog actor`` processes (one SUMO each, every tick recorded to
    MCAP and published), first one actor, then two: transitions the learner trained on / wall time of its
    iterations (publish weights, consume, update, checkpoint), after a warm-up iteration per phase (the second
    phase starts once the new actor's ticks reach the learner). kafka_2_over_1_actors = the ratio; on a
    2-core machine the actors and the learner share the cores, so expect little gain there. Then the consumed
    stream is replayed at max rate into a fresh learner: replay_steps_per_s, and replay_bit_identical (its final
    weights equal the live learner's). Uses --bootstrap, else $DRIVELOG_KAFKA, else a broker of its own; when
    none can run, the keys are absent and ``kafka_not_measured`` says why.
The last line is JSON.

    python bench/train.py            # 6 iterations of each x 8 episodes x 300 ticks (a few minutes)
    python bench/train.py --quick    # CI: 1 iteration of each x 2 episodes x 100 ticks (< 60 s)
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivelog.errors import DrivelogError
from drivelog.ingest.kafka import broker
from drivelog.ingest.kafka.client import KafkaConfig, delete_topics
from drivelog.ingest.kafka.sink import topics
from drivelog.ingest.sim.session import SessionConfig
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM
from drivelog.store.home import Home
from drivelog.train.base.run_config import SimConfig, TrainConfig, train_session
from drivelog.train.base.seeds import rollout_run_seed
from drivelog.train.core.config import PPOConfig
from drivelog.train.core.policy import ActorCritic, state_hash
from drivelog.train.core.ppo import Batch, make_learner
from drivelog.train.env import DriveEnv, EnvConfig
from drivelog.train.sources.policy_bus import policy_topic
from drivelog.train.sources.rollout import PolicySnapshot
from drivelog.train.sources.sim import SimSource
from drivelog.train.trainer import Trainer

PAPER_RATIO = 3242.54 / 726.76


def bare_env(home: Home, scenario: str, seed: int, episodes: int, max_steps: int) -> tuple[float, int]:
    """Seconds and env steps of random-action stepping over the first iteration's episode seeds."""
    rng = np.random.default_rng(seed)
    steps, elapsed = 0, 0.0
    with DriveEnv(EnvConfig.of(scenario, max_steps=max_steps), networks_dir=home.networks) as env:
        env._require_session()  # SUMO starts here, outside the timings (a DriveEnv starts it at its first reset)
        run_seed = rollout_run_seed(seed, 0, 0)
        for k in range(episodes):
            started = time.perf_counter()
            env.reset(seed=run_seed * 1000 + k)
            done = False
            while not done:
                _obs, _r, terminated, truncated, _info = env.step(int(rng.integers(env.action_space.n)))
                done = terminated or truncated
                steps += 1
            elapsed += time.perf_counter() - started
    return elapsed, steps


def interleaved(home: Home, scenario: str, seed: int, iterations: int, episodes: int,
                max_steps: int) -> dict[str, list[dict[str, Any]]]:
    """PPO and LFPPO trained side by side, one iteration of each in turn (the order alternating), so that
    other load on the machine falls on both alike; every iteration's row, per algo."""
    trainers = {algo: Trainer(home, TrainConfig(algo=algo, scenario=scenario, seed=seed, iterations=iterations,
                                                episodes_per_iteration=episodes, session=train_session(max_steps=max_steps),
                                                ppo=PPOConfig(lr=3e-4)))
                for algo in ("ppo", "lfppo")}
    rows: dict[str, list[dict[str, Any]]] = {"ppo": [], "lfppo": []}
    for i in range(iterations):
        for algo in ("ppo", "lfppo") if i % 2 == 0 else ("lfppo", "ppo"):
            rows[algo].append(trainers[algo].iterate())
    for trainer in trainers.values():
        trainer.source.close()
    return rows


def update_ratio(home: Home, scenario: str, seed: int, episodes: int, max_steps: int, repeats: int) -> float:
    """Seconds of LFPPO's update over PPO's, both from the same weights on one identical batch."""
    model = ActorCritic(OBS_DIM, N_ACTIONS, 128, seed=seed)
    snap = PolicySnapshot(state=model.state_dict(), policy_version=0, version=state_hash(model)[:12])
    config = SimConfig(home=home.root, scenario=scenario, train_run="bench-batch", seed=seed,
                       session=SessionConfig(max_steps=max_steps), episodes=episodes)
    batch: Batch = SimSource(config).next_batch(snap).batch
    times: dict[str, list[float]] = {"ppo": [], "lfppo": []}
    for _ in range(repeats):
        for algo in ("ppo", "lfppo"):
            learner = make_learner(algo, copy.deepcopy(model), PPOConfig(), None, seed)
            started = time.perf_counter()
            learner.update(batch)
            times[algo].append(time.perf_counter() - started)
    return statistics.median(times["lfppo"]) / statistics.median(times["ppo"])


def start_actor(kafka: KafkaConfig, home: Path, scenario: str, seed: int, max_steps: int) -> subprocess.Popen[bytes]:
    """A ``drivelog actor`` process (MCAP and Kafka, like a real deployment), quiet."""
    return subprocess.Popen([sys.executable, "-m", "drivelog", "actor", "--kafka", kafka.bootstrap, "--topic-prefix",
                             kafka.topic_prefix, "--scenario", scenario, "--seed", str(seed), "--actor-id",
                             f"a{seed}", "--max-steps", str(max_steps), "--episodes-per-run", "2", "--quiet",
                             "--home", str(home)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def rate(rows: list[dict[str, Any]]) -> float:
    """Transitions per second of wall time over ``rows``."""
    return sum(int(r["env_steps"]) for r in rows) / sum(float(r["wall_s"]) for r in rows)


def kafka_phases(kafka: KafkaConfig, root: Path, actors_home: Path, scenario: str, seed: int, episodes: int,
                 max_steps: int, measured: int, overlap: bool) -> dict[str, Any]:
    """One learner, first fed by one actor, then by two; then a max-rate replay of what it consumed.

    ``overlap`` (quick mode) starts the second actor right after the first measured iteration, so its start-up
    (Python, torch, SUMO: seconds) overlaps the one-actor phase, which then ends when its ticks arrive.
    """
    config = TrainConfig(source="kafka", scenario=scenario, seed=seed, iterations=1000, run_name="bench-kafka",
                         episodes_per_iteration=episodes, idle_timeout_s=120, ppo=PPOConfig(lr=3e-4))
    trainer = Trainer(Home(root / "learner"), config, kafka=kafka)
    procs = [start_actor(kafka, actors_home, scenario, seed + 1, max_steps)]
    one: list[dict[str, Any]] = []
    second = f"+a{seed + 2}-"
    try:
        row = trainer.iterate()  # warm-up: the first actor's start-up
        while len(one) < measured:
            row = trainer.iterate()
            if any(second in run for run in row["rollout_run_ids"]):
                break
            one.append(row)
            if len(procs) == 1 and (overlap or len(one) == measured):
                procs.append(start_actor(kafka, actors_home, scenario, seed + 2, max_steps))
        for _ in range(20):  # warm-up of the second phase: until the second actor's ticks are in a batch
            if any(second in run for run in row["rollout_run_ids"]):
                break
            row = trainer.iterate()
        two = [trainer.iterate() for _ in range(measured)]
    finally:
        trainer.source.close()  # the learner's final mark: the actors stop after their current run
        for proc in procs:
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    stats = trainer.source.stats  # type: ignore[attr-defined]
    consumed = root / "learner" / "consumed" / "bench-kafka.mcap"
    replay_iterations = min(trainer.iteration, 2 * measured + 2)
    started = time.perf_counter()
    # the same config (so the annealed learning rate follows the same schedule), stopped after as many updates
    replay = Trainer(Home(root / "replay"), replace(config, source=f"replay:{consumed}", run_name="bench-replay"))
    try:
        for _ in range(replay_iterations):
            replay.iterate()
    finally:
        replay.source.close()
    replay_s = time.perf_counter() - started
    return {
        "kafka_1_actor_steps_per_s": round(rate(one), 1),
        "kafka_2_actors_steps_per_s": round(rate(two), 1),
        "kafka_2_over_1_actors": round(rate(two) / rate(one), 4),
        "kafka_iterations": trainer.iteration, "kafka_measured_iterations": [len(one), len(two)],
        "kafka_second_actor_overlaps_phase_1": overlap,
        "kafka_episodes_used": stats.used, "kafka_episodes_stale": stats.stale,
        "kafka_policy_lags": {str(k): v for k, v in sorted(stats.lags.items())},
        "replay_steps_per_s": round(sum(int(r["env_steps"]) for r in replay.rows) / replay_s, 1),
        "replay_bit_identical": replay.rows[-1]["state_hash"] == trainer.rows[replay_iterations - 1]["state_hash"],
    }


def kafka_bench(stack: ExitStack, bootstrap: str | None, home: Home, scenario: str, seed: int, episodes: int,
                max_steps: int, quick: bool) -> dict[str, Any]:
    """The Kafka rows, on ``bootstrap`` or a broker of our own; ``kafka_not_measured`` when none can run."""
    root = home.root / "kafka-bench"
    if bootstrap is None:
        try:
            port, controller = broker.free_port_pair(36092)
            own = broker.start(broker.BrokerConfig(data_dir=root / "kafka", port=port, controller_port=controller))
        except DrivelogError as exc:  # no java or mvn, no jars, no port: say so instead of a number
            return {"kafka_not_measured": f"no broker given and none could be started: {exc}"}
        stack.callback(broker.stop, own.config)
        bootstrap = own.bootstrap
        print(f"started a broker at {bootstrap} (ready in {own.ready_s:.1f} s)")
    kafka = KafkaConfig(bootstrap=bootstrap, topic_prefix=f"drivelog.bench{uuid.uuid4().hex[:8]}.")
    stack.callback(delete_topics, kafka, [*topics(kafka), policy_topic(kafka)])
    return kafka_phases(kafka, root, home.root, scenario, seed, episodes, max_steps, 2 if quick else 4, quick)




def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--scenario", default="urban")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--bootstrap", default=None, help="Kafka broker (default $DRIVELOG_KAFKA, else our own)")
    parser.add_argument("--no-kafka", action="store_true", help="skip the Kafka actor-learner rows")
    args = parser.parse_args()
    torch.set_num_threads(1)
    iterations, episodes, max_steps = (1, 2, 100) if args.quick else (6, 8, 300)
    with ExitStack() as stack:
        root = stack.enter_context(tempfile.TemporaryDirectory())
        home = Home(Path(root)).ensure_writable()
        bare_env(home, args.scenario, args.seed, 1, 20)  # build the network, warm caches
        bare_s, bare_steps = bare_env(home, args.scenario, args.seed, episodes, max_steps)
        rows = interleaved(home, args.scenario, args.seed, iterations, episodes, max_steps)
        update = update_ratio(home, args.scenario, args.seed, episodes, max_steps, 1 if args.quick else 5)
        if args.no_kafka:
            kafka: dict[str, Any] = {"kafka_not_measured": "--no-kafka"}
        else:
            kafka = kafka_bench(stack, args.bootstrap or os.environ.get("DRIVELOG_KAFKA"), home, args.scenario,
                                args.seed, episodes, max_steps, args.quick)
    for algo, algo_rows in rows.items():
        print(f"{algo}: " + ", ".join(f"{r['wall_s']:.2f} s ({r['env_steps']} steps)" for r in algo_rows))
    ppo_rows = rows["ppo"]
    bare_rate = bare_steps / bare_s
    train_steps = sum(int(row["env_steps"]) for row in ppo_rows)
    train_rate = train_steps / sum(float(row["wall_s"]) for row in ppo_rows)
    rollout_rate = train_steps / sum(float(row["rollout_s"]) for row in ppo_rows)
    ppo_it = statistics.median(float(r["wall_s"]) for r in ppo_rows)
    lfppo_it = statistics.median(float(r["wall_s"]) for r in rows["lfppo"])
    print(f"bare env {bare_rate:,.0f} steps/s; train --source sim {train_rate:,.0f} steps/s "
          f"(rollout alone {rollout_rate:,.0f}); learner overhead ratio {bare_rate / train_rate:.2f}")
    print(f"wall per iteration: ppo {ppo_it:.2f} s, lfppo {lfppo_it:.2f} s, ratio {lfppo_it / ppo_it:.3f} "
          f"(target <= 1.05; paper {PAPER_RATIO:.2f}); update alone {update:.3f}")
    if "kafka_not_measured" in kafka:
        print(f"kafka: not measured ({kafka['kafka_not_measured']})")
    else:
        print(f"train --source kafka: 1 actor {kafka['kafka_1_actor_steps_per_s']:,.0f} steps/s, 2 actors "
              f"{kafka['kafka_2_actors_steps_per_s']:,.0f} steps/s (x{kafka['kafka_2_over_1_actors']:.2f}); "
              f"episodes used {kafka['kafka_episodes_used']}, stale {kafka['kafka_episodes_stale']}, lags "
              f"{kafka['kafka_policy_lags']}; replay at max {kafka['replay_steps_per_s']:,.0f} steps/s, "
              f"bit-identical {kafka['replay_bit_identical']}")
    print(json.dumps({
        "bench": "train", "scenario": args.scenario, "quick": args.quick, "iterations": iterations,
        "episodes_per_iteration": episodes, "max_steps": max_steps,
        "bare_env_steps_per_s": round(bare_rate, 1), "train_steps_per_s": round(train_rate, 1),
        "train_rollout_steps_per_s": round(rollout_rate, 1),
        "learner_overhead_ratio": round(bare_rate / train_rate, 4),
        "ppo_wall_s_per_iteration": round(ppo_it, 4), "lfppo_wall_s_per_iteration": round(lfppo_it, 4),
        "lfppo_over_ppo_ratio": round(lfppo_it / ppo_it, 4), "target_lfppo_over_ppo_ratio": 1.05,
        "lfppo_over_ppo_update_ratio": round(update, 4), "paper_lfppo_over_ppo_ratio": round(PAPER_RATIO, 2),
        **kafka,
    }))


if __name__ == "__main__":
    main()
