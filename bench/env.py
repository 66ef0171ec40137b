"""Environment speed: a bare libsumo step-only loop vs ``DriveEnv.step`` vs ``drivelog train --source sim``.

Each round plays one training iteration's episode seeds (round r: iteration 2r + 2's, one env), one
measurement after the other, so a drift in the machine's speed falls on all of them alike:
(a) step-only: load each episode's files, warm up until the ego is in the network, then ``simulationStep()``
    alone (no getters, no Python per vehicle) for as many ticks as (b) ran in that episode, right after it in
    the same process (the same route file);
(b) DriveEnv: ``DriveEnv.step`` with ``drivelog train``'s session (``EnvConfig.of``: the ``skills`` actions, the
    ``signal`` reward) and uniform random actions (each holds its action ``decision_ticks`` = 10 ticks;
    every tick is stepped, read and rewarded, the held ones lean (only the tick rules' inputs read from
    SUMO), each decision's last tick read whole, assembled and observed); reset and warm-up not timed, as in
    (a); with ``reset`` timed too for env_with_resets (episode load and warm-up);
(c) train: one iteration of a ``Trainer`` with ``--source sim --envs 1`` (policy forward passes, every tick
    recorded to MCAP, the PPO update, the checkpoint): recorded ticks / wall time of the iteration, its episode
    loads, warm-ups and update included. Each round runs two iterations and measures the second: in training
    every iteration after the first has its session opened and first episode loaded during the update before
    it (``SimSource``), and (a)/(b) run SUMO in this process between rounds, which closes a prepared session;
    iteration 0 is not measured either (it pays torch's one-off lazy initialisation in its first update);
(c') the same episodes again through ``DriveEnv`` (reset and step timed), the actions drawn by that iteration's
    policy with the rollout's sampling seeds: the same trajectories as (c) (checked by their lengths:
    train_same_trajectories), without the recording, the update and the checkpoint;
(d) after the rounds, (c) with ``--envs 2`` (two spawned rollout processes, the episodes split between them;
    their own seeds), iterations 1 .. rounds: envs2_over_envs1_ratio, the scaling on this machine's two cores.
Rates are simulation ticks per second (one tick = 0.05 s of traffic). Medians over rounds of each round's
ratio: env_over_step_ratio = rate(b) / rate(a) (target >= 0.75) and train_over_env_ratio = rate(c) / rate(c')
(issue 14: train within 1.15x of env stepping, i.e. >= 0.87, on the same episodes and the same driving);
train_over_random_env_ratio = rate(c) / rate(b with resets) is the comparison this bench made before (a random
policy drives differently from a trained one, so traffic, and the cost of a tick, differ). The JSON line says
whether the compiled capture (ingest/_capture.cpp) and the GIL-free step (ingest/_sumostep.cpp) ran. The last
line is JSON. rollout_over_env_ratio = the rollout's rate alone (no update) / rate(c'): what recording every tick
and the rollout's bookkeeping cost; update_share_of_iteration = the update's share of each measured iteration.

    python bench/env.py            # 5 rounds x 4 urban episodes x up to 1,000 ticks (+ 6 iterations of --envs 2)
    python bench/env.py --quick    # CI: 1 round x 2 episodes x 100 ticks, short iterations (< 1 min)
    python bench/env.py --rounds 15   # more rounds: medians that a noisy machine moves less
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivelog.ingest.sim.scenarios import EGO_ID
from drivelog.ingest.sim.session import sumo_args
from drivelog.ingest.sim.sumo import SumoSim
from drivelog.store.home import Home
from drivelog.train.base.run_config import TrainConfig, train_session
from drivelog.train.base.seeds import rollout_run_seed
from drivelog.train.core.policy_driver import PolicyDriver, hidden_of, model_from_state
from drivelog.train.env import DriveEnv, EnvConfig
from drivelog.train.sources.rollout import PolicySnapshot, RolloutTask
from drivelog.train.sources.sim import SimSource
from drivelog.train.trainer import Trainer

TARGET_RATIO = 0.75
TRAIN_TARGET_RATIO = round(1 / 1.15, 3)
"""Issue 14: train within 1.15x of env stepping."""


MEASURED_ITERATION = 1
"""Iteration 0 is not timed; round r runs iteration MEASURED_ITERATION + 2r (not timed: its update prepares the next
one) and times MEASURED_ITERATION + 2r + 1."""


def episode_seeds(train_seed: int, episodes: int, iteration: int = MEASURED_ITERATION) -> list[int]:
    """The episode seeds of training iteration ``iteration``'s rollout with one env."""
    run_seed = rollout_run_seed(train_seed, iteration, 0)
    return [run_seed * 1000 + k for k in range(episodes)]


