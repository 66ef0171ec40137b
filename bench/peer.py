"""Peer: ``drivelog train`` beside Stable-Baselines3 PPO on ``drivelog/Urban-v0``, same cores, same tick budget.

Arms, run one after another on the same cores (``--envs`` processes each, one SUMO per process):

- ``drivelog``: ``drivelog train --ticks B --envs E --curve-episodes N`` (every default: skills actions inside
  the sumo guard, the signal reward, the assist curriculum, lr annealed over the ticks);
- ``sb3``: ``PPO("MlpPolicy", env)`` with every SB3 default, ``env`` E copies of ``gymnasium.make(
  "drivelog/Urban-v0")`` (the same task and defaults, no curriculum) in a ``SubprocVecEnv``;
- ``sb3-ours``: SB3 PPO with drivelog's hyper-parameters (lr 3e-4 annealed over the budget, 128-sample
  minibatches, 10 epochs, clip 0.2, γ 0.99, λ 0.95, entropy 0.01, two tanh layers of 128, grad norm 1.0).

``--task r3`` runs every arm in release r3's task instead (the ``gentle`` target speeds, SUMO's lane changes, the
``smooth`` reward: ``drivelog train --action-set gentle --lane-changes sumo --reward smooth``, and the same three
settings for the SB3 arms: ``gymnasium.make("drivelog/Urban-v1")``, whose task they are); ``--task skills`` (the
default) is every default.

Each arm trains for the same env ticks (a tick is 0.05 s of simulation; an SB3 step is one decision, 10 ticks,
counted exactly from ``info["step"]``) and is evaluated every 10% of the budget, off its training clock, greedily
on the same 50 fixed ``val`` episodes (episode seeds from 1,000,500,000; drivelog's arm through its own curve
evaluation, the SB3 arms through ``DriveEnv.reset(seed=...)`` on the same seeds: the same traffic and success
rule). SUMO's driver on the same episodes sets the target: within 5 points of its success. The bench prints each
curve, each arm's time to the target (training minutes and ticks), the ratio drivelog / SB3 of those times
(issue target: <= 0.5), and a JSON last line.

    python bench/peer.py                                   # 1M ticks an arm, 3 arms
    python bench/peer.py --ticks 300000 --arms drivelog,sb3
    python bench/peer.py --task r3                         # release r3's task, 3 arms
    python bench/peer.py --quick                           # CI: 400 ticks an arm, 2 episodes of 40 ticks
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from drivelog.store.home import Home
from drivelog.train.base.seeds import SPLITS
from drivelog.train.evaluation.curve import (
    CURVE_SEED_BASE,
    TARGET_GAP,
    CurvePoint,
    curve_due,
    curve_points,
    expert_success,
    time_to,
)

ARMS = ("drivelog", "sb3", "sb3-ours")
OURS = {"learning_rate": 3e-4, "n_steps": 1024, "batch_size": 128, "n_epochs": 10, "gamma": 0.99,
        "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.01, "vf_coef": 0.5, "max_grad_norm": 1.0}
"""drivelog's PPO settings in SB3's names (``sb3-ours``); the learning rate anneals linearly over the budget."""
TASKS: dict[str, dict[str, str]] = {
    "skills": {},
    "r3": {"action_set": "gentle", "lane_changes": "sumo", "reward": "smooth"},
}
"""``--task``: the session settings every arm trains in (``SessionConfig`` fields; {}: the defaults)."""


def task_flags(task: dict[str, str]) -> list[str]:
    """``drivelog train``'s flags for a task's settings (``action_set`` -> ``--action-set``)."""
    return [flag for name, value in task.items() for flag in ("--" + name.replace("_", "-"), value)]


def curve_seeds(episodes: int) -> list[int]:
    """The episode seeds of the curve's val episodes (``drivelog.train.evaluation.curve``)."""
    run_seed = SPLITS["val"][0] + CURVE_SEED_BASE
    return [run_seed * 1000 + k for k in range(episodes)]


