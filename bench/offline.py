"""Offline: what SUMO's logs buy a learner (issue 31), side by side in one run on the same ``val`` episodes.

Every step runs ``drivelog`` as a user would, in one data home, and is skipped when its output is already there
(so an interrupted bench resumes, and a home made by the documented commands is read as it is). Names carry the
action-inference rule's version ``V`` (``inference.RULE_VERSION``), so a home holding an older rule's datasets
and clones is extended, never mixed up:

1. **record** SUMO's driver (Krauss) on ``--episodes`` urban training episodes (run ``bench-sumo-s5``) and the
   random driver on ``--random-episodes`` (run ``bench-random-s6``), both with the reward weights that the
   task's training rollouts carry (``signal``; ``smooth`` in ``r3``: so PPO's own rollouts may join them in one
   dataset), then ``index``;
2. **datasets**: ``sumoV-urban`` (SUMO's successful episodes, actions inferred by the documented rule) and
   ``mixrV-urban`` (those plus the random driver's episodes);
3. **label fidelity**: ``dataset check sumoV-urban``, the share of episodes the inferred actions reproduce when
   driven back through SUMO from the recording's seeds (Wilson 95%);
4. **offline learners**: BC on ``sumoV-urban`` (``--bc-epochs``) and CQL on ``mixrV-urban`` (``--cql-epochs``);
5. **greedy evaluation** on ``--eval-episodes`` ``val`` episodes: SUMO's driver, the trivial baseline
   (``action:follow``, one action held all episode; :data:`TASKS`), BC and CQL (Wilson 95%);
6. **time to target**: PPO from scratch and PPO from the BC clone (``train --init``, its logits tempered by
   ``--init-temperature``, default 1: as cloned), started together so that they share the cores alike, each
   with ``drivelog train``'s defaults (2 envs, the ``skills`` actions inside the ``sumo`` guard, the ``signal``
   reward, the assist curriculum, lr annealed over ``--ticks``; ``--task speed-sumolanes``: the ``speed``
   actions and SUMO's lane changes instead, for the datasets, the learners and the baseline alike) and its
   learning curve (``--curve-episodes`` fixed ``val`` episodes every ``--curve-every`` of the budget, off the
   training clock): the first curve point within 5 points of SUMO's success on the curve's episodes, in ticks
   and training minutes; the ratio from-logs / from-scratch (issue target: <= 1/3). The clone itself, before
   any PPO update, is evaluated on the same curve episodes: its point at 0 ticks. Where it already reaches the
   target, the logs arm's time to target is BC's own training time and no PPO (``ratio_minutes_with_clone``:
   BC's minutes plus PPO's minutes to target, over from scratch's). The logs' own cost (recording, dataset,
   BC) is printed beside it, measured by this bench when it ran the step;
7. **the three-way mix**: ``mixallV-urban`` = SUMO's successes + the random driver + the from-scratch PPO run's
   own rollouts of its last ``--rollout-share`` of iterations (actions decided, not inferred), CQL on it and its
   ``val`` evaluation beside the others.

Prints each figure and a JSON last line; per-step wall times are kept in ``<home>/bench-offline.json``.

    python bench/offline.py --home /tmp/exp/offline     # 100 + 30 episodes, val 200, 1M ticks an arm (about 1 h)
    python bench/offline.py --home /tmp/exp/speedlc --task speed-sumolanes   # the same in the speed actions
    python bench/offline.py --home /tmp/exp/r3 --task r3                     # release r3's task
    python bench/offline.py --quick                     # CI: 3 + 1 episodes of 150 ticks, tiny learners
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from drivelog.store.home import Home
from drivelog.store.query import open_store
from drivelog.train.base import iterations
from drivelog.train.evaluation import evaluate as evaluations
from drivelog.train.evaluation.curve import CURVE_SEED_BASE, TARGET_GAP, curve_points, time_to
from drivelog.train.evaluation.stats import wilson
from drivelog.train.offline.inference import RULE_VERSION

TASKS: dict[str, dict[str, Any]] = {
    "skills": {"suffix": "", "reward": "signal", "record": (), "dataset": (), "train": (),
               "baseline": ("--driver", "action:follow")},
    "speed-sumolanes": {"suffix": "-speedlc", "reward": "signal",
                        "record": ("--action-set", "speed", "--lane-changes", "sumo"),
                        "dataset": ("--action-set", "speed"),
                        "train": ("--action-set", "speed", "--lane-changes", "sumo"),
                        "baseline": ("--driver", "action:speed/v100", "--lane-changes", "sumo")},
    "r3": {"suffix": "-r3", "reward": "smooth", "record": ("--action-set", "gentle", "--lane-changes", "sumo"),
           "dataset": ("--action-set", "gentle"),
           "train": ("--action-set", "gentle", "--lane-changes", "sumo", "--reward", "smooth"),
           "baseline": ("--driver", "action:gentle/v100", "--lane-changes", "sumo")},
}
"""``--task``: the action set, lane changes and reward weights the bench's recordings, datasets, learners and
baseline act in, the flags that say so to each verb, and the suffix every name of a task other than release r2's
(``skills``) carries; ``r3`` is release r3's task (``gentle`` actions, SUMO's lane changes, the ``smooth``
reward, whose weights the recordings carry too, so that PPO's own rollouts may join them). The trivial baseline
holds one action all episode, SUMO's guard bounding it: ``follow`` (``skills``) or ``v100`` (``speed``,
``gentle``: the limit, SUMO's checks doing the rest)."""


