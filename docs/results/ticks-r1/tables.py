"""The tables of release r1 (the tick-budget recipe) from a data home, or from the CSVs kept beside this file.

    python docs/results/ticks-r1/tables.py --home /work/exp/home    # export the CSVs and summary.json
    python docs/results/ticks-r1/tables.py                          # recompute summary.json from the CSVs

``episodes.csv``: one row per evaluated episode (eval_id, split, arm, seed, outcome, success, collisions,
red_light_violations, emergency_brakes, mean_abs_jerk_mps3, steps); ``curve.csv``: every run's learning-curve
points (train_run, iteration, ticks, train_minutes, val_success, val_expert_success). ``summary.json`` is what
docs/results.md quotes; tests/test_results.py recomputes it from the CSVs.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
import release  # noqa: E402  (docs/results/release.py: the tables every release shares)

RUNS = ("rel-ppo-s1", "rel-ppo-s2", "rel-ppo-s3")


def summarize() -> dict[str, Any]:
    """summary.json's content, from the CSVs beside this file."""
    return release.summarize(HERE, RUNS)


if __name__ == "__main__":
    release.main(__doc__, HERE, RUNS)