def bare_episode(t: Any, tmp: Path, net_path: Path, routes_xml: str, seed: int, n_ticks: int) -> tuple[float, float]:
    """(a) on libsumo module ``t``: load the episode, warm up until the ego is in, then ``n_ticks`` bare steps;
    returns the steps' seconds and the seconds with the load and warm-up."""
    begun = time.perf_counter()
    routes = tmp / f"e{seed}.rou.xml"
    routes.write_text(routes_xml)
    t.load(sumo_args(str(net_path), str(routes), seed))
    while EGO_ID not in t.vehicle.getIDList():
        t.simulationStep()
    started = time.perf_counter()
    for _ in range(n_ticks):
        t.simulationStep()
    ended = time.perf_counter()
    return ended - started, ended - begun


def drive_env(home: Home, scenario: str, seeds: list[int], max_steps: int, action_seed: int
              ) -> tuple[float, float, list[int], float, float]:
    """Seconds in ``DriveEnv.step``, seconds in ``reset`` plus ``step``, and ticks per episode, uniform random
    actions; after each episode, (a) on the same route file for as many ticks, in the same process (so each
    pair of measurements is a second apart): its stepping seconds and its seconds with loads, summed."""
    rng = np.random.default_rng(action_seed)
    elapsed, with_reset, ticks, bare_s, bare_load_s = 0.0, 0.0, [], 0.0, 0.0
    with DriveEnv(EnvConfig.of(scenario, max_steps=max_steps), networks_dir=home.networks) as env, \
            tempfile.TemporaryDirectory() as tmp:
        n = int(env.action_space.n)
        session = env._require_session()
        for seed in seeds:
            begun = time.perf_counter()
            env.reset(seed=seed)
            done, info = False, {"step": 0}
            started = time.perf_counter()
            while not done:
                _obs, _r, terminated, truncated, info = env.step(int(rng.integers(n)))
                done = terminated or truncated
            ended = time.perf_counter()
            elapsed += ended - started
            with_reset += ended - begun
            ticks.append(int(info["step"]))
            step_s, total_s = bare_episode(session._sim.t, Path(tmp), session.network.path,
                                           session.plan.routes_xml, seed, ticks[-1])
            bare_s += step_s
            bare_load_s += total_s
    return elapsed, with_reset, ticks, bare_s, bare_load_s


def trainer(home: Home, scenario: str, seed: int, episodes: int, max_steps: int, iterations: int, envs: int = 1
            ) -> Trainer:
    """A ``train --source sim --envs <envs>`` run of ``iterations`` iterations (close its ``source`` after)."""
    config = TrainConfig(algo="ppo", scenario=scenario, seed=seed, iterations=iterations,
                         episodes_per_iteration=episodes, session=train_session(max_steps=max_steps), envs=envs)
    return Trainer(home, config)


@dataclass
class Played:
    """What a training iteration's rollout (one env) played: its policy, session settings and episodes."""

    task: RolloutTask
    episodes: list[tuple[int, int]]
    """(episode seed, ticks after tick 0)."""


def iteration(trainer: Trainer) -> tuple[dict[str, float], Played]:
    """Wall, rollout and update seconds and recorded ticks of the trainer's next iteration (one env), and what
    its rollout played."""
    source = trainer.source
    assert isinstance(source, SimSource)
    played: list[Played] = []
    next_batch = source.next_batch

    def recording(snapshot: PolicySnapshot) -> Any:
        (task,) = source.tasks(snapshot, source.iteration)
        rollout = next_batch(snapshot)
        played.append(Played(task, [(e.seed, e.steps - 1) for e in rollout.episodes]))
        return rollout

    source.next_batch = recording  # type: ignore[method-assign]
    try:
        row = trainer.iterate()
    finally:
        source.next_batch = next_batch  # type: ignore[method-assign]
    return {k: float(row[k]) for k in ("wall_s", "rollout_s", "update_s", "ticks")}, played[0]


def iteration2(trainer: Trainer) -> dict[str, float]:
    """:func:`iteration`'s row for a trainer with several envs."""
    row = trainer.iterate()
    return {k: float(row[k]) for k in ("wall_s", "rollout_s", "update_s", "ticks")}


