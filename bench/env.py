"""Environment speed: a bare libsumo step-only loop vs ``DriveEnv.step`` vs ``drivelog train --source sim``.

All three play the same scenario and episode seeds (those of the first training iteration with one env):
(a) step-only: load each episode's files, warm up until the ego is in the network, then ``simulationStep()``
    alone (no getters, no Python per vehicle) for as many ticks as (b) ran in that episode;
(b) DriveEnv: ``DriveEnv.step`` with uniform random actions (each holds its action ``decision_ticks`` ticks;
    every tick is captured, assembled, observed and rewarded as a recording would be); reset and warm-up not
    timed, as in (a);
(c) train: one ``Trainer`` iteration with ``--source sim --envs 1`` (policy forward passes, every tick recorded
    to MCAP, the PPO update, the checkpoint): recorded ticks / wall time of the iteration (its warm-ups,
    episode loads and the update included, which (a) and (b) leave out).
Rates are simulation ticks per second (one tick = 0.05 s of traffic). Rounds alternate (a) and (b) so other load
on the machine falls on both alike; the medians give env_over_step_ratio = rate(b) / rate(a) (target >= 0.75),
train_over_step_ratio and train_over_env_ratio. The JSON line says whether the compiled capture
(ingest/_capture.cpp) and the GIL-free step (ingest/_sumostep.cpp) ran. The last line is JSON.

    python bench/env.py            # 3 rounds x 4 urban episodes x up to 1,000 ticks, then 1 training iteration
    python bench/env.py --quick    # CI: 1 round x 2 episodes x 100 ticks, 1 short iteration (< 1 min)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from drivelog.ingest.sim.roadnet import RoadNet
from drivelog.ingest.sim.scenarios import EGO_ID, get_scenario, plan_episode
from drivelog.ingest.sim.session import sumo_args
from drivelog.ingest.sim.sumo import SumoSim
from drivelog.store.home import Home
from drivelog.train.env import DriveEnv, EnvConfig
from drivelog.train.run_config import TrainConfig, train_session
from drivelog.train.seeds import rollout_run_seed
from drivelog.train.trainer import Trainer

TARGET_RATIO = 0.75


def episode_seeds(train_seed: int, episodes: int) -> list[int]:
    """The episode seeds of the first training iteration's rollout with one env."""
    run_seed = rollout_run_seed(train_seed, 0, 0)
    return [run_seed * 1000 + k for k in range(episodes)]


def step_only(home: Home, scenario_name: str, seeds: list[int], ticks: list[int]) -> tuple[float, int]:
    """Seconds and ticks of ``simulationStep()`` alone over the episodes ``seeds``, ``ticks[k]`` ticks each."""
    scenario = get_scenario(scenario_name)
    net = scenario.network(home.networks)
    roadnet = RoadNet.load(net.path)
    elapsed, done = 0.0, 0
    with SumoSim() as sim, tempfile.TemporaryDirectory() as tmp:
        t = sim.t
        sim.load(["-n", str(net.path), "--no-step-log", "true", "--no-warnings", "true"])

        def length(a: str, b: str) -> float:
            try:
                stage = t.simulation.findRoute(a, b)
                return float(stage.length) if stage.edges else float("inf")
            except Exception:  # noqa: BLE001 - libsumo raises TraCIException for unreachable pairs
                return float("inf")

        for seed, n_ticks in zip(seeds, ticks):
            routes = Path(tmp) / f"e{seed}.rou.xml"
            routes.write_text(plan_episode(scenario, roadnet, seed, length).routes_xml)
            sim.load(sumo_args(str(net.path), str(routes), seed))
            while EGO_ID not in t.vehicle.getIDList():
                t.simulationStep()
            started = time.perf_counter()
            for _ in range(n_ticks):
                t.simulationStep()
            elapsed += time.perf_counter() - started
            done += n_ticks
    return elapsed, done


