"""A release's tables from a data home, or from the per-episode CSVs kept beside its ``tables.py``.

Each release folder (``ticks-r1``, ``guard-r2``, ``gentle-r3``) holds ``episodes.csv`` (one row per evaluated episode: eval_id,
split, arm, seed, episode_seed, outcome, success, collisions, red_light_violations, emergency_brakes,
mean_abs_jerk_mps3, steps), ``curve.csv`` (every run's learning-curve points: train_run, iteration, ticks,
train_minutes, val_success, val_expert_success) and ``summary.json``, what docs/results.md quotes; its
``tables.py`` names the release's runs and calls :func:`main` (a seed sweep of PPO and LFPPO: a :class:`Sweep`),
and a test recomputes the summary from the CSVs.
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scipy import stats

from drivelog.train.evaluation.stats import wilson

EPISODE_COLUMNS = ("eval_id", "split", "arm", "seed", "episode_seed", "outcome", "success", "collisions",
                   "red_light_violations", "emergency_brakes", "mean_abs_jerk_mps3", "steps")
CURVE_COLUMNS = ("train_run", "iteration", "ticks", "train_minutes", "val_success", "val_expert_success")
TARGET_GAP = 0.05


def export(home: Path, here: Path, runs: tuple[str, ...], eval_ids: tuple[str, ...] | None = None) -> None:
    """Write episodes.csv and curve.csv from the home's evaluations and train_iterations tables (``eval_ids``:
    only these evaluations; None: every one but the curves')."""
    import pyarrow.parquet as pq

    rows = []
    for path in sorted((home / "tables" / "evaluations").glob("*.parquet")):
        for r in pq.read_table(path).to_pylist():
            if r.get("group", "").startswith("curve"):
                continue  # the curve's own evaluations (groups curve, curve:<run>) are in curve.csv
            if eval_ids is not None and r["eval_id"] not in eval_ids:
                continue
            arm = r["train_run"] or r["algo"]  # a driver (sumo, action:follow) has no train run
            rows.append({"eval_id": r["eval_id"], "split": r.get("split") or "val", "arm": arm,
                         "seed": r["train_seed"], "episode_seed": r["seed"], "outcome": r["outcome"],
                         "success": int(bool(r["success"])), "collisions": r["collisions"],
                         "red_light_violations": r["red_light_violations"],
                         "emergency_brakes": r["emergency_brakes"],
                         "mean_abs_jerk_mps3": round(float(r["mean_abs_jerk_mps3"]), 6), "steps": r["steps"]})
    with open(here / "episodes.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, EPISODE_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    points = []
    for run in runs:
        path = home / "tables" / "train_iterations" / f"{run}.parquet"
        if not path.is_file():
            continue
        wall = 0.0
        for r in pq.read_table(path).to_pylist():
            wall += r["wall_s"]
            if r["val_success"] is not None:
                points.append({"train_run": run, "iteration": r["iteration"], "ticks": r["total_ticks"],
                               "train_minutes": round(wall / 60, 2), "val_success": r["val_success"],
                               "val_expert_success": r["val_expert_success"]})
    with open(here / "curve.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, CURVE_COLUMNS)
        writer.writeheader()
        writer.writerows(points)


def summarize(here: Path, runs: tuple[str, ...]) -> dict[str, Any]:
    """Every arm's figures per evaluation (success with its Wilson interval, outcomes, collision and red-light
    shares, e-brakes and |jerk| means and their ratio to SUMO's on the same episodes) and each run's curve."""
    with open(here / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    sizes: dict[str, int] = {}
    for r in episodes:
        sizes[r["eval_id"]] = sizes.get(r["eval_id"], 0) + 1
    groups: dict[tuple[str, str, int], list[dict[str, str]]] = {}
    for r in episodes:
        groups.setdefault((r["split"], r["arm"], sizes[r["eval_id"]]), []).append(r)
    evals: dict[str, Any] = {}
    for (split, arm, n), rows in sorted(groups.items()):
        k = sum(int(r["success"]) for r in rows)
        interval = wilson(k, len(rows))
        share, low, high = interval.value, interval.low, interval.high
        outcomes: dict[str, int] = {}
        for r in rows:
            outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
        evals[f"{split}/{arm}/n{n}"] = {
            "episodes": len(rows), "success": round(share, 4), "low": round(low, 4), "high": round(high, 4),
            "outcomes": dict(sorted(outcomes.items())),
            "collision_share": round(sum(int(r["collisions"]) > 0 for r in rows) / len(rows), 4),
            "red_light_share": round(sum(int(r["red_light_violations"]) > 0 for r in rows) / len(rows), 4),
            "emergency_brakes": round(sum(float(r["emergency_brakes"]) for r in rows) / len(rows), 3),
            "mean_abs_jerk_mps3": round(sum(float(r["mean_abs_jerk_mps3"]) for r in rows) / len(rows), 3)}
    for key, e in evals.items():
        split, rest = key.split("/", 1)
        arm, n = rest.rsplit("/", 1)  # an arm may hold a "/" (action:speed/v100)
        expert = evals.get(f"{split}/sumo/{n}")
        if expert and arm != "sumo":
            e["vs_sumo_points"] = round(100 * (e["success"] - expert["success"]), 1)
            e["brakes_ratio"] = round(e["emergency_brakes"] / expert["emergency_brakes"], 2)
            e["jerk_ratio"] = round(e["mean_abs_jerk_mps3"] / expert["mean_abs_jerk_mps3"], 2)
    with open(here / "curve.csv") as f:
        points = list(csv.DictReader(f))
    curves: dict[str, Any] = {}
    for run in runs:
        mine = [p for p in points if p["train_run"] == run]
        if not mine:
            continue
        hit = next((p for p in mine if float(p["val_success"]) >= float(p["val_expert_success"]) - TARGET_GAP
                    - 1e-12), None)
        curves[run] = {"points": [[int(p["ticks"]), float(p["train_minutes"]), float(p["val_success"])] for p in mine],
                       "expert": float(mine[-1]["val_expert_success"]),
                       "best": max(float(p["val_success"]) for p in mine),
                       "minutes_to_target": float(hit["train_minutes"]) if hit else None,
                       "ticks_to_target": int(hit["ticks"]) if hit else None}
    return {"evaluations": evals, "curves": curves}


def seeds_and_pairs(summary: dict[str, Any], here: Path, learners: tuple[str, str], seeds: tuple[int, ...],
                    evals: dict[str, int]) -> dict[str, Any]:
    """``summary`` with ``seeds`` (per learner and split: every seed's success, their mean, worst and IQM,
    ``scipy.stats.trim_mean`` at 25%, and each one's distance from SUMO's success on the same episodes) and
    ``paired`` (``learners[0]``, PPO, against ``learners[1]``, LFPPO, by seed and episode: the episodes only one
    of the two completes and the exact McNemar test on them, ``scipy.stats.binomtest``). Runs are named
    ``<learner>-s<seed>``, their evaluations ``<run>-<split>-n<episodes>``."""
    ev = summary["evaluations"]
    by_seed: dict[str, Any] = {}
    for learner in learners:
        for split, n in evals.items():
            expert = ev.get(f"{split}/sumo/n{n}")
            got = {seed: ev[key]["success"] for seed in seeds if (key := f"{split}/{learner}-s{seed}/n{n}") in ev}
            if not got or expert is None:
                continue
            values = list(got.values())
            mean = sum(values) / len(values)
            by_seed[f"{split}/{learner}"] = {
                "seeds": {str(k): v for k, v in got.items()}, "mean": round(mean, 4), "worst": min(values),
                "iqm": round(float(stats.trim_mean(values, 0.25)), 4), "sumo": expert["success"],
                "mean_vs_sumo_points": round(100 * (mean - expert["success"]), 1),
                "worst_vs_sumo_points": round(100 * (min(values) - expert["success"]), 1)}
    with open(here / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    outcome = {(r["eval_id"], r["episode_seed"]): int(r["success"]) for r in rows}
    paired: dict[str, Any] = {}
    for split, n in evals.items():
        total_b = total_c = 0
        for seed in seeds:
            ppo, lf = (f"{learner}-s{seed}-{split}-n{n}" for learner in learners)
            common = sorted({e for (i, e) in outcome if i == ppo} & {e for (i, e) in outcome if i == lf})
            if not common:
                continue
            b = sum(outcome[(ppo, e)] and not outcome[(lf, e)] for e in common)  # PPO only
            c = sum(outcome[(lf, e)] and not outcome[(ppo, e)] for e in common)  # LFPPO only
            total_b, total_c = total_b + b, total_c + c
            paired[f"{split}/s{seed}"] = _mcnemar(len(common), b, c)
        if total_b + total_c:
            paired[f"{split}/pooled"] = _mcnemar(None, total_b, total_c)
    return {**summary, "seeds": by_seed, "paired": paired}


@dataclass(frozen=True)
class Sweep:
    """A release's seed sweep: runs ``<learner>-s<seed>`` of ``learners`` (PPO's name, then LFPPO's) and
    ``seeds``, each evaluated on ``evals`` (split: episodes) as ``<run>-<split>-n<episodes>``, SUMO's driver
    (``sumo-<split>-n<episodes>``) beside them; its tables are in ``here``."""

    here: Path
    learners: tuple[str, str]
    seeds: tuple[int, ...] = (1, 2, 3)
    evals: dict[str, int] = field(default_factory=lambda: {"val": 200, "test": 1000})

    @property
    def runs(self) -> tuple[str, ...]:
        return tuple(f"{learner}-s{seed}" for learner in self.learners for seed in self.seeds)

    @property
    def eval_ids(self) -> tuple[str, ...]:
        return tuple(f"{arm}-{split}-n{n}" for arm in (*self.runs, "sumo") for split, n in self.evals.items())

    def with_seeds(self, summary: dict[str, Any], here: Path) -> dict[str, Any]:
        """``summary`` with the sweep's ``seeds`` and ``paired`` figures (:func:`seeds_and_pairs`)."""
        return seeds_and_pairs(summary, here, self.learners, self.seeds, self.evals)

    def summarize(self) -> dict[str, Any]:
        """summary.json's content, from the CSVs in ``here``."""
        return self.with_seeds(summarize(self.here, self.runs), self.here)

    def main(self, doc: str | None) -> None:
        """The release's command line (:func:`main`)."""
        main(doc, self.here, self.runs, self.eval_ids, extra=self.with_seeds)


def _mcnemar(episodes: int | None, ppo_only: int, lfppo_only: int) -> dict[str, Any]:
    """The exact McNemar test: under no difference each discordant episode is PPO's or LFPPO's with p = 1/2."""
    discordant = ppo_only + lfppo_only
    p = stats.binomtest(ppo_only, discordant, 0.5).pvalue if discordant else 1.0
    return {"episodes": episodes, "ppo_only": ppo_only, "lfppo_only": lfppo_only, "p_exact": round(float(p), 4)}


def _pct(e: dict[str, Any]) -> str:
    return f"{e['success']:.1%} [{e['low']:.1%}, {e['high']:.1%}]"


def markdown(summary: dict[str, Any]) -> list[str]:
    """The release table of docs/results.md: one row per arm, val and test side by side, SUMO's row below."""
    ev, curves = summary["evaluations"], summary["curves"]
    arms = sorted({key.split("/", 1)[1].rsplit("/", 1)[0] for key in ev})
    lines = ["| arm | val curve (50 ep.): best, final | time to target | val, 200 episodes | test, 1,000 episodes "
             "| test vs SUMO | test collisions, red lights | test e-brakes, jerk vs SUMO |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for arm in [a for a in arms if a != "sumo"] + ["sumo"]:
        val, test = ev.get(f"val/{arm}/n200"), ev.get(f"test/{arm}/n1000")
        curve = curves.get(arm)
        shape = (f"{curve['best']:.0%}, {curve['points'][-1][2]:.0%} (SUMO {curve['expert']:.0%})" if curve else "-")
        hit = ("not reached" if curve and curve["minutes_to_target"] is None else
               f"{curve['minutes_to_target']:.1f} min" if curve else "-")
        lines.append(" | ".join([
            f"| {arm}", shape, hit, _pct(val) if val else "-", _pct(test) if test else "-",
            f"{test['vs_sumo_points']:+.1f} points" if test and "vs_sumo_points" in test else "-",
            f"{test['collision_share']:.1%}, {test['red_light_share']:.1%}" if test else "-",
            (f"{test['brakes_ratio']:.2f}x, {test['jerk_ratio']:.2f}x" if test and "brakes_ratio" in test else
             f"{test['emergency_brakes']:.2f} per ep., {test['mean_abs_jerk_mps3']:.2f} m/s3" if test else "-")])
            + " |")
    return lines


def main(doc: str | None, here: Path, runs: tuple[str, ...], eval_ids: tuple[str, ...] | None = None,
         extra: Any = None) -> None:
    """The release's command line: ``--home H`` exports the CSVs first; then summary.json and the table.
    ``extra(summary, here)`` adds the release's own figures to the summary."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--home", type=Path, default=None, help="export the CSVs from this data home first")
    args = parser.parse_args()
    if args.home is not None:
        export(args.home, here, runs, eval_ids)
    summary = summarize(here, runs) if extra is None else extra(summarize(here, runs), here)
    (here / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    print("\n".join(markdown(summary)))