def policy_env(home: Home, scenario: str, played: Played) -> tuple[float, list[int]]:
    """(b'') the iteration's episodes again through ``DriveEnv`` (reset and step timed), the actions drawn by
    the rollout's own policy and sampling seeds as the recorder draws them, so the ego drives the same way:
    seconds, and ticks per episode (equal to the rollout's when the trajectories are the same)."""
    task = played.task
    snap = task.policy
    driver = PolicyDriver(model_from_state(snap.state, hidden_of(snap.state)), policy_version=snap.policy_version,
                          mode="sample", sample_seed=task.sample_seed, version=snap.version)
    elapsed, ticks = 0.0, []
    with DriveEnv(EnvConfig(scenario=scenario, session=task.session), networks_dir=home.networks) as env:
        env._require_session()  # SUMO starts here, outside the timings (a DriveEnv starts it at its first reset)
        for seed, _ in played.episodes:
            begun = time.perf_counter()
            env.reset(seed=seed)
            driver.reset(seed)
            done, info = False, {"step": 0}
            while not done:
                assert env.last_tick is not None
                _obs, _r, terminated, truncated, info = env.step(driver.act(env.last_tick.ego).action)
                done = terminated or truncated
            elapsed += time.perf_counter() - begun
            ticks.append(int(info["step"]))
    return elapsed, ticks


def compiled_paths() -> tuple[bool, bool]:
    """(compiled capture, GIL-free step) as a session runs them."""
    sim = SumoSim()
    return sim.captures_compiled, sim.releases_gil


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--scenario", default="urban")
    parser.add_argument("--seed", type=int, default=0, help="training seed (its first iteration's episodes)")
    parser.add_argument("--rounds", type=int, default=5, help="rounds (medians over them; not in --quick)")
    args = parser.parse_args()
    rounds, episodes, max_steps = (1, 2, 100) if args.quick else (max(1, args.rounds), 4, 1000)
    with tempfile.TemporaryDirectory() as root:
        home = Home(Path(root)).ensure_writable()
        drive_env(home, args.scenario, episode_seeds(args.seed, 1), 20, 0)  # build the network, warm caches
        r_step, r_env, r_reset, r_train, r_ratio, rows = [], [], [], [], [], []
        same = True
        train1 = trainer(home, args.scenario, args.seed, episodes, max_steps, MEASURED_ITERATION + 2 * rounds)
        try:
            first, _ = iteration(train1)
            print(f"train iteration 0: {first['ticks']:.0f} ticks in {first['wall_s']:.2f} s (not measured)")
            for r in range(rounds):
                measured = MEASURED_ITERATION + 2 * r + 1
                seeds = episode_seeds(args.seed, episodes, measured)
                te, tr, ticks, ts, ts_load = drive_env(home, args.scenario, seeds, max_steps, r)
                n = sum(ticks)
                train1.iterate()  # its update prepares the measured iteration's session (see (c))
                row, played = iteration(train1)
                rows.append(row)
                tp, p_ticks = policy_env(home, args.scenario, played)
                same &= p_ticks == [e[1] for e in played.episodes]
                r_step.append(n / ts)
                r_env.append(sum(ticks) / te)
                r_reset.append(sum(ticks) / tr)
                r_train.append(row["ticks"] / row["wall_s"])
                env_same = (sum(p_ticks) + len(p_ticks)) / tp  # recorded ticks: steps + 1
                r_ratio.append(r_train[-1] / env_same)
                row["rollout_over_env"] = row["ticks"] / row["rollout_s"] / env_same
                print(f"round {r}: step-only {r_step[-1]:,.0f} ticks/s ({n} in {ts:.2f} s), DriveEnv "
                      f"{r_env[-1]:,.0f} ticks/s ({sum(ticks)} in {te:.2f} s; {r_reset[-1]:,.0f} with resets), "
                      f"ratio {r_env[-1] / r_step[-1]:.3f}; train iteration {measured} "
                      f"{r_train[-1]:,.0f} ticks/s ({row['ticks']:.0f} in {row['wall_s']:.2f} s: rollout "
                      f"{row['rollout_s']:.2f} s, update {row['update_s']:.2f} s), its episodes through DriveEnv "
                      f"with its policy in {tp:.2f} s: train/env {r_ratio[-1]:.3f}", flush=True)
        finally:
            train1.source.close()
        train2 = trainer(home, args.scenario, args.seed, episodes, max_steps, MEASURED_ITERATION + rounds, envs=2)
        try:
            rows2 = [iteration2(train2) for _ in range(MEASURED_ITERATION + rounds)][MEASURED_ITERATION:]
        finally:
            train2.source.close()
        capture_compiled, step_compiled = compiled_paths()
    report(args, rounds, episodes, max_steps, r_step, r_env, r_reset, r_train, r_ratio, rows, rows2,
           capture_compiled, step_compiled, same)