def drivelog(*args: str) -> str:
    """Run ``drivelog ARGS`` as a subprocess; its stdout (stderr passes through)."""
    out = subprocess.run([sys.executable, "-m", "drivelog", *args], stdout=subprocess.PIPE, text=True)
    if out.returncode != 0:
        raise SystemExit(f"bench/offline: drivelog {' '.join(args)} failed with exit code {out.returncode}")
    return out.stdout


class Steps:
    """Wall seconds of the steps this bench ran, kept in the home so that a resumed bench still reports them."""

    def __init__(self, root: Path) -> None:
        self.path = root / "bench-offline.json"
        self.walls: dict[str, float] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def run(self, name: str, done: bool, *commands: tuple[str, ...]) -> None:
        if done:
            print(f"-- {name}: already in the home, skipped", flush=True)
            return
        print(f"-- {name}", flush=True)
        started = time.perf_counter()
        for command in commands:
            drivelog(*command)
        self.walls[name] = round(time.perf_counter() - started, 1)
        self.path.write_text(json.dumps(self.walls, indent=1, sort_keys=True) + "\n")


def arm(home: Home, eval_id: str) -> dict[str, Any]:
    """Success (Wilson 95%) and outcomes of one evaluation, by SQL over the store."""
    with open_store(home) as store:
        rows = store.sql("SELECT outcome, success FROM evaluations WHERE eval_id = ?", [eval_id]).to_pylist()
    n, wins = len(rows), sum(bool(r["success"]) for r in rows)
    ci = wilson(wins, n)
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    return {"eval_id": eval_id, "episodes": n, "successes": wins, "success": ci.value, "low": ci.low,
            "high": ci.high, "outcomes": dict(sorted(outcomes.items()))}


def train_rows(root: Path, name: str) -> list[dict[str, Any]]:
    path = iterations.table_path(Home(root), name)
    return pq.read_table(path).to_pylist() if path.exists() else []


def ppo_command(name: str, args: argparse.Namespace, h: list[str], init: Path | None) -> list[str]:
    """The PPO arm's command: new, resumed from its last checkpoint, or empty when it is finished."""
    rows = train_rows(Path(h[1]), name)
    if rows and int(rows[-1]["total_ticks"]) >= args.ticks:
        return []
    base = [sys.executable, "-m", "drivelog", "train", "--algo", "ppo", "--quiet", *h]
    if (Path(h[1]) / "checkpoints" / name).is_dir() and rows:
        return [*base, "--resume", name]
    command = [*base, *TASKS[args.task]["train"], "--seed", str(args.seed), "--ticks", str(args.ticks),
               "--curve-episodes", str(args.curve_episodes), "--curve-every", str(args.curve_every), "--run-name", name]
    if args.quick:
        command += ["--max-steps", str(args.max_steps), "--episodes-per-iteration", "2"]
    return ([*command, "--init", str(init), "--init-temperature", f"{args.init_temperature:g}"] if init is not None
            else command)


