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
default) is every default. ``--task r4`` is r3's task with release r4's recipe: drivelog's arm updates every 4
episodes (``--episodes-per-iteration 4``, r3's 16) and ``sb3-ours`` rolls out the same size, 256 decisions per env.

Each arm trains for the same env ticks (a tick is 0.05 s of simulation; an SB3 step is one decision, 10 ticks,
counted exactly from ``info["step"]``) and is evaluated every 10% of the budget (``--curve-every``), off its
training clock, greedily
on the same 50 fixed ``val`` episodes (episode seeds from 1,000,500,000; drivelog's arm through its own curve
evaluation, the SB3 arms through ``DriveEnv.reset(seed=...)`` on the same seeds: the same traffic and success
rule). SUMO's driver on the same episodes sets the target: within 5 points of its success. The bench prints each
curve, each arm's time to the target (training minutes and ticks), the ratio drivelog / SB3 of those times
(issue target: <= 0.5), and a JSON last line. With ``--seeds`` every arm runs once per seed, and the ratio is
given per seed, with its mean and worst; a seed where drivelog reached the target and no SB3 arm did within the
whole budget has no ratio, only a bound (``ratio_at_most``: drivelog's time over SB3's training minutes).

``--until-target`` stops each arm at its first curve point on the target: the figures up to it are the full run's
(a stop never changes the schedule, which runs over the whole budget), the rest of the curve is not measured.

    python bench/peer.py                                   # 1M ticks an arm, 3 arms
    python bench/peer.py --ticks 300000 --arms drivelog,sb3
    python bench/peer.py --task r3                         # release r3's task, 3 arms
    python bench/peer.py --task r4 --seeds 1,2,3 --arms drivelog,sb3-ours --until-target   # 3 seeds, to target
    python bench/peer.py --quick                           # CI: 400 ticks an arm, 2 episodes of 40 ticks
"""

from __future__ import annotations

import argparse
import json
import os
import signal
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
PEERS = ARMS[1:]
"""The SB3 arms, the peers drivelog's time to target is held against."""
OURS = {"learning_rate": 3e-4, "batch_size": 128, "n_epochs": 10, "gamma": 0.99, "gae_lambda": 0.95,
        "clip_range": 0.2, "ent_coef": 0.01, "vf_coef": 0.5, "max_grad_norm": 1.0}
"""drivelog's PPO settings in SB3's names (``sb3-ours``); the learning rate anneals linearly over the budget, and
``n_steps`` mirrors the recipe's iteration (:func:`sb3_steps`)."""
TASKS: dict[str, dict[str, str]] = {
    "skills": {},
    "r3": {"action_set": "gentle", "lane_changes": "sumo", "reward": "smooth"},
    "r4": {"action_set": "gentle", "lane_changes": "sumo", "reward": "smooth"},
}
"""``--task``: the session settings every arm trains in (``SessionConfig`` fields; {}: the defaults)."""
ITERATION: dict[str, int] = {"skills": 16, "r3": 16, "r4": 4}
"""``--task``: the episodes per iteration of its recipe (``drivelog train --episodes-per-iteration``), the size of
each update's batch; r4's recipe updates four times as often as r3's."""
DECISIONS_PER_EPISODE = 128
"""What one episode of an iteration stands for in SB3's fixed-length rollouts: 16 episodes over 2 envs are SB3's
``n_steps`` 1,024, the figure the ``sb3-ours`` arm used before recipes differed in their iteration."""


def sb3_steps(episodes_per_iteration: int, envs: int) -> int:
    """``n_steps`` (decisions per env per update) of the ``sb3-ours`` arm for a recipe's iteration size."""
    return max(16, episodes_per_iteration * DECISIONS_PER_EPISODE // envs)


def task_flags(task: dict[str, str]) -> list[str]:
    """``drivelog train``'s flags for a task's settings (``action_set`` -> ``--action-set``)."""
    return [flag for name, value in task.items() for flag in ("--" + name.replace("_", "-"), value)]


def curve_seeds(episodes: int) -> list[int]:
    """The episode seeds of the curve's val episodes (``drivelog.train.evaluation.curve``)."""
    run_seed = SPLITS["val"][0] + CURVE_SEED_BASE
    return [run_seed * 1000 + k for k in range(episodes)]


def run_drivelog(home: Path, ticks: int, envs: int, seed: int, episodes: int, max_steps: int,
                 task: dict[str, str], iteration: int = 16, until_target: bool = False,
                 every: float = 0.1) -> dict[str, Any]:
    """``drivelog train`` in a subprocess; its curve from the ``train_iterations`` rows (``until_target``: the
    process is stopped once a row's curve point is on the target)."""
    name = (f"peer-drivelog-s{seed}-t{ticks}" + ("-" + "-".join(task.values()) if task else "")
            + (f"-e{iteration}" if iteration != 16 else ""))
    cmd = [sys.executable, "-m", "drivelog", "train", "--home", str(home), "--ticks", str(ticks), "--envs",
           str(envs), "--seed", str(seed), "--curve-episodes", str(episodes), "--curve-every", str(every),
           "--run-name", name, "--quiet",
           "--overwrite", *task_flags(task)]
    if max_steps != 2000:  # --quick
        cmd += ["--max-steps", str(max_steps), "--episodes-per-iteration", str(max(2, envs))]
    else:
        cmd += ["--episodes-per-iteration", str(iteration)]
    table = home / "tables" / "train_iterations" / f"{name}.parquet"

    def rows() -> list[dict[str, Any]]:
        try:
            return pq.read_table(table).to_pylist()
        except (OSError, ValueError):  # not written yet, or being replaced
            return []

    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    stopped = False
    while proc.poll() is None:
        if until_target and time_to(curve_points(rows())) is not None:
            os.killpg(proc.pid, signal.SIGKILL)  # the run's own group: its env workers too
            stopped = True
            break
        time.sleep(1.0)
    _, err = proc.communicate()
    if proc.returncode != 0 and not stopped:
        raise SystemExit(f"peer: drivelog train failed ({proc.returncode}): {err.strip()[-400:]}")
    done = rows()
    if stopped:  # only the rows up to the first point on the target: the ones the stop was decided on
        hit = time_to(curve_points(done))
        done = [r for r in done if hit is not None and r["total_ticks"] <= hit.ticks]
    return {"ticks": done[-1]["total_ticks"], "train_minutes": sum(r["wall_s"] for r in done) / 60,
            "points": curve_points(done)}


def _make_env(max_steps: int, task: dict[str, str]) -> Any:
    import gymnasium as gym

    from drivelog.train import registration  # importing drivelog.train registers the ids

    # the id whose own task this is (Urban-v1: release r3's), else Urban-v0 (every default) with the settings
    env_id = next((i for i, t in registration.TASKS.items() if t == task), "drivelog/Urban-v0")
    return gym.make(env_id, max_steps=max_steps, **task)


def annealed_lr(lr: float, spent: int, budget: int) -> float:
    """drivelog's schedule for ``sb3-ours``: ``lr`` falling linearly to 0 over the tick ``budget``. SB3's own
    progress counts decisions against ``total_timesteps``, which the bench sets far past the budget as a cap."""
    return lr * max(0.0, 1.0 - spent / budget)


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
            quick: bool, task: dict[str, str], iteration: int = 16, until_target: bool = False,
            every: float = 0.1) -> dict[str, Any]:
    """One SB3 arm: learn until ``ticks`` env ticks, a curve point every ``every`` of them (off the clock); with
    ``until_target``, until the first point on the target."""
    from functools import partial

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import SubprocVecEnv

    seeds = curve_seeds(episodes)
    vec = SubprocVecEnv([partial(_make_env, max_steps, task)] * envs, start_method="spawn")

    class Budget(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.ticks, self.last, self.points, self.eval_s = 0, [0] * envs, [], 0.0
            self.started = time.perf_counter()

        def _on_training_start(self) -> None:
            self.started = time.perf_counter()

        def _on_step(self) -> bool:
            before = self.ticks
            for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"])):
                self.ticks += int(info["step"]) - self.last[i]
                self.last[i] = 0 if done else int(info["step"])
            if curve_due(before / ticks, min(self.ticks / ticks, 1.0), every):
                minutes = (time.perf_counter() - self.started - self.eval_s) / 60
                t0 = time.perf_counter()
                success = greedy_success(self.model, seeds, max_steps, task)
                self.eval_s += time.perf_counter() - t0
                self.points.append(CurvePoint(len(self.points) + 1, self.ticks, minutes, success, expert))
                if until_target and time_to(self.points) is not None:
                    return False
            return self.ticks < ticks

    budget = Budget()

    kwargs: dict[str, Any] = {}
    if arm == "sb3-ours":
        kwargs = {**OURS, "learning_rate": lambda _: annealed_lr(float(OURS["learning_rate"]), budget.ticks, ticks),
                  "policy_kwargs": {"net_arch": {"pi": [128, 128], "vf": [128, 128]}, "activation_fn": torch.nn.Tanh}}
        kwargs["n_steps"] = 16 if quick else sb3_steps(iteration, envs)
        kwargs["batch_size"] = 16 if quick else OURS["batch_size"]
    elif quick:
        kwargs = {"n_steps": 16, "batch_size": 16}
    model = PPO("MlpPolicy", vec, seed=seed, verbose=0, device="cpu", **kwargs)
    try:
        model.learn(total_timesteps=10 * ticks, callback=budget)  # the callback ends it at the tick budget
    finally:
        vec.close()
    return {"ticks": budget.ticks, "train_minutes": budget.points[-1].minutes if budget.points else 0.0,
            "points": budget.points}


def arm_summary(res: dict[str, Any]) -> dict[str, Any]:
    """One arm's JSON: its budget spent, last point, time to target and curve."""
    hit = time_to(res["points"])
    return {"ticks": res["ticks"], "train_minutes": round(res["train_minutes"], 2),
            "final_success": res["points"][-1].success if res["points"] else None,
            "minutes_to_target": round(hit.minutes, 2) if hit else None,
            "ticks_to_target": hit.ticks if hit else None,
            "curve": [[p.ticks, round(p.minutes, 2), p.success] for p in res["points"]]}


def ratio_to_peer(arms: dict[str, dict[str, Any]]) -> float | None:
    """drivelog's time to target over the fastest SB3 arm's, one seed (None unless both reached it)."""
    ours = arms.get("drivelog", {}).get("minutes_to_target")
    best_peer = min((arms[a]["minutes_to_target"] for a in PEERS
                     if a in arms and arms[a]["minutes_to_target"] is not None), default=None)
    return ours / best_peer if ours is not None and best_peer else None


def ratio_at_most(arms: dict[str, dict[str, Any]]) -> float | None:
    """An upper bound on drivelog's ratio where it is not known: drivelog reached the target and no SB3 arm did
    within its whole budget, so SB3's time to target is past its training minutes (None otherwise)."""
    ours = arms.get("drivelog", {}).get("minutes_to_target")
    peers = [arms[a] for a in PEERS if a in arms]
    if ours is None or not peers or any(p["minutes_to_target"] is not None for p in peers):
        return None
    return ours / min(p["train_minutes"] for p in peers)


def seed_list(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        seeds = []
    if not seeds or len(set(seeds)) != len(seeds) or any(s < 0 for s in seeds):
        raise SystemExit(f"peer: --seeds must be distinct non-negative integers, comma-separated; got {text!r}")
    return seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ticks", type=int, default=1_000_000, help="env ticks an arm (default 1,000,000)")
    parser.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated, of {', '.join(ARMS)}")
    parser.add_argument("--envs", type=int, default=2, help="env processes an arm (default 2: the machine's cores)")
    parser.add_argument("--seeds", "--seed", dest="seeds", default="1",
                        help="training seeds, comma-separated: every arm runs once per seed (default 1)")
    parser.add_argument("--task", choices=list(TASKS), default="skills",
                        help="the session settings every arm trains in (default skills: every default; r3: release "
                             "r3's gentle target speeds, SUMO's lane changes, smooth reward; r4: r3's task with "
                             "release r4's four episodes an update)")
    parser.add_argument("--curve-episodes", type=int, default=50)
    parser.add_argument("--curve-every", type=float, default=0.1,
                        help="a curve point every this share of the budget, each arm (default 0.1)")
    parser.add_argument("--until-target", action="store_true",
                        help="stop each arm at its first curve point on the target (the rest of its curve is not "
                             "measured; the schedule still runs over --ticks)")
    parser.add_argument("--home", type=Path, default=None, help="data home (default: a temporary one)")
    parser.add_argument("--quick", action="store_true", help="CI: a tiny budget; asserts nothing on success")
    args = parser.parse_args()
    arms = [a for a in args.arms.split(",") if a]
    if (not arms or any(a not in ARMS for a in arms) or not 1 <= args.ticks <= 10**9 or not 1 <= args.envs <= 16
            or not 0.01 <= args.curve_every <= 1.0):
        raise SystemExit(f"peer: --arms must be of {', '.join(ARMS)}; --ticks in [1, 1e9]; --envs in [1, 16]; "
                         "--curve-every in [0.01, 1]")
    seeds = seed_list(args.seeds)
    ticks, episodes, max_steps, task = args.ticks, args.curve_episodes, 2000, TASKS[args.task]
    iteration = ITERATION[args.task]
    if args.quick:
        ticks, episodes, max_steps = 400, 2, 40
    results: dict[int, dict[str, dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory(prefix="drivelog-peer-") as tmp:
        root = args.home or Path(tmp)
        home = Home(root).ensure_writable()
        expert = expert_success(home, episodes, max_steps)
        for seed in seeds:
            results[seed] = {}
            for arm in arms:
                print(f"== {arm}: {ticks:,} ticks, {args.envs} envs, seed {seed}, task {args.task}", flush=True)
                if arm == "drivelog":
                    res = run_drivelog(root, ticks, args.envs, seed, episodes, max_steps, task, iteration,
                                       args.until_target, args.curve_every)
                else:
                    res = run_sb3(arm, ticks, args.envs, seed, episodes, max_steps, expert, args.quick, task,
                                  iteration, args.until_target, args.curve_every)
                results[seed][arm] = res
                for p in res["points"]:
                    print(f"   {p.ticks:>10,} ticks  {p.minutes:6.1f} min  val success {p.success:.0%}", flush=True)
    print(f"SUMO's driver on the same {episodes} val episodes: {expert:.0%}; target {expert - TARGET_GAP:.0%}")
    summary: dict[str, Any] = {"ticks": ticks, "envs": args.envs, "seeds": seeds, "task": args.task,
                               "episodes": episodes, "curve_every": args.curve_every,
                               "until_target": args.until_target,
                               "expert_success": expert, "runs": {}}
    ratios: list[float | None] = []
    bounds: list[float | None] = []
    for seed, by_arm in results.items():
        run = {arm: arm_summary(res) for arm, res in by_arm.items()}
        for arm, res in run.items():
            hit = (f"{res['minutes_to_target']:.1f} min ({res['ticks_to_target']:,} ticks)"
                   if res["minutes_to_target"] is not None else "not reached")
            print(f"seed {seed} {arm:>9}: last point {res['final_success']}, time to target {hit}")
        ratio, bound = ratio_to_peer(run), ratio_at_most(run)
        ratios.append(ratio)
        bounds.append(ratio if ratio is not None else bound)
        summary["runs"][str(seed)] = {"arms": run, "ratio": ratio, "ratio_at_most": bound}
        print(f"seed {seed} time to target, drivelog / fastest SB3 arm: "
              + (f"{ratio:.3f}" if ratio is not None else f"< {bound:.3f} (no SB3 arm reached the target in its "
                 "budget)" if bound is not None else "n/a (not both reached)"))
    known = [r for r in ratios if r is not None]
    complete = len(known) == len(ratios)
    summary["ratio_mean"] = sum(known) / len(known) if complete else None
    summary["ratio_worst"] = max(known) if complete else None
    # where a seed's ratio is only bounded (SB3 never reached the target), the worst is bounded too
    summary["ratio_worst_at_most"] = max(b for b in bounds if b is not None) if all(
        b is not None for b in bounds) else None
    summary["ratio_time_to_target_drivelog_over_sb3"] = summary["ratio_worst"]  # the figure the target is held to
    if len(seeds) > 1:
        print(f"over {len(seeds)} seeds, drivelog / fastest SB3 arm: mean {summary['ratio_mean']}, "
              f"worst {summary['ratio_worst']}, worst at most {summary['ratio_worst_at_most']}")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
