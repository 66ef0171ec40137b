"""Learning: the release recipe, ``drivelog train``'s defaults for a tick budget, then held-out evaluation.

1. trains one run (``Trainer`` with the default ``TrainConfig``: 2 envs, 16 episodes per iteration, a decision
   every 10 ticks, the ``skills`` actions (stop, stop at the line, follow, target speeds) inside the ``sumo``
   guard (SUMO's safety checks bound every action), the ``signal``
   reward (``progress`` with the yellow-light warning), the assist curriculum (0.5 at the start falling to 0
   at 5% of the budget), the learning rate annealed to 0 over the budget) for ``--ticks`` env ticks (default
   1,000,000: ``drivelog train --ticks``; the same budget and seed give the same weights on any machine; an
   interrupted run resumes from its last checkpoint with ``--run-name``), with the learning curve on
   ``--curve-episodes`` fixed ``val`` episodes every 10% of the budget (``--curve-episodes``, off the clock);
2. evaluates the final checkpoint greedily on ``--eval-episodes`` held-out episodes of the ``--split`` (default
   ``val``; ``test`` is for a release's figures) of ``--scenario`` (default urban) of the training's episode
   length, and SUMO's own driver on the same episodes beside it (``drivelog eval --checkpoint`` and ``drivelog
   eval --driver sumo``, two processes at once);
3. prints the learning curve (rollout success, route completion, return, val success against training minutes
   and env ticks) and the time to the target (val success within 5 points of SUMO's on the same episodes),
   writes it as a PNG (``--png``), and a JSON last line with ``success``, ``success_low``, ``success_high``
   (Wilson 95%), ``expert_success``, ``expert_success_low``, ``wall_s``, ``ticks``, ``minutes_to_target``,
   ``ticks_to_target``.

    python bench/learn.py --seed 1 --run-name g-ppo-s1 --home H        # the release recipe, val (~20 min)
    python bench/learn.py --seed 1 --run-name rel-ppo-s1 --home H --split test --eval-episodes 1000
    python bench/learn.py --quick              # CI: 240 ticks of 2-episode iterations x 40 ticks, 2 eval episodes
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from drivelog.store.home import Home
from drivelog.train.base.run_config import TrainConfig, train_session
from drivelog.train.evaluation.curve import curve_points, time_to
from drivelog.train.evaluation.stats import wilson
from drivelog.train.trainer import Trainer


def train(home: Home, config: TrainConfig) -> tuple[Path, list[dict[str, Any]]]:
    """Train until the budget is spent (``drivelog train``'s loop); resumes ``config.run_name`` if present."""
    from drivelog.train.base.checkpoints import latest_checkpoint

    resume = None
    if config.run_name and (home.root / "checkpoints" / config.run_name).is_dir():
        resume = latest_checkpoint(home.root / "checkpoints" / config.run_name)
    trainer = Trainer(home, config, resume=resume)
    try:
        while not trainer.done():
            row = trainer.iterate()
            print(curve_line(row, sum(r["wall_s"] for r in trainer.rows)), flush=True)
    finally:
        trainer.source.close()
    return trainer.checkpoint_path(trainer.iteration), trainer.rows


def curve_line(row: dict[str, Any], wall: float) -> str:
    return (f"it {row['iteration']:4d}  ticks {row['total_ticks']:9d}  wall {wall:7.0f} s  "
            f"assist {row['assist'] or 0:.2f}  success {row['success_rate']:.2f}  "
            f"route {row['route_completion']:.2f}  return {row['return_mean']:7.2f}  "
            f"collisions {row['collision_rate']:.2f}  entropy {row['entropy']:.2f}"
            + (f"  val {row['val_success']:.2f} (SUMO {row['val_expert_success']:.2f})"
               if row.get("val_success") is not None else ""))


def evaluate_both(home: Path, checkpoint: Path, scenario: str, episodes: int, max_steps: int, split: str
                  ) -> dict[str, list[dict[str, Any]]]:
    """The checkpoint (greedy) and SUMO's driver on the same held-out episodes of ``split``, as two ``drivelog
    eval``s (an evaluation that exists is read back, not run again)."""
    common = ["--home", str(home), "--scenario", scenario, "--episodes", str(episodes), "--max-steps",
              str(max_steps), "--split", split, "--quiet"]
    ids = {"policy": f"learn-policy-{checkpoint.parent.name}-i{checkpoint.stem}-{scenario}-{split}-n{episodes}",
           "sumo": f"learn-sumo-{scenario}-{split}-n{episodes}-t{max_steps}"}
    done = {k: home / "tables" / "evaluations" / f"{v}.parquet" for k, v in ids.items()}
    if all(p.is_file() for p in done.values()):
        return {k: pq.read_table(p).to_pylist() for k, p in done.items()}
    procs = {
        "policy": subprocess.Popen([sys.executable, "-m", "drivelog", "eval", "--checkpoint", str(checkpoint),
                                    "--eval-id", ids["policy"], *common], stdout=subprocess.PIPE, text=True),
        "sumo": subprocess.Popen([sys.executable, "-m", "drivelog", "eval", "--driver", "sumo",
                                  "--eval-id", ids["sumo"], *common], stdout=subprocess.PIPE, text=True),
    }
    rows = {}
    for name, proc in procs.items():
        out, _ = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(f"learn: drivelog eval ({name}) failed with exit {proc.returncode}")
        print(f"--- {name}\n{out.strip()}")
        rows[name] = pq.read_table(home / "tables" / "evaluations" / f"{ids[name]}.parquet").to_pylist()
    return rows


def plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wall = [sum(r["wall_s"] for r in rows[: i + 1]) / 60 for i in range(len(rows))]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, label in zip(axes, ("success_rate", "route_completion", "return_mean"),
                              ("rollout success", "route completion", "episode return")):
        ax.plot(wall, [r[key] for r in rows], lw=1.4)
        ax.set_xlabel("training wall time (min)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    twin = axes[0].twinx()
    twin.plot(wall, [r["assist"] or 0 for r in rows], color="grey", ls="--", lw=1)
    twin.set_ylabel("assist probability (dashed)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ticks", type=int, default=1_000_000, help="training budget in env ticks (default 1M)")
    parser.add_argument("--curve-episodes", type=int, default=50, help="val episodes of the learning curve")
    parser.add_argument("--split", choices=("val", "test"), default="val", help="held-out split to evaluate on")
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--scenario", default="urban")
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--home", type=Path, default=None, help="data home (default: a temporary one)")
    parser.add_argument("--run-name", default=None, help="training run name (resumed when it exists)")
    parser.add_argument("--png", type=Path, default=None, help="write the learning curve here")
    parser.add_argument("--quick", action="store_true", help="CI: a tiny budget; asserts nothing on success")
    args = parser.parse_args()
    config = TrainConfig(algo=args.algo, scenario=args.scenario, seed=args.seed, ticks=args.ticks,
                         curve_episodes=args.curve_episodes, run_name=args.run_name, index_after=False)
    episodes, max_steps = args.eval_episodes, config.session.max_steps
    if args.quick:
        config = replace(config, ticks=240, episodes_per_iteration=2, curve_episodes=2, curve_every=0.5,
                         session=train_session(max_steps=40))
        episodes, max_steps = 2, 40
    with tempfile.TemporaryDirectory(prefix="drivelog-learn-") as tmp:
        root = args.home or Path(tmp)
        checkpoint, rows = train(Home(root).ensure_writable(), config)
        results = evaluate_both(root, checkpoint, args.scenario, episodes, max_steps, args.split)
        if args.png:
            plot(rows, args.png, f"{args.algo.upper()} on {args.scenario} (seed {args.seed}), drivelog train defaults")
    wall = sum(r["wall_s"] for r in rows)
    print("learning curve:")
    total = 0.0
    for row in rows:
        total += row["wall_s"]
        print("  " + curve_line(row, total))
    won = sum(bool(r["success"]) for r in results["policy"])
    interval = wilson(won, len(results["policy"]))
    expert = wilson(sum(bool(r["success"]) for r in results["sumo"]), len(results["sumo"]))
    hit = time_to(curve_points(rows))
    print("time to target (val within 5 points of SUMO): "
          + (f"{hit.minutes:.1f} min, {hit.ticks:,} ticks" if hit else "not reached"))
    print(f"held-out greedy success {interval.fmt(pct=True)} on {len(results['policy'])} {args.split} "
          f"{args.scenario} episodes; SUMO's driver {expert.fmt(pct=True)} on the same episodes")
    print(json.dumps({"bench": "learn", "quick": args.quick, "algo": args.algo, "scenario": args.scenario,
                      "seed": args.seed, "iterations": len(rows), "wall_s": round(wall, 1),
                      "ticks": rows[-1]["total_ticks"] if rows else 0, "eval_episodes": len(results["policy"]),
                      "split": args.split, "minutes_to_target": round(hit.minutes, 2) if hit else None,
                      "ticks_to_target": hit.ticks if hit else None,
                      "success": interval.value, "success_low": interval.low, "success_high": interval.high,
                      "expert_success": expert.value, "expert_success_low": expert.low,
                      "checkpoint": str(checkpoint) if args.home else None}))


if __name__ == "__main__":
    main()
