"""Training throughput: bare env stepping vs ``drivelog train --source sim``, and LFPPO's cost over PPO.

(a) bare: ``DriveEnv`` stepped with uniform random actions (no policy, no recording, no learner), the same
    scenario, episode length and number of episodes as one training iteration;
(b) train: ``Trainer`` with ``--source sim`` (policy forward passes, every tick recorded to MCAP, the PPO
    update, a checkpoint and the train_iterations row per iteration): environment steps / wall time;
    learner_overhead_ratio = time per step of (b) / time per step of (a);
(c) PPO and LFPPO trained with the same config, one iteration of each in turn: wall time per iteration and
    lfppo_over_ppo_ratio (target <= 1.05; the paper's LFPPO took 4.46x PPO's time), plus the update alone on one
    identical batch (lfppo_over_ppo_update_ratio).
Kafka actor-learner throughput (one and two actors) is not measured yet: its keys are absent and listed under
``not_measured``. The last line is JSON.

    python bench/train.py            # 6 iterations of each x 8 episodes x 300 ticks (a few minutes)
    python bench/train.py --quick    # CI: 1 iteration of each x 2 episodes x 100 ticks
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivelog.ingest.session import SessionConfig
from drivelog.store.home import Home
from drivelog.train.config import PPOConfig
from drivelog.train.env import DriveEnv, EnvConfig
from drivelog.train.policy import ActorCritic, state_hash
from drivelog.train.ppo import Batch, make_learner
from drivelog.train.rollout import PolicySnapshot
from drivelog.train.run_config import SimConfig, TrainConfig
from drivelog.train.seeds import rollout_run_seed
from drivelog.train.sources import SimSource
from drivelog.train.trainer import Trainer

PAPER_RATIO = 3242.54 / 726.76
NOT_MEASURED = {
    "kafka_steps_per_s_1_actor": "Kafka actor-learner not built yet",
    "kafka_steps_per_s_2_actors": "Kafka actor-learner not built yet",
}


def bare_env(home: Home, scenario: str, seed: int, episodes: int, max_steps: int) -> tuple[float, int]:
    """Seconds and env steps of random-action stepping over the first iteration's episode seeds."""
    rng = np.random.default_rng(seed)
    steps, elapsed = 0, 0.0
    with DriveEnv(EnvConfig(scenario=scenario, max_steps=max_steps), networks_dir=home.networks) as env:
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
                                                episodes_per_iteration=episodes, max_steps=max_steps,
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
    model = ActorCritic(39, 8, 128, seed=seed)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--scenario", default="urban")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    torch.set_num_threads(1)
    iterations, episodes, max_steps = (1, 2, 100) if args.quick else (6, 8, 300)
    with tempfile.TemporaryDirectory() as root:
        home = Home(Path(root)).ensure_writable()
        bare_env(home, args.scenario, args.seed, 1, 20)  # build the network, warm caches
        bare_s, bare_steps = bare_env(home, args.scenario, args.seed, episodes, max_steps)
        rows = interleaved(home, args.scenario, args.seed, iterations, episodes, max_steps)
        update = update_ratio(home, args.scenario, args.seed, episodes, max_steps, 1 if args.quick else 5)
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
    print(json.dumps({
        "bench": "train", "scenario": args.scenario, "quick": args.quick, "iterations": iterations,
        "episodes_per_iteration": episodes, "max_steps": max_steps,
        "bare_env_steps_per_s": round(bare_rate, 1), "train_steps_per_s": round(train_rate, 1),
        "train_rollout_steps_per_s": round(rollout_rate, 1),
        "learner_overhead_ratio": round(bare_rate / train_rate, 4),
        "ppo_wall_s_per_iteration": round(ppo_it, 4), "lfppo_wall_s_per_iteration": round(lfppo_it, 4),
        "lfppo_over_ppo_ratio": round(lfppo_it / ppo_it, 4), "target_lfppo_over_ppo_ratio": 1.05,
        "lfppo_over_ppo_update_ratio": round(update, 4), "paper_lfppo_over_ppo_ratio": round(PAPER_RATIO, 2),
        "not_measured": NOT_MEASURED,
    }))


if __name__ == "__main__":
    main()