def report(args: argparse.Namespace, rounds: int, episodes: int, max_steps: int, r_step: list[float],
           r_env: list[float], r_reset: list[float], r_train: list[float], r_ratio: list[float],
           rows: list[dict[str, float]], rows2: list[dict[str, float]], capture_compiled: bool,
           step_compiled: bool, same: bool) -> None:
    med = statistics.median
    step_rate, env_rate, reset_rate, train_rate = med(r_step), med(r_env), med(r_reset), med(r_train)
    env_ratio, ratio = med(e / st for e, st in zip(r_env, r_step)), med(r_ratio)
    envs2_rate = med(row["ticks"] / row["wall_s"] for row in rows2)
    measured = sorted(rows, key=lambda row: row["ticks"] / row["wall_s"])[len(rows) // 2]  # the median's
    print(f"step-only {step_rate:,.0f} ticks/s, DriveEnv {env_rate:,.0f} ticks/s: x{env_ratio:.3f} (target >= "
          f"{TARGET_RATIO}); train --source sim {train_rate:,.0f} ticks/s: x{ratio:.3f} of DriveEnv driven by the "
          f"iteration's own policy on its episodes (target >= {TRAIN_TARGET_RATIO}; the same trajectories: "
          f"{'yes' if same else 'NO'}); x{train_rate / reset_rate:.3f} of the random-action DriveEnv with resets; "
          f"medians of {rounds} rounds")
    rollout_ratio = med(row["rollout_over_env"] for row in rows)
    update_share = med(row["update_s"] / row["wall_s"] for row in rows)
    print(f"where train's time goes: its rollout alone (recording every tick included) x{rollout_ratio:.3f} of "
          f"the same episodes through DriveEnv; the PPO update {update_share:.1%} of each iteration (medians)")
    print(f"train --envs 2 (two rollout processes, same episode count, its episodes split 2 ways): "
          f"{envs2_rate:,.0f} ticks/s, x{envs2_rate / train_rate:.2f} of --envs 1")
    print(json.dumps({
        "bench": "env", "scenario": args.scenario, "quick": args.quick, "rounds": rounds, "episodes": episodes,
        "max_steps": max_steps, "step_only_ticks_per_s": round(step_rate, 1),
        "env_ticks_per_s": round(env_rate, 1), "train_ticks_per_s": round(train_rate, 1),
        "env_over_step_ratio": round(env_ratio, 4), "target_ratio": TARGET_RATIO,
        "env_round_ratios": [round(e / st, 4) for e, st in zip(r_env, r_step)],
        "train_over_step_ratio": round(train_rate / step_rate, 4),
        "env_with_resets_ticks_per_s": round(reset_rate, 1),
        "train_over_env_ratio": round(ratio, 4), "train_target_ratio": TRAIN_TARGET_RATIO,
        "train_same_trajectories": same,
        "train_round_ratios": [round(x, 4) for x in r_ratio],
        "train_over_random_env_ratio": round(train_rate / reset_rate, 4),
        "train_over_env_stepping_ratio": round(train_rate / env_rate, 4),
        "train_rollout_s": round(measured["rollout_s"], 3), "train_update_s": round(measured["update_s"], 3),
        "train_wall_s": round(measured["wall_s"], 3),
        "rollout_over_env_ratio": round(rollout_ratio, 4), "update_share_of_iteration": round(update_share, 4),
        "measured_iterations": [MEASURED_ITERATION + 2 * r + 1 for r in range(rounds)],
        "train_envs2_ticks_per_s": round(envs2_rate, 1), "envs2_over_envs1_ratio": round(envs2_rate / train_rate, 4),
        "capture_compiled": capture_compiled, "step_compiled": step_compiled, "cpus": os.cpu_count()}))


if __name__ == "__main__":
    main()