def curve_of(root: Path, name: str) -> dict[str, Any]:
    rows = train_rows(root, name)
    points = curve_points(rows)
    hit = time_to(points)
    before = [p for p in points if hit is None or p.ticks < hit.ticks]
    return {"run": name, "ticks": int(rows[-1]["total_ticks"]), "train_minutes": round(sum(r["wall_s"] for r in rows) / 60, 2),
            "points": [{"ticks": p.ticks, "minutes": round(p.minutes, 2), "success": p.success} for p in points],
            "expert": points[0].expert if points else None, "final_success": points[-1].success if points else None,
            "ticks_to_target": hit.ticks if hit else None, "minutes_to_target": round(hit.minutes, 2) if hit else None,
            "last_point_below": ({"ticks": before[-1].ticks, "minutes": round(before[-1].minutes, 2)} if before else None)}


def clone_time_to_target(clone: dict[str, Any], expert: float | None, logs: dict[str, Any], bc_s: float | None,
                         scratch: dict[str, Any]) -> dict[str, Any]:
    """The logs arm's time to target counting the clone's point at 0 ticks (its evaluation on the curve's
    episodes before any PPO update) and BC's training seconds: BC alone where the clone reaches the target,
    else BC plus PPO's minutes to the target; and its ratio to from scratch's minutes (None where unknown)."""
    if expert is None or bc_s is None:
        return {"minutes": None, "ratio": None, "how": "unknown: no curve or no BC time in this home"}
    at_start = clone["success"] >= expert - TARGET_GAP - 1e-12
    ppo = 0.0 if at_start else logs["minutes_to_target"]
    minutes = None if ppo is None else round(bc_s / 60 + ppo, 2)
    how = ("the clone is at the target before any PPO update: BC's time" if at_start
           else "BC's time plus PPO's minutes to the target")
    ratio = (round(minutes / scratch["minutes_to_target"], 3)
             if minutes is not None and scratch["minutes_to_target"] else None)
    return {"minutes": minutes, "ratio": ratio, "how": how}


def show_curve(label: str, curve: dict[str, Any]) -> None:
    print(f"{label}: {curve['ticks']:,} ticks, {curve['train_minutes']:.1f} training minutes")
    for p in curve["points"]:
        print(f"   {p['ticks']:>10,} ticks  {p['minutes']:6.1f} min  val success {p['success']:.0%}")


