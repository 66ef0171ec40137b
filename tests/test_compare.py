"""Compare: config checks, the report from a hand-made store (known numbers), and a CI-sized compare end to end."""

from __future__ import annotations

import math
import re
from datetime import datetime
from pathlib import Path

import pytest

from drivelog.errors import UsageError
from drivelog.store.home import Home
from drivelog.train.base import iterations
from drivelog.train.evaluation.evaluate import write_rows
from drivelog.train.research.compare import run_compare
from drivelog.train.research.compare_config import TABLE1_LR, CompareConfig
from drivelog.train.research.report import write_report
from drivelog.train.research.sweep import choose_lr
from tests.support import run_cli

FIGURES = ("training", "ttc-distribution", "ttc-episode", "jerk-training", "success-vs-ttc")
TABLES = ("Table 2 analogue", "Table 3 analogue", "Table 4 analogue")


def test_config_names_the_flag() -> None:
    for kwargs, flag in (({"algos": ("ppo", "sac")}, "--algos"), ({"algos": ("ppo", "ppo")}, "--algos"),
                         ({"seeds": 0}, "--seeds"), ({"sweep_lr": (0.0,)}, "--sweep-lr"),
                         ({"seeds": 1, "sweep_seeds": 2}, "--sweep-seeds"), ({"seed_base": -1}, "--seed-base"),
                         ({"name": "a b"}, "--name")):
        with pytest.raises(UsageError) as err:
            CompareConfig(**kwargs)  # type: ignore[arg-type]
        assert getattr(err.value, "flag", None) == flag
    config = CompareConfig(sweep_lr=(3e-4, TABLE1_LR), name="x")
    assert config.lrs == (TABLE1_LR, 3e-4) and config.run_name("lfppo", 2, 3e-4) == "x-lr0.0003-lfppo-s2"


def _iteration_row(name: str, algo: str, seed: int, it: int, success: float) -> dict[str, object]:
    row: dict[str, object] = {k: None for k in iterations.COLUMNS}
    row.update(train_run=name, algo=algo, scenario="urban", source="sim", seed=seed, iteration=it, env_steps=100,
               total_env_steps=100 * it, episodes=4, reward_mean=-0.1, return_mean=-10.0 + it, success_rate=success,
               collision_rate=0.0, entropy=2.0 - 0.1 * it, policy_loss=-0.01, value_loss=1.0, approx_kl=0.0,
               clip_fraction=0.0, grad_norm=1.0, steps_per_s=100.0, rollout_s=1.0, update_s=0.1, wall_s=2.0,
               rollout_run_ids=[], checkpoint="", policy_version=it - 1, policy_hash="", state_hash="")
    return row


def _eval_row(eval_id: str, algo: str, seed: int, episode: int, outcome: str, min_ttc: float) -> dict[str, object]:
    return {"eval_id": eval_id, "group": "t", "run_id": f"{eval_id}-r0", "checkpoint": "c.pt", "algo": algo,
            "train_run": "", "train_seed": seed, "iteration": 2, "lr": TABLE1_LR, "scenario": "urban",
            "mode": "greedy", "max_steps": 2000, "run_seed": 1_000_000, "episode": episode,
            "seed": 1_000_000_000 + episode, "outcome": outcome, "success": outcome == "success", "steps": 500,
            "collisions": int(outcome == "collision"), "red_light_violations": 0, "emergency_brakes": episode,
            "min_ttc_s": min_ttc, "ttc_class": "collision" if outcome == "collision" else
            ("near_miss" if min_ttc <= 5 else "safe"), "mean_abs_jerk_mps3": 2.0, "p95_abs_jerk_mps3": 5.0,
            "min_abs_jerk_mps3": 0.0, "max_abs_jerk_mps3": 40.0, "mean_speed_mps": 8.0, "distance_m": 400.0,
            "route_completion": 1.0, "reward_sum": 10.0, "created_at": datetime(2026, 12, 13)}


