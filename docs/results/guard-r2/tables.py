"""The tables of release r2 (the guarded skills, 1M-tick recipe) from a data home, or from the CSVs beside this file.

    python docs/results/guard-r2/tables.py --home /work/exp/home    # export the CSVs and summary.json
    python docs/results/guard-r2/tables.py                          # recompute summary.json from the CSVs

The shared columns and figures are ``docs/results/release.py``'s. On top of them, per learner (``g-ppo``,
``g-lfppo``) and split: every seed's success, their mean, worst and IQM (``scipy.stats.trim_mean`` at 25%), the
distance of each from SUMO's success on the same episodes; and PPO against LFPPO paired by seed and episode (the
episodes only one of the two completes, and the exact McNemar test on them, ``scipy.stats.binomtest``).
tests/test_results.py recomputes summary.json from the CSVs.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path
from typing import Any

from scipy import stats

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
import release  # noqa: E402  (docs/results/release.py: the tables every release shares)

SEEDS = (1, 2, 3)
LEARNERS = ("g-ppo", "g-lfppo")
RUNS = tuple(f"{learner}-s{seed}" for learner in LEARNERS for seed in SEEDS)
EVALS = {"val": 200, "test": 1000}
EVAL_IDS = tuple(f"{arm}-{split}-n{n}" for arm in (*RUNS, "sumo") for split, n in EVALS.items())


def seeds_and_pairs(summary: dict[str, Any], here: Path) -> dict[str, Any]:
    """``summary`` with ``seeds`` (per learner and split) and ``paired`` (PPO against LFPPO) added."""
    ev = summary["evaluations"]
    seeds: dict[str, Any] = {}
    for learner in LEARNERS:
        for split, n in EVALS.items():
            expert = ev.get(f"{split}/sumo/n{n}")
            got = {seed: ev[key]["success"] for seed in SEEDS if (key := f"{split}/{learner}-s{seed}/n{n}") in ev}
            if not got or expert is None:
                continue
            values = list(got.values())
            mean = sum(values) / len(values)
            seeds[f"{split}/{learner}"] = {
                "seeds": {str(k): v for k, v in got.items()}, "mean": round(mean, 4), "worst": min(values),
                "iqm": round(float(stats.trim_mean(values, 0.25)), 4), "sumo": expert["success"],
                "mean_vs_sumo_points": round(100 * (mean - expert["success"]), 1),
                "worst_vs_sumo_points": round(100 * (min(values) - expert["success"]), 1)}
    with open(here / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    outcome = {(r["eval_id"], r["episode_seed"]): int(r["success"]) for r in rows}
    paired: dict[str, Any] = {}
    for split, n in EVALS.items():
        total_b = total_c = 0
        for seed in SEEDS:
            ppo, lf = f"g-ppo-s{seed}-{split}-n{n}", f"g-lfppo-s{seed}-{split}-n{n}"
            common = sorted({e for (i, e) in outcome if i == ppo} & {e for (i, e) in outcome if i == lf})
            if not common:
                continue
            b = sum(outcome[(ppo, e)] and not outcome[(lf, e)] for e in common)  # PPO only
            c = sum(outcome[(lf, e)] and not outcome[(ppo, e)] for e in common)  # LFPPO only
            total_b, total_c = total_b + b, total_c + c
            paired[f"{split}/s{seed}"] = _mcnemar(len(common), b, c)
        if total_b + total_c:
            paired[f"{split}/pooled"] = _mcnemar(None, total_b, total_c)
    return {**summary, "seeds": seeds, "paired": paired}


def _mcnemar(episodes: int | None, ppo_only: int, lfppo_only: int) -> dict[str, Any]:
    """The exact McNemar test: under no difference each discordant episode is PPO's or LFPPO's with p = 1/2."""
    discordant = ppo_only + lfppo_only
    p = stats.binomtest(ppo_only, discordant, 0.5).pvalue if discordant else 1.0
    return {"episodes": episodes, "ppo_only": ppo_only, "lfppo_only": lfppo_only, "p_exact": round(float(p), 4)}


def summarize() -> dict[str, Any]:
    """summary.json's content, from the CSVs beside this file."""
    return seeds_and_pairs(release.summarize(HERE, RUNS), HERE)


if __name__ == "__main__":
    release.main(__doc__, HERE, RUNS, EVAL_IDS, extra=seeds_and_pairs)