def drive_env(home: Home, scenario: str, seeds: list[int], max_steps: int, action_seed: int
              ) -> tuple[float, list[int]]:
    """Seconds in ``DriveEnv.step`` and ticks per episode, uniform random actions."""
    rng = np.random.default_rng(action_seed)
    elapsed, ticks = 0.0, []
    with DriveEnv(EnvConfig.of(scenario, max_steps=max_steps), networks_dir=home.networks) as env:
        n = int(env.action_space.n)
        for seed in seeds:
            env.reset(seed=seed)
            done, info = False, {"step": 0}
            started = time.perf_counter()
            while not done:
                _obs, _r, terminated, truncated, info = env.step(int(rng.integers(n)))
                done = terminated or truncated
            elapsed += time.perf_counter() - started
            ticks.append(int(info["step"]))
    return elapsed, ticks


def train_iteration(home: Home, scenario: str, seed: int, episodes: int, max_steps: int) -> tuple[float, int]:
    """Wall seconds and recorded ticks of one ``train --source sim --envs 1`` iteration."""
    config = TrainConfig(algo="ppo", scenario=scenario, seed=seed, iterations=1, episodes_per_iteration=episodes,
                         session=train_session(max_steps=max_steps), envs=1)
    trainer = Trainer(home, config)
    try:
        row = trainer.iterate()
    finally:
        trainer.source.close()
    return float(row["wall_s"]), int(row["ticks"])


def compiled_paths() -> tuple[bool, bool]:
    """(compiled capture, GIL-free step) as a session runs them."""
    sim = SumoSim()
    return sim.captures_compiled, sim.releases_gil


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--scenario", default="urban")
    parser.add_argument("--seed", type=int, default=0, help="training seed (its first iteration's episodes)")
    args = parser.parse_args()
    rounds, episodes, max_steps = (1, 2, 100) if args.quick else (3, 4, 1000)
    seeds = episode_seeds(args.seed, episodes)
    with tempfile.TemporaryDirectory() as root:
        home = Home(Path(root)).ensure_writable()
        drive_env(home, args.scenario, seeds[:1], 20, 0)  # build the network, warm caches
        step_rates, env_rates = [], []
        for r in range(rounds):
            te, ticks = drive_env(home, args.scenario, seeds, max_steps, r)
            ts, n = step_only(home, args.scenario, seeds, ticks)
            step_rates.append(n / ts)
            env_rates.append(sum(ticks) / te)
            print(f"round {r}: step-only {n / ts:,.0f} ticks/s ({n} in {ts:.2f} s), DriveEnv "
                  f"{sum(ticks) / te:,.0f} ticks/s ({sum(ticks)} in {te:.2f} s), ratio {(sum(ticks) / te) / (n / ts):.3f}",
                  flush=True)
        train_s, train_ticks = train_iteration(home, args.scenario, args.seed, episodes, max_steps)
        capture_compiled, step_compiled = compiled_paths()
    step_rate, env_rate = statistics.median(step_rates), statistics.median(env_rates)
    train_rate = train_ticks / train_s
    print(f"step-only {step_rate:,.0f} ticks/s, DriveEnv {env_rate:,.0f} ticks/s "
          f"(x{env_rate / step_rate:.3f}, target >= {TARGET_RATIO}), train --source sim {train_rate:,.0f} ticks/s "
          f"(x{train_rate / step_rate:.3f} of step-only, x{train_rate / env_rate:.3f} of DriveEnv)")
    print(json.dumps({
        "bench": "env", "scenario": args.scenario, "quick": args.quick, "rounds": rounds, "episodes": episodes,
        "max_steps": max_steps, "step_only_ticks_per_s": round(step_rate, 1),
        "env_ticks_per_s": round(env_rate, 1), "train_ticks_per_s": round(train_rate, 1),
        "env_over_step_ratio": round(env_rate / step_rate, 4), "target_ratio": TARGET_RATIO,
        "train_over_step_ratio": round(train_rate / step_rate, 4),
        "train_over_env_ratio": round(train_rate / env_rate, 4),
        "capture_compiled": capture_compiled, "step_compiled": step_compiled, "cpus": os.cpu_count()}))


if __name__ == "__main__":
    main()