def run_drivelog(home: Path, ticks: int, envs: int, seed: int, episodes: int, max_steps: int,
                 task: dict[str, str]) -> dict[str, Any]:
    """``drivelog train`` in a subprocess; its curve from the ``train_iterations`` rows."""
    name = f"peer-drivelog-s{seed}-t{ticks}" + ("-" + "-".join(task.values()) if task else "")
    cmd = [sys.executable, "-m", "drivelog", "train", "--home", str(home), "--ticks", str(ticks), "--envs",
           str(envs), "--seed", str(seed), "--curve-episodes", str(episodes), "--run-name", name, "--quiet",
           *task_flags(task)]
    if max_steps != 2000:
        cmd += ["--max-steps", str(max_steps), "--episodes-per-iteration", str(max(2, envs))]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"peer: drivelog train failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    rows = pq.read_table(home / "tables" / "train_iterations" / f"{name}.parquet").to_pylist()
    return {"ticks": rows[-1]["total_ticks"], "train_minutes": sum(r["wall_s"] for r in rows) / 60,
            "points": curve_points(rows)}


def _make_env(max_steps: int, task: dict[str, str]) -> Any:
    import gymnasium as gym

    from drivelog.train import registration  # importing drivelog.train registers the ids

    # the id whose own task this is (Urban-v1: release r3's), else Urban-v0 (every default) with the settings
    env_id = next((i for i, t in registration.TASKS.items() if t == task), "drivelog/Urban-v0")
    return gym.make(env_id, max_steps=max_steps, **task)


def greedy_success(policy: Any, seeds: list[int], max_steps: int, task: dict[str, str]) -> float:
    """Share of the episodes ``seeds`` that ``policy`` (SB3, deterministic) drives to success, in a DriveEnv."""
    env = _make_env(max_steps, task)
    wins = 0
    try:
        for seed in seeds:
            obs, info = env.reset(seed=seed)
            done = False
            while not done:
                action, _ = policy.predict(obs, deterministic=True)
                obs, _, terminated, truncated, info = env.step(int(action))
                done = terminated or truncated
            wins += info["outcome"] == "success"
    finally:
        env.close()
    return wins / len(seeds)