def mixall(args: argparse.Namespace, steps: Steps, home: Home, h: list[str], sources: tuple[str, str, str],
         name: str) -> dict[str, Any]:
    """Step 7: CQL on SUMO's successes + the random driver + the from-scratch run's own late rollouts; its arm."""
    sumo_where, random_run, scratch = sources
    rows = train_rows(home.root, scratch)
    first = min(int(len(rows) * (1 - args.rollout_share)), len(rows) - 1)  # at least the last iteration's
    rollouts = sorted({r for row in rows[first:] for r in (row["rollout_run_ids"] or [])})
    if not (home.root / "datasets" / name).exists():
        steps.run("index-rollouts", False, ("index", *h))
    where = f"({sumo_where}) OR run_id = '{random_run}' OR run_id IN ({', '.join(repr(r) for r in rollouts)})"
    steps.run("mixall-dataset", (home.root / "datasets" / name).exists(),
              ("dataset", "build", name, "--where", where, *TASKS[args.task]["dataset"], *h))
    run = f"cql-mixall{RULE_VERSION}{TASKS[args.task]['suffix']}-s{args.seed}"
    ckpt = home.root / "checkpoints" / run / f"iter-{args.cql_epochs:04d}.pt"
    steps.run("cql-mixall", ckpt.exists(), ("train", "--algo", "cql", "--dataset", name, "--epochs", str(args.cql_epochs),
                                          "--seed", str(args.seed), "--run-name", run, "--quiet", *h))
    eval_id = f"{run}-val-n{args.eval_episodes}"
    short = ["--max-steps", str(args.max_steps)] if args.quick else []
    steps.run("eval-cql-mixall", evaluations.table_path(home, eval_id).exists(),
              ("eval", "--checkpoint", str(ckpt), "--split", "val", "--episodes", str(args.eval_episodes),
               "--eval-id", eval_id, "--quiet", *short, *h))
    counts = json.loads(drivelog("dataset", "show", name, *h))["counts"]
    print(f"dataset {name}: {counts['episodes']} episodes ({len(rollouts)} rollout runs of {scratch}), "
          f"{counts['transitions']:,} decisions, {counts['decided']:,} of them decided")
    return arm(home, eval_id)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--home", type=Path, default=None, help="data home (default: a temporary folder)")
    parser.add_argument("--episodes", type=int, default=100, help="SUMO-driver episodes recorded for the datasets")
    parser.add_argument("--random-episodes", type=int, default=30, help="random-driver episodes in mixr-urban")
    parser.add_argument("--eval-episodes", type=int, default=200, help="val episodes per evaluated arm")
    parser.add_argument("--bc-epochs", type=int, default=50)
    parser.add_argument("--cql-epochs", type=int, default=200)
    parser.add_argument("--ticks", type=int, default=1_000_000, help="tick budget of each PPO arm")
    parser.add_argument("--curve-episodes", type=int, default=50)
    parser.add_argument("--curve-every", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=1, help="the learners' seed (BC, CQL, both PPO arms)")
    parser.add_argument("--rollout-share", type=float, default=0.2,
                        help="the last share of the from-scratch run's iterations whose rollouts join mixall")
    parser.add_argument("--init-temperature", type=float, default=1.0,
                        help="the clone's logits divided by this for PPO from the logs (1: as cloned)")
    parser.add_argument("--task", choices=list(TASKS), default="skills",
                        help="skills (release r2's task, the default), speed-sumolanes (the speed actions with "
                             "SUMO's lane changes) or r3 (release r3's task): what the datasets are labelled in "
                             "and the learners act in")
    parser.add_argument("--quick", action="store_true", help="CI: a tiny size; asserts nothing on success")
    args = parser.parse_args()
    args.max_steps = 2000
    if args.quick:
        args.episodes, args.random_episodes, args.eval_episodes, args.max_steps = 3, 1, 2, 150
        args.bc_epochs, args.cql_epochs, args.ticks, args.curve_episodes, args.curve_every = 2, 2, 600, 2, 0.5
    root = args.home or Path(tempfile.mkdtemp(prefix="drivelog-bench-offline-"))
    home, h = Home(root), ["--home", str(root)]
    steps, short = Steps(root), (["--max-steps", str(args.max_steps)] if args.quick else [])
    task, x = TASKS[args.task], TASKS[args.task]["suffix"]
    datasets, v, weights = root / "datasets", RULE_VERSION, ("--reward", task["reward"])
    sumo_ds, mixr_ds, mixall_ds = f"sumo{v}{x}-urban", f"mixr{v}{x}-urban", f"mixall{v}{x}-urban"
    sumo_run, random_run = f"bench-sumo-s5{x}", f"bench-random-s6{x}"
    recorded = all(any(root.glob(f"runs/{run}.mcap")) for run in (sumo_run, random_run))
    steps.run("record", recorded,
              ("record", "--driver", "sumo", "--scenario", "urban", "--episodes", str(args.episodes), "--seed", "5",
               "--run-id", sumo_run, *weights, *task["record"], "--quiet", *short, *h),
              ("record", "--driver", "random", "--scenario", "urban", "--episodes", str(args.random_episodes),
               "--seed", "6", "--run-id", random_run, *weights, *task["record"], "--quiet", *short, *h),
              ("index", *h))
    sumo_where = f"run_id = '{sumo_run}'" + ("" if args.quick else " AND success")
    steps.run("dataset", (datasets / sumo_ds).exists(),
              ("dataset", "build", sumo_ds, "--where", sumo_where, *task["dataset"], *h))
    steps.run("mixr-dataset", (datasets / mixr_ds).exists(),
              ("dataset", "build", mixr_ds, "--where", f"({sumo_where}) OR run_id = '{random_run}'", *task["dataset"],
               *h))
    manifest = json.loads(drivelog("dataset", "show", sumo_ds, *h))
    check_table = root / "tables" / "dataset_checks" / f"{sumo_ds}.parquet"
    steps.run("check", check_table.exists(), ("dataset", "check", sumo_ds, *h))
    checks = pq.read_table(check_table).to_pylist()
    reproduced = sum(bool(r["reproduced"]) for r in checks)
    fidelity = wilson(reproduced, len(checks))
    bc, cql = f"bc{v}{x}-s{args.seed}", f"cql-mixr{v}{x}-s{args.seed}"
    bc_ckpt = root / "checkpoints" / bc / f"iter-{args.bc_epochs:04d}.pt"
    cql_ckpt = root / "checkpoints" / cql / f"iter-{args.cql_epochs:04d}.pt"
    steps.run("bc", bc_ckpt.exists(), ("train", "--algo", "bc", "--dataset", sumo_ds, "--epochs",
                                       str(args.bc_epochs), "--seed", str(args.seed), "--run-name", bc, "--quiet", *h))
    steps.run("cql", cql_ckpt.exists(), ("train", "--algo", "cql", "--dataset", mixr_ds, "--epochs",
                                         str(args.cql_epochs), "--seed", str(args.seed), "--run-name", cql, "--quiet", *h))
    n = args.eval_episodes
    evals = {"sumo": ("--driver", "sumo"), "trivial": task["baseline"], "bc": ("--checkpoint", str(bc_ckpt)),
             "cql": ("--checkpoint", str(cql_ckpt))}
    ids = {"sumo": f"sumo-val-n{n}", "trivial": f"{'follow' if args.task == 'skills' else 'trivial' + x}-val-n{n}",
           "bc": f"{bc}-val-n{n}", "cql": f"{cql}-val-n{n}"}
    for name, driver in evals.items():
        steps.run(f"eval-{name}", evaluations.table_path(home, ids[name]).exists(),
                  ("eval", *driver, "--split", "val", "--episodes", str(n), "--eval-id", ids[name], "--quiet",
                   *short, *h))
    arms = {name: arm(home, eval_id) for name, eval_id in ids.items()}
    # the clone before any PPO, on the learning curve's own episodes: the logs arm's point at 0 ticks
    clone_curve = f"{bc}-curve-n{args.curve_episodes}"
    steps.run("eval-bc-curve", evaluations.table_path(home, clone_curve).exists(),
              ("eval", "--checkpoint", str(bc_ckpt), "--split", "val", "--seed-base", str(CURVE_SEED_BASE),
               "--episodes", str(args.curve_episodes), "--eval-id", clone_curve, "--quiet", *short, *h))
    clone_at_start = arm(home, clone_curve)
    # the two PPO arms start together: the cores are shared alike, as in release r2's runs
    logs_run = (f"bc{v}ppo{x}-s{args.seed}" if args.init_temperature == 1
                else f"bc{v}ppo{x}-t{args.init_temperature:g}-s{args.seed}")
    ppo_runs = {"scratch": (f"ppo-scratch{x}-s{args.seed}", None), "logs": (logs_run, bc_ckpt)}
    started, procs = time.perf_counter(), {}
    for label, (name, init) in ppo_runs.items():
        command = ppo_command(name, args, h, init)
        if command:
            print(f"-- ppo-{label}: {' '.join(command[2:])}", flush=True)
            procs[label] = subprocess.Popen(command)
        else:
            print(f"-- ppo-{label}: already in the home, skipped", flush=True)
    for label, proc in procs.items():
        if proc.wait() != 0:
            raise SystemExit(f"bench/offline: the ppo-{label} run failed with exit code {proc.returncode}")
    if procs:
        steps.walls["ppo-both"] = round(time.perf_counter() - started, 1)
        steps.path.write_text(json.dumps(steps.walls, indent=1, sort_keys=True) + "\n")
    curves = {label: curve_of(root, name) for label, (name, _) in ppo_runs.items()}
    arms["cql-mixall"] = mixall(args, steps, home, h, (sumo_where, random_run, ppo_runs["scratch"][0]), mixall_ds)

    counts = manifest["counts"]
    print(f"dataset {sumo_ds}: {counts['episodes']} SUMO episodes, {counts['transitions']:,} inferred decisions "
          f"(rule version {v}): {counts['actions']}")
    print(f"label fidelity {fidelity.value:.2f} [{fidelity.low:.2f}, {fidelity.high:.2f}] (Wilson 95%): "
          f"{reproduced} of {len(checks)} episodes reproduced (issue target >= 0.95)")
    for name, a in arms.items():
        share = f"{a['success'] / arms['sumo']['success']:.0%}" if arms["sumo"]["success"] else "n/a"
        print(f"{name:<8} val success {a['success']:.1%} [{a['low']:.1%}, {a['high']:.1%}] on {a['episodes']} "
              f"episodes ({share} of SUMO's); outcomes {a['outcomes']}")
    for label, curve in curves.items():
        show_curve(f"PPO from {label}", curve)
    expert = curves["scratch"]["expert"]
    if expert is not None:
        print(f"SUMO's driver on the curve's {args.curve_episodes} val episodes: {expert:.0%}; "
              f"target {expert - TARGET_GAP:.0%}; the clone before any PPO: {clone_at_start['success']:.0%} "
              f"({'at' if clone_at_start['success'] >= expert - TARGET_GAP - 1e-12 else 'below'} the target)")
    scratch, logs = curves["scratch"], curves["logs"]
    ratio = (round(logs["minutes_to_target"] / scratch["minutes_to_target"], 3)
             if scratch["minutes_to_target"] and logs["minutes_to_target"] is not None else None)
    tick_ratio = (round(logs["ticks_to_target"] / scratch["ticks_to_target"], 3)
                  if scratch["ticks_to_target"] and logs["ticks_to_target"] is not None else None)
    for label, curve in curves.items():
        print(f"time to target from {label}: {curve['minutes_to_target']} training minutes, "
              f"{curve['ticks_to_target']} ticks (last point below: {curve['last_point_below']})")
    cost = {k: steps.walls.get(k) for k in ("record", "dataset", "bc")}
    print(f"from logs / from scratch: {ratio} in minutes, {tick_ratio} in ticks (issue target <= 0.333); the logs' "
          f"own cost in seconds (this bench's runs of the steps): {cost}")
    with_clone = clone_time_to_target(clone_at_start, expert, logs, cost["bc"], scratch)
    print(f"counting the clone's point at 0 ticks and BC's own training: {with_clone['minutes']} minutes to the "
          f"target from the logs ({with_clone['how']}), {with_clone['ratio']} of from scratch's in minutes")
    kept = not (args.quick and args.home is None)  # a quick run's own temporary home goes (a failed one stays)
    if not kept:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps({"bench": "offline", "quick": args.quick, "home": str(root) if kept else None, "seed": args.seed,
                      "init_temperature": args.init_temperature, "rule_version": v,
                      "dataset_episodes": counts["episodes"], "dataset_decisions": counts["transitions"],
                      "fidelity": {"value": fidelity.value, "low": fidelity.low, "high": fidelity.high,
                                   "reproduced": reproduced, "episodes": len(checks)},
                      "arms": arms, "clone_on_curve_episodes": clone_at_start, "curves": curves, "ratio_minutes_to_target": ratio,
                      "ratio_ticks_to_target": tick_ratio, "ratio_minutes_with_clone": with_clone["ratio"],
                      "minutes_with_clone": with_clone["minutes"], "step_wall_s": steps.walls}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
