"""The learning-rate sweep of a comparison: the scores of its training runs, and the lr it chooses.

Chosen on training rollouts only (SQL over ``train_iterations``), never on held-out episodes; the comparison
(:mod:`drivelog.train.research.compare`) applies the choice, the report
(:mod:`drivelog.train.research.report`) shows the scores.
"""

from __future__ import annotations

import math

from drivelog.store.home import Home
from drivelog.train.research.compare_config import CompareConfig


def sweep_scores(home: Home, config: CompareConfig) -> dict[float, tuple[float, float]]:
    """lr -> (mean rollout success, mean rollout return) over the last quarter of the iterations, pooled over
    every arm and the sweep seeds (SQL over ``train_iterations``); NaN for runs not trained yet."""
    from drivelog.store.query import open_store

    names = [config.run_name(a, s, lr) for lr in config.lrs for a in config.online_algos
             for s in range(1, config.sweep_seeds + 1)]
    first = config.iterations - max(1, config.iterations // 4) + 1
    with open_store(home) as store:
        table = store.sql(
            "SELECT train_run, avg(success_rate) AS success, avg(return_mean) AS ret FROM train_iterations "
            "WHERE train_run IN (SELECT unnest(?)) AND iteration >= ? GROUP BY train_run", [names, first])
    per_run = {r["train_run"]: (r["success"], r["ret"]) for r in table.to_pylist()}
    scores = {}
    for lr in config.lrs:
        runs = [per_run.get(config.run_name(a, s, lr), (math.nan, math.nan)) for a in config.online_algos
                for s in range(1, config.sweep_seeds + 1)]
        n = max(len(runs), 1)
        scores[lr] = (sum(r[0] for r in runs) / n if runs else math.nan, sum(r[1] for r in runs) / n
                      if runs else math.nan)
    return scores


def choose_lr(home: Home, config: CompareConfig) -> float:
    """The sweep's choice: the lr with the best training success, then return (:func:`sweep_scores`); Table 1's
    lr when there is no sweep. Chosen on training rollouts only, never on held-out episodes."""
    if len(config.lrs) == 1:
        return config.lrs[0]
    scores = sweep_scores(home, config)
    ranked = {lr: tuple(-math.inf if math.isnan(v) else v for v in score) for lr, score in scores.items()}
    return max(config.lrs, key=lambda lr: ranked[lr])