def run_sb3(arm: str, ticks: int, envs: int, seed: int, episodes: int, max_steps: int, expert: float,
            quick: bool, task: dict[str, str]) -> dict[str, Any]:
    """One SB3 arm: learn until ``ticks`` env ticks, a curve point every 10% of them (off the clock)."""
    from functools import partial

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import SubprocVecEnv

    seeds = curve_seeds(episodes)
    vec = SubprocVecEnv([partial(_make_env, max_steps, task)] * envs, start_method="spawn")
    kwargs: dict[str, Any] = {}
    if arm == "sb3-ours":
        kwargs = {**OURS, "learning_rate": lambda left: OURS["learning_rate"] * left,
                  "policy_kwargs": {"net_arch": {"pi": [128, 128], "vf": [128, 128]}, "activation_fn": torch.nn.Tanh}}
        kwargs["n_steps"] = 16 if quick else OURS["n_steps"]
        kwargs["batch_size"] = 16 if quick else OURS["batch_size"]
    elif quick:
        kwargs = {"n_steps": 16, "batch_size": 16}
    model = PPO("MlpPolicy", vec, seed=seed, verbose=0, device="cpu", **kwargs)

    class Budget(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.ticks, self.last, self.points, self.eval_s = 0, [0] * envs, [], 0.0
            self.started = time.perf_counter()

        def _on_step(self) -> bool:
            before = self.ticks
            for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"])):
                self.ticks += int(info["step"]) - self.last[i]
                self.last[i] = 0 if done else int(info["step"])
            if curve_due(before / ticks, min(self.ticks / ticks, 1.0), 0.1):
                minutes = (time.perf_counter() - self.started - self.eval_s) / 60
                t0 = time.perf_counter()
                success = greedy_success(self.model, seeds, max_steps, task)
                self.eval_s += time.perf_counter() - t0
                self.points.append(CurvePoint(len(self.points) + 1, self.ticks, minutes, success, expert))
            return self.ticks < ticks

    budget = Budget()
    try:
        model.learn(total_timesteps=10 * ticks, callback=budget)  # the callback ends it at the tick budget
    finally:
        vec.close()
    return {"ticks": budget.ticks, "train_minutes": budget.points[-1].minutes if budget.points else 0.0,
            "points": budget.points}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ticks", type=int, default=1_000_000, help="env ticks an arm (default 1,000,000)")
    parser.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated, of {', '.join(ARMS)}")
    parser.add_argument("--envs", type=int, default=2, help="env processes an arm (default 2: the machine's cores)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--task", choices=list(TASKS), default="skills",
                        help="the session settings every arm trains in (default skills: every default; r3: release "
                             "r3's gentle target speeds, SUMO's lane changes, smooth reward)")
    parser.add_argument("--curve-episodes", type=int, default=50)
    parser.add_argument("--home", type=Path, default=None, help="data home (default: a temporary one)")
    parser.add_argument("--quick", action="store_true", help="CI: a tiny budget; asserts nothing on success")
    args = parser.parse_args()
    arms = [a for a in args.arms.split(",") if a]
    if not arms or any(a not in ARMS for a in arms) or not 1 <= args.ticks <= 10**9 or not 1 <= args.envs <= 16:
        raise SystemExit(f"peer: --arms must be of {', '.join(ARMS)}; --ticks in [1, 1e9]; --envs in [1, 16]")
    ticks, episodes, max_steps, task = args.ticks, args.curve_episodes, 2000, TASKS[args.task]
    if args.quick:
        ticks, episodes, max_steps = 400, 2, 40
    with tempfile.TemporaryDirectory(prefix="drivelog-peer-") as tmp:
        root = args.home or Path(tmp)
        home = Home(root).ensure_writable()
        expert = expert_success(home, episodes, max_steps)
        results: dict[str, dict[str, Any]] = {}
        for arm in arms:
            print(f"== {arm}: {ticks:,} ticks, {args.envs} envs, seed {args.seed}, task {args.task}", flush=True)
            if arm == "drivelog":
                results[arm] = run_drivelog(root, ticks, args.envs, args.seed, episodes, max_steps, task)
            else:
                results[arm] = run_sb3(arm, ticks, args.envs, args.seed, episodes, max_steps, expert, args.quick,
                                       task)
            for p in results[arm]["points"]:
                print(f"   {p.ticks:>10,} ticks  {p.minutes:6.1f} min  val success {p.success:.0%}")
    print(f"SUMO's driver on the same {episodes} val episodes: {expert:.0%}; target {expert - TARGET_GAP:.0%}")
    summary: dict[str, Any] = {"ticks": ticks, "envs": args.envs, "seed": args.seed, "task": args.task,
                               "episodes": episodes,
                               "expert_success": expert, "arms": {}}
    for arm, res in results.items():
        hit = time_to(res["points"])
        summary["arms"][arm] = {"ticks": res["ticks"], "train_minutes": round(res["train_minutes"], 2),
                                "final_success": res["points"][-1].success if res["points"] else None,
                                "minutes_to_target": round(hit.minutes, 2) if hit else None,
                                "ticks_to_target": hit.ticks if hit else None,
                                "curve": [[p.ticks, round(p.minutes, 2), p.success] for p in res["points"]]}
        print(f"{arm:>9}: final {summary['arms'][arm]['final_success']}, time to target "
              + (f"{hit.minutes:.1f} min ({hit.ticks:,} ticks)" if hit else "not reached"))
    ours, peers = summary["arms"].get("drivelog", {}), [summary["arms"][a] for a in ("sb3", "sb3-ours") if a in results]
    best_peer = min((p["minutes_to_target"] for p in peers if p["minutes_to_target"] is not None), default=None)
    ratio = (ours["minutes_to_target"] / best_peer if ours.get("minutes_to_target") is not None and best_peer
             else None)
    summary["ratio_time_to_target_drivelog_over_sb3"] = ratio
    print(f"time to target, drivelog / fastest SB3 arm: {ratio if ratio is not None else 'n/a (not both reached)'}")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