def test_report_from_a_small_store(tmp_path: Path) -> None:
    """Hand-made train_iterations and evaluations files: the tables hold exactly their numbers."""
    home = Home(tmp_path / "home").ensure_writable()
    config = CompareConfig(algos=("ppo", "lfppo"), seeds=2, iterations=2, episodes=2, sweep_lr=(3e-4,), name="t")
    for lr, success in ((TABLE1_LR, 0.0), (3e-4, 0.5)):
        for algo in config.algos:
            for seed in (1, 2):
                name = config.run_name(algo, seed, lr)
                iterations.write_rows(home, name, [_iteration_row(name, algo, seed, i, success) for i in (1, 2)])
                outcomes = ("success", "success") if algo == "lfppo" else ("success", "collision")
                eid = config.eval_id(algo, seed, lr)
                write_rows(home, eid, [_eval_row(eid, algo, seed, k, o, 0.0 if o == "collision" else 3.0 + k * 20)
                                       for k, o in enumerate(outcomes)])
    tuned = choose_lr(home, config)
    assert tuned == 3e-4  # better rollout success pooled over both arms
    text = write_report(home, config, tuned_lr=tuned).read_text()
    assert text.count("### Table 2 analogue") == 2  # table1 and tuned
    ppo_row = next(line for line in text.splitlines() if line.startswith("| ppo | 2 | 4 |"))
    assert "50.0% [15.0, 85.0]" in ppo_row and "collision 2, success 2" in ppo_row  # Wilson(2, 4)
    lfppo_row = next(line for line in text.splitlines() if line.startswith("| lfppo | 2 | 4 |"))
    assert "100.0% [51.0, 100.0]" in lfppo_row
    assert "3e-05 (Table 1) | 0.0% |" in text and "0.0003 **chosen** | 50.0% |" in text
    assert "| lfppo | 0 (0.0% [0.0, 49.0]) | 0 (0.0% [0.0, 49.0]) | 2 (50.0% [15.0, 85.0])" in text
    # min TTC of ppo's episodes: 3, 0 (a collision) for each seed: the interval stays at or above 0
    ttc = ppo_row.split(" | ")[6]
    assert ttc == "1.50 [0.00, 3.00]" and "means over episodes or iterations mean, 95% BCa bootstrap" in text
    for tag in ("table1", "tuned"):
        for fig in FIGURES:
            assert (home.reports / "t" / f"{tag}-{fig}.png").stat().st_size > 1000


def test_ci_sized_compare_end_to_end(tmp_path: Path) -> None:
    """2 seeds x 2 iterations of every arm with tiny episodes and a two-lr sweep, through the CLI."""
    home = tmp_path / "home"
    args = ("compare", "--home", str(home), "--scenario", "urban", "--seeds", "2", "--iterations", "2",
            "--episodes", "2", "--episodes-per-iteration", "1", "--max-steps", "40", "--eval-max-steps", "40",
            "--sweep-lr", "3e-5,3e-3", "--name", "ci", "--quiet")
    done = run_cli(*args)
    assert done.returncode == 0, done.stderr
    report = Home(home).reports / "ci" / "report.md"
    assert f"report {report}" in done.stdout
    text = report.read_text()
    tuned = re.search(r"tuned lr (\S+),", done.stdout)
    assert tuned is not None
    tags = ["table1"] + (["tuned"] if not math.isclose(float(tuned.group(1)), TABLE1_LR) else [])
    for tag in tags:
        assert f"## Setting `{tag}`" in text
        for fig in FIGURES:
            png = report.parent / f"{tag}-{fig}.png"
            assert png.stat().st_size > 1000 and f"]({png.name})" in text
    for table in TABLES:
        assert text.count(table) == len(tags)
    for algo in ("ppo", "lfppo", "ppo_gauss"):
        assert re.search(rf"^\| {algo} \| 2 \| 4 \|", text, re.MULTILINE), f"{algo} missing from Table 2"
    again = run_compare(Home(home), CompareConfig(seeds=2, iterations=2, episodes=2, episodes_per_iteration=1,
                                                  max_steps=40, eval_max_steps=40, sweep_lr=(3e-5, 3e-3), name="ci"))
    assert again.trained == [] and len(again.skipped) == 6 + 3 * len(tags)  # resumable: nothing trained twice
