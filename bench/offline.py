"""Offline: behaviour cloning on SUMO's driver, then PPO from the clone, beside SUMO's driver on the same seeds.

1. records ``--episodes`` urban episodes of up to ``--max-steps`` ticks of SUMO's driver (``sumo``: Krauss; run
   seed 11, not an evaluation seed) and indexes them;
2. builds the dataset of its **successful** episodes (``drivelog dataset build --where "driver = 'sumo' AND
   scenario = 'urban' AND success"``; every episode in ``--quick``; actions inferred by the documented rule);
3. behaviour cloning (``train --algo bc``, ``--bc-epochs``) and a greedy evaluation on ``--eval-episodes``
   held-out episodes, and SUMO's own driver (``eval --driver sumo``, Krauss) on the same episodes: the issue's
   check is BC's success within 10 points of SUMO's;
4. PPO fine-tuning from the BC checkpoint (``train --algo ppo --init``, ``drivelog train``'s defaults: 2 envs,
   the ``skills`` actions, the ``signal`` reward, the assist curriculum) for ``--iterations`` of
   ``--episodes-per-iteration`` episodes, evaluated on the same seeds: BC+PPO against BC by Newcombe's 95%
   interval of the difference and Fisher's exact test;
5. success (Wilson 95%), red-light violations, collisions and outcomes per arm (why BC misses, when it does),
   and a JSON last line.

    python bench/offline.py                    # 100 sumo episodes, 100 held-out, 20 PPO iterations (hours)
    python bench/offline.py --episodes 40 --eval-episodes 50 --iterations 10
    python bench/offline.py --quick            # CI: 3 x 150 ticks, 2 BC epochs, 2 held-out, 1 iteration of 2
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

from drivelog.store.home import Home
from drivelog.store.query import open_store
from drivelog.train.evaluation.stats import success_difference, wilson


def drivelog(*args: str) -> str:
    """Run ``drivelog ARGS`` as a subprocess; its stdout (stderr passes through)."""
    out = subprocess.run([sys.executable, "-m", "drivelog", *args], stdout=subprocess.PIPE, text=True)
    if out.returncode != 0:
        raise SystemExit(f"drivelog {' '.join(args)} failed with exit code {out.returncode}")
    return out.stdout


def arm(home: Home, eval_id: str) -> dict[str, Any]:
    """Success (Wilson 95%), outcomes and red-light violations of one evaluation, by SQL over the store."""
    with open_store(home) as store:
        rows = store.sql("SELECT outcome, success, red_light_violations, collisions FROM evaluations "
                         "WHERE eval_id = ?", [eval_id]).to_pylist()
    n, wins = len(rows), sum(bool(r["success"]) for r in rows)
    ci = wilson(wins, n)
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    return {"eval_id": eval_id, "episodes": n, "success": ci.value, "low": ci.low, "high": ci.high,
            "red_light_violations": sum(int(r["red_light_violations"]) for r in rows),
            "collisions": sum(int(r["collisions"]) > 0 for r in rows), "outcomes": dict(sorted(outcomes.items()))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--home", type=Path, default=None, help="data home (default: a temporary folder)")
    parser.add_argument("--episodes", type=int, default=100, help="sumo (Krauss) episodes recorded for the dataset")
    parser.add_argument("--max-steps", type=int, default=2000, help="ticks per recorded and evaluated episode")
    parser.add_argument("--eval-episodes", type=int, default=100, help="held-out episodes per arm")
    parser.add_argument("--bc-epochs", type=int, default=50)
    parser.add_argument("--iterations", type=int, default=20, help="PPO fine-tuning iterations")
    parser.add_argument("--episodes-per-iteration", type=int, default=16)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="CI: a tiny size; asserts nothing on success")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.max_steps, args.eval_episodes, args.bc_epochs = 3, 150, 2, 2
        args.iterations, args.episodes_per_iteration = 1, 2
    root = args.home or Path(tempfile.mkdtemp(prefix="drivelog-bench-offline-"))
    home, h = Home(root), ["--home", str(root)]
    started = time.perf_counter()
    drivelog("record", "--driver", "sumo", "--scenario", "urban", "--episodes", str(args.episodes), "--seed", "11",
             "--max-steps", str(args.max_steps), "--run-id", "bench-offline-sumo", "--quiet", "--overwrite", *h)
    drivelog("index", *h)
    where = "driver = 'sumo' AND scenario = 'urban'" + ("" if args.quick else " AND success")
    drivelog("dataset", "build", "sumo-urban", "--where", where, "--overwrite", *h)
    manifest = json.loads(drivelog("dataset", "show", "sumo-urban", *h))
    record_s = time.perf_counter() - started
    bc_run, ft_run = f"bench-bc-s{args.seed}", f"bench-bc-ppo-s{args.seed}"
    drivelog("train", "--algo", "bc", "--dataset", "sumo-urban", "--epochs", str(args.bc_epochs), "--seed",
             str(args.seed), "--run-name", bc_run, "--quiet", *h)
    bc_ckpt = root / "checkpoints" / bc_run / f"iter-{args.bc_epochs:04d}.pt"
    common = ["--episodes", str(args.eval_episodes), "--max-steps", str(args.max_steps), "--quiet", *h]
    drivelog("eval", "--driver", "sumo", "--eval-id", "bench-eval-sumo", *common)
    drivelog("eval", "--checkpoint", str(bc_ckpt), "--eval-id", "bench-eval-bc", *common)
    drivelog("train", "--algo", "ppo", "--init", str(bc_ckpt), "--iterations", str(args.iterations),
             "--episodes-per-iteration", str(args.episodes_per_iteration), "--max-steps", str(args.max_steps),
             "--seed", str(args.seed), "--run-name", ft_run, "--quiet", *h)
    ft_ckpt = root / "checkpoints" / ft_run / f"iter-{args.iterations:04d}.pt"
    drivelog("eval", "--checkpoint", str(ft_ckpt), "--eval-id", "bench-eval-bc-ppo", *common)
    arms = {name: arm(home, f"bench-eval-{name}") for name in ("sumo", "bc", "bc-ppo")}
    with open_store(home) as store:
        accuracy = store.sql("SELECT val_accuracy FROM train_iterations WHERE train_run = ? ORDER BY iteration "
                             "DESC LIMIT 1", [bc_run]).column(0).to_pylist()[0]
    accuracy = None if accuracy is None or accuracy != accuracy else accuracy  # NaN: no validation episodes
    print(f"dataset: {manifest['counts']['episodes']} sumo episodes, {manifest['counts']['transitions']} decisions, "
          f"actions {manifest['counts']['actions']}, mean inference residual "
          f"{manifest['counts']['mean_infer_error_mps2']} m/s2; BC validation accuracy {accuracy}")
    for name, a in arms.items():
        print(f"{name:<7} success {a['success']:.0%} [{a['low']:.0%}, {a['high']:.0%}] on {a['episodes']} held-out "
              f"episodes; red-light violations {a['red_light_violations']}, collisions {a['collisions']}; "
              f"outcomes {a['outcomes']}")
    gap = arms["bc"]["success"] - arms["sumo"]["success"]
    wins = {name: round(a["success"] * a["episodes"]) for name, a in arms.items()}
    lift = success_difference(wins["bc-ppo"], arms["bc-ppo"]["episodes"], wins["bc"], arms["bc"]["episodes"])
    print(f"BC - SUMO: {100 * gap:+.0f} points ({'within' if abs(gap) <= 0.10 else 'outside'} 10); BC+PPO - BC: "
          f"{100 * lift.diff.value:+.0f} points [{100 * lift.diff.low:+.0f}, {100 * lift.diff.high:+.0f}] (Newcombe "
          f"95%), Fisher exact p = {lift.p_value:.2f}")
    print(json.dumps({"bench": "offline", "quick": args.quick, "home": str(root), "record_s": round(record_s, 1),
                      "wall_s": round(time.perf_counter() - started, 1), "val_accuracy": accuracy,
                      "dataset_episodes": manifest["counts"]["episodes"], "arms": arms,
                      "bc_minus_sumo_points": round(100 * gap, 1),
                      "bc_ppo_minus_bc": {"points": round(100 * lift.diff.value, 1), "low": round(100 * lift.diff.low, 1),
                                          "high": round(100 * lift.diff.high, 1), "fisher_p": round(lift.p_value, 4)}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
