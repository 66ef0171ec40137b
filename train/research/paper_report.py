"""The report of ``drivelog compare --protocol paper``: the paper's Tables 2-4 and Figures 5-9 beside its numbers.

``<home>/reports/<label>/report.md`` per scenario, with per setting ``<tag>-table2.csv``, ``<tag>-table3.csv``,
``<tag>-table4.csv``, ``<tag>-stats.csv`` (long format: one row per table, metric and arm; :data:`FIELDS`) and
the five PNG figures of :func:`drivelog.train.research.report.figures`. Every number is SQL over the store
(views ``train_iterations``, ``evaluations``, ``episodes``, ``ego``), as in
:mod:`drivelog.train.research.report`.

Reading order: :func:`write_paper_report`, :func:`gather` (rows by arm, SUMO's driver as the arm ``sumo``), one
``table*_rows`` per table, :func:`comparisons` and :func:`conclusion` (the statistics and the sentences they
yield; :mod:`drivelog.train.evaluation.stats`), :func:`markdown`.
"""

from __future__ import annotations

import csv
import math
import os
import shlex
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivelog.store.home import Home
from drivelog.store.metrics import TTC_CLASSES
from drivelog.store.query import Store, open_store
from drivelog.train.evaluation.stats import (
    MEAN_CI,
    Difference,
    Interval,
    bootstrap_ci,
    improvement_ci,
    iqm_ci,
    mean_ci,
    success_difference,
    wilson,
)
from drivelog.train.research.compare_config import CompareConfig
from drivelog.train.research.protocol_config import REFERENCE, ProtocolConfig, reference_eval_id
from drivelog.train.research.report import arms_of, eval_ids, figures, query, run_names, settings

PAPER: dict[str, dict[str, dict[str, float]]] = {
    "urban": {"success": {"ppo": 0.81, "lfppo": 0.99}, "collision": {"ppo": 0.19, "lfppo": 0.01},
              "train_s": {"ppo": 726.76, "lfppo": 3242.54}, "train_ratio": {"ppo": 1.0, "lfppo": 3242.54 / 726.76},
              "jerk_mean": {"ppo": 1.9, "lfppo": 5.2}, "emergency_brakes": {"ppo": 0.12, "lfppo": 0.05}},
    "suburban": {"success": {"ppo": 0.795, "lfppo": 0.972}},
}
"""The paper's figures (Sensors 2025, 25(6):1941; urban = CARLA Town 10, suburban = Town 5) as quoted in issue 15.
Cells it does not give (reward, entropy, policy loss, the TTC classes' shares) read "–"."""
FIELDS = ("table", "metric", "arm", "value", "low", "high", "var", "n", "p_value", "paper")
PAIRS = (("lfppo", "ppo"), ("lfppo", "ppo_gauss"), ("ppo_gauss", "ppo"))
"""Comparisons reported, A against B: the paper's claim, heavy tails against any noise, noise against none."""
SHARE_METRICS = {"success", "success_iqm", "success_per_run", "collision", *(f"share_{c}" for c in TTC_CLASSES),
                 "success_difference"}
Row = dict[str, Any]


@dataclass
class Data:
    """One setting's rows: evaluation rows by arm (``sumo``: SUMO's driver), iteration rows by arm."""

    scenario: str
    arms: tuple[str, ...]
    evals: dict[str, list[Row]] = field(default_factory=dict)
    iters: dict[str, list[Row]] = field(default_factory=dict)

    def per_run(self, arm: str, column: str) -> list[float]:
        """One value per training run: the mean of ``column`` over the run's held-out episodes."""
        runs: dict[int, list[float]] = defaultdict(list)
        for r in self.evals.get(arm, []):
            runs[int(r["train_seed"])].append(float(r[column]))
        return [float(np.mean(v)) for _, v in sorted(runs.items())]

    def final(self, arm: str, column: str) -> list[float]:
        """One value per training run: ``column`` at the run's last iteration."""
        last: dict[str, Row] = {}
        for r in self.iters.get(arm, []):
            if r["train_run"] not in last or r["iteration"] > last[r["train_run"]]["iteration"]:
                last[r["train_run"]] = r
        return [math.nan if r[column] is None else float(r[column]) for _, r in sorted(last.items())]

    def evaluated(self) -> Iterator[tuple[str, list[Row]]]:
        """Each arm with held-out rows, with its rows (arms never evaluated are left out of the tables)."""
        for arm in self.arms:
            if self.evals[arm]:
                yield arm, self.evals[arm]

    def run_totals(self, arm: str, column: str) -> list[float]:
        totals: dict[str, float] = defaultdict(float)
        for r in self.iters.get(arm, []):
            totals[r["train_run"]] += float(r[column] or 0.0)
        return [v for _, v in sorted(totals.items())]


def gather(store: Store, config: CompareConfig, lr: float) -> Data:
    evals = query(store, "SELECT * FROM evaluations WHERE eval_id IN (SELECT unnest(?)) ORDER BY eval_id, run_id, "
                         "episode", [[*eval_ids(config, lr), reference_eval_id(config)]])
    iters = query(store, "SELECT * FROM train_iterations WHERE train_run IN (SELECT unnest(?)) "
                         "ORDER BY train_run, iteration", [run_names(config, lr)])
    eval_arm, run_arm = arms_of(config, lr)
    eval_arm[reference_eval_id(config)] = REFERENCE
    data = Data(config.scenario, (*config.algos, REFERENCE))
    for arm in data.arms:
        data.evals[arm] = [r for r in evals if eval_arm.get(r["eval_id"]) == arm]
        data.iters[arm] = [r for r in iters if run_arm.get(r["train_run"]) == arm]
    return data


def table_row(table: str, metric: str, arm: str, iv: Interval, scenario: str, *, var: float = math.nan,
         p_value: float = math.nan, paper_key: str | None = None) -> Row:
    paper = PAPER.get(scenario, {}).get(paper_key or metric, {}).get(arm, math.nan)
    return {"table": table, "metric": metric, "arm": arm, "value": iv.value, "low": iv.low, "high": iv.high,
            "var": var, "n": iv.n, "p_value": p_value, "paper": paper}


def _var(values: Sequence[float]) -> float:
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.var(x, ddof=1)) if len(x) > 1 else math.nan


def _mean_over_runs(values: Sequence[float]) -> Interval:
    return bootstrap_ci(values) if len(values) > 1 else mean_ci(values)


def table2_rows(data: Data) -> list[Row]:
    """Driving performance on the held-out episodes and the training's end (the paper's Table 2)."""
    out: list[Row] = []
    s = data.scenario
    for arm, rows in data.evaluated():
        runs = data.per_run(arm, "success")
        out.append(table_row("table2", "success", arm, wilson(sum(bool(r["success"]) for r in rows), len(rows)), s))
        if arm != REFERENCE:
            out.append(table_row("table2", "success_iqm", arm, iqm_ci([runs]), s))
            out.append(table_row("table2", "success_per_run", arm, _mean_over_runs(runs), s, var=_var(runs)))
        out.append(table_row("table2", "collision", arm, wilson(sum(int(r["collisions"]) > 0 for r in rows),
                                                           len(rows)), s))
        reward = data.per_run(arm, "reward_sum") if arm != REFERENCE else [float(r["reward_sum"]) for r in rows]
        out.append(table_row("table2", "reward", arm, _mean_over_runs(reward), s, var=_var(reward)))
        for metric in ("entropy", "policy_loss"):
            values = data.final(arm, metric)
            if values:
                out.append(table_row("table2", metric, arm, _mean_over_runs(values), s, var=_var(values)))
    return out


def table3_rows(data: Data) -> list[Row]:
    """Training time per run and per iteration, and the ratio to PPO (the paper's Table 3)."""
    out: list[Row] = []
    ppo = data.run_totals("ppo", "wall_s")
    for arm in data.arms:
        totals = data.run_totals(arm, "wall_s")
        if not totals:
            continue
        out.append(table_row("table3", "train_s", arm, _mean_over_runs(totals), data.scenario, var=_var(totals)))
        per_it = [float(r["wall_s"]) for r in data.iters[arm]]
        out.append(table_row("table3", "iteration_s", arm, mean_ci(per_it), data.scenario, var=_var(per_it)))
        upd = [float(r["update_s"]) for r in data.iters[arm]]
        out.append(table_row("table3", "update_s", arm, mean_ci(upd), data.scenario, var=_var(upd)))
        if ppo and np.mean(ppo) > 0:
            ratio = float(np.mean(totals) / np.mean(ppo))
            out.append(table_row("table3", "train_ratio", arm, Interval(ratio, math.nan, math.nan, len(totals)),
                            data.scenario))
    return out


def table4_rows(data: Data) -> list[Row]:
    """TTC classes (shares, mean min-TTC), jerk mean and range, emergency brakes (the paper's Table 4)."""
    out: list[Row] = []
    s = data.scenario
    for arm, rows in data.evaluated():
        for cls in TTC_CLASSES:
            members = [float(r["min_ttc_s"]) for r in rows if r["ttc_class"] == cls]
            out.append(table_row("table4", f"share_{cls}", arm, wilson(len(members), len(rows)), s))
            # every class gets its row (NaN when no episode fell in it), so the tables keep one order
            out.append(table_row("table4", f"ttc_s_{cls}", arm, mean_ci(members), s))
        jerk = [float(r["mean_abs_jerk_mps3"]) for r in rows]
        out.append(table_row("table4", "jerk_mean", arm, mean_ci(jerk), s, var=_var(jerk)))
        low, high = min(float(r["min_abs_jerk_mps3"]) for r in rows), max(float(r["max_abs_jerk_mps3"]) for r in rows)
        out.append(table_row("table4", "jerk_min", arm, Interval(low, math.nan, math.nan, len(rows)), s))
        out.append(table_row("table4", "jerk_max", arm, Interval(high, math.nan, math.nan, len(rows)), s))
        brakes = [float(r["emergency_brakes"]) for r in rows]
        out.append(table_row("table4", "emergency_brakes", arm, mean_ci(brakes), s, var=_var(brakes)))
    return out


@dataclass(frozen=True)
class Comparison:
    """Arm A against arm B: the difference of pooled success rates and the probability of improvement."""

    a: str
    b: str
    difference: Difference
    improvement: Interval


def comparisons(data: Data) -> list[Comparison]:
    """Every pair of :data:`PAIRS` whose arms were both evaluated."""
    out = []
    for a, b in PAIRS:
        ra, rb = data.evals.get(a, []), data.evals.get(b, [])
        if not (ra and rb):
            continue
        diff = success_difference(sum(bool(r["success"]) for r in ra), len(ra), sum(bool(r["success"]) for r in rb),
                                  len(rb))
        out.append(Comparison(a, b, diff, improvement_ci([data.per_run(a, "success")], [data.per_run(b, "success")])))
    return out


def stats_rows(data: Data, pairs: Sequence[Comparison]) -> list[Row]:
    out = []
    for c in pairs:
        arm = f"{c.a}-{c.b}"
        out.append(table_row("stats", "success_difference", arm, c.difference.diff, data.scenario,
                        p_value=c.difference.p_value))
        out.append(table_row("stats", "probability_of_improvement", arm, c.improvement, data.scenario))
    return out


def _pct(i: Interval) -> str:
    return f"{i.value:.0%} [{i.low:.0%}, {i.high:.0%}]"


def conclusion(data: Data, pairs: Sequence[Comparison], paper_budget: bool) -> list[str]:
    """Sentences generated from the intervals and tests: what this comparison shows, and what it cannot."""
    budget = "this budget" if paper_budget else "this (reduced) budget"
    out = []
    for c in pairs:
        d, poi = c.difference, c.improvement
        if math.isnan(d.diff.value):
            continue
        if d.detected:
            verb = "higher" if d.diff.value > 0 else "lower"
            text = (f"{c.a}'s held-out success is {verb} than {c.b}'s at {budget}: {_pct(d.a)} vs {_pct(d.b)}, "
                    f"difference {d.diff.value:+.0%} [{d.diff.low:+.0%}, {d.diff.high:+.0%}] (Newcombe 95%), "
                    f"Fisher exact p = {d.p_value:.3g}.")
        else:
            why = (f"excludes 0 but Fisher's exact test does not reject (p = {d.p_value:.3g})" if d.borderline else
                   f"spans 0 (Fisher exact p = {d.p_value:.3g})")
            text = (f"No difference in held-out success between {c.a} and {c.b} detected at {budget}: "
                    f"{_pct(d.a)} vs {_pct(d.b)}, difference {d.diff.value:+.0%} [{d.diff.low:+.0%}, "
                    f"{d.diff.high:+.0%}] {why}.")
        if not math.isnan(poi.value):
            spans = "" if poi.excludes(0.5) or math.isnan(poi.low) else ", an interval that contains 0.5"
            ci = "" if math.isnan(poi.low) else f" [{poi.low:.2f}, {poi.high:.2f}]"
            text += f" Over training runs, P({c.a} > {c.b}) = {poi.value:.2f}{ci}{spans}."
        out.append(text)
    ref = data.evals.get(REFERENCE, [])
    if ref:
        out.append(f"SUMO's driver succeeds on {_pct(wilson(sum(bool(r['success']) for r in ref), len(ref)))} of "
                   "the same held-out episodes.")
    learned = [r for a in data.arms if a != REFERENCE for r in data.evals.get(a, [])]
    if learned and not any(r["success"] for r in learned):
        out.append("No learned policy reached its goal on any held-out episode, so the comparison cannot tell the "
                   "arms apart on success.")
    paper = PAPER.get(data.scenario, {}).get("success", {})
    if paper:
        out.append(f"The paper reports LFPPO {paper['lfppo']:.1%} against PPO {paper['ppo']:.1%} on its "
                   f"{data.scenario} town.")
    return out


_RUNS_CI = "mean, 95% percentile bootstrap"
LABELS = {"success": "success (Wilson, pooled episodes)", "success_iqm": "success IQM over runs (bootstrap)",
          "success_per_run": f"success per run: {_RUNS_CI} (var)", "collision": "collisions (Wilson)",
          "reward": f"reward per episode: {_RUNS_CI} (var)", "entropy": f"entropy, last iteration: {_RUNS_CI} (var)",
          "policy_loss": f"policy loss, last iteration: {_RUNS_CI} (var)",
          "train_s": f"training wall per run (s): {_RUNS_CI} (var)", "iteration_s": f"wall per iteration (s): {MEAN_CI}",
          "update_s": f"update per iteration (s): {MEAN_CI}", "train_ratio": "training time / PPO's",
          "jerk_mean": f"mean \\|jerk\\| (m/s³): {MEAN_CI} (var)", "jerk_min": "\\|jerk\\| min (m/s³)",
          "jerk_max": "\\|jerk\\| max (m/s³)", "emergency_brakes": f"emergency brakes / episode: {MEAN_CI} (var)"}
_TTC_LABEL = f"mean min-TTC (s; {MEAN_CI}) "


def _num(x: float, pct: bool) -> str:
    return f"{100 * x:.1f}%" if pct else f"{x:.3g}" if abs(x) < 1000 else f"{x:,.0f}"


def _cell(r: Row | None) -> str:
    if r is None or math.isnan(r["value"]):
        return "–"
    pct = r["metric"] in SHARE_METRICS
    text = _num(r["value"], pct)
    if not math.isnan(r["low"]):
        text += f" [{_num(r['low'], pct)}, {_num(r['high'], pct)}]"
    if not math.isnan(r["var"]):
        text += f" (var {r['var']:.3g})"
    return text


def markdown(rows: Sequence[Row], arms: Sequence[str]) -> list[str]:
    """One line per metric, a column per arm (``sumo`` = SUMO's driver), then the paper's PPO and LFPPO."""
    by = {(r["metric"], r["arm"]): r for r in rows}
    metrics = list(dict.fromkeys(r["metric"] for r in rows))
    head = ["metric", *[(f"SUMO ({REFERENCE})" if a == REFERENCE else a) for a in arms], "paper: PPO", "paper: LFPPO"]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for m in metrics:
        label = LABELS.get(m) or (f"share {m[6:]} (Wilson)" if m.startswith("share_") else
                                  m.replace("ttc_s_", _TTC_LABEL))
        paper = [by.get((m, a)) for a in ("ppo", "lfppo")]
        cells = [_cell(by.get((m, a))) for a in arms]
        cells += ["–" if p is None or math.isnan(p["paper"]) else _cell({**p, "value": p["paper"], "low": math.nan,
                                                                        "var": math.nan}) for p in paper]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def write_csv(path: Path, rows: Sequence[Row]) -> Path:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return path


def command(protocol: ProtocolConfig, scenario: str) -> str:
    p = protocol
    cmd = ["drivelog", "compare", "--protocol", "paper", "--scenario", scenario, "--runs", str(p.runs),
           "--episodes-per-run", str(p.episodes_per_run), "--eval-episodes", str(p.eval_episodes), "--max-steps",
           str(p.max_steps), "--algos", ",".join(p.algos), "--seed-base", str(p.seed_base), "--envs", str(p.envs),
           "--name", p.name]
    return shlex.join(cmd + (["--sweep-lr", ",".join(f"{lr:g}" for lr in p.sweep_lr)] if p.sweep_lr else []))


def write_paper_report(home: Home, protocol: ProtocolConfig, config: CompareConfig, *, tuned_lr: float,
                       compare_wall_s: float | None = None) -> Path:
    """Write ``<home>/reports/<label>/report.md``, its tables (CSV) and figures; returns the report's path."""
    out = home.reports / config.report_name
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# The paper's protocol on {config.scenario}: {config.label}", "", *protocol.budget_lines(),
             f"- Arms: {', '.join(config.algos)} (`ppo_gauss`: PPO with Gaussian jumps on LFPPO's schedule, the "
             f"noise ablation); SUMO's own driver (`eval --driver {REFERENCE}`) on the same held-out episodes in every "
             "table.",
             f"- Command: `{command(protocol, config.scenario)}`",
             f"- Machine: {os.cpu_count()} CPUs; wall time of this invocation: "
             + (f"{compare_wall_s:.0f} s (a resumed comparison counts only its own part)" if compare_wall_s is not None
                else "not measured (--report-only)"),
             ("- Statistics: Wilson intervals for rates over pooled held-out episodes; the BCa bootstrap of the mean "
              "for means over episodes or iterations, and the percentile bootstrap for means over runs (seeded; "
              "every bound lies within its quantity's range); over training runs the "
              "interquartile mean and the probability of improvement with stratified percentile bootstraps "
              "(Agarwal et al. 2021); success differences by Newcombe's interval and Fisher's exact test "
              "(scipy.stats). Intervals are 95%. Paper cells are its figures as quoted in issue 15 (– where it "
              "gives none)."), ""]
    with open_store(home) as store:
        for tag, lr in settings(tuned_lr):
            lines += _section(store, protocol, config, tag, lr, out)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _section(store: Store, protocol: ProtocolConfig, config: CompareConfig, tag: str, lr: float,
             out: Path) -> list[str]:
    data = gather(store, config, lr)
    pairs = comparisons(data)
    lines = [f"## Setting `{tag}` (lr {lr:g})", "", "### Conclusion", "",
             " ".join(conclusion(data, pairs, protocol.is_paper_budget)), ""]
    stats = stats_rows(data, pairs)
    write_csv(out / f"{tag}-stats.csv", stats)
    lines += ["### Statistics (A against B)", "", "| A-B | success difference (Newcombe) | Fisher exact p | "
              "P(A > B) over runs (bootstrap) |", "| --- | --- | --- | --- |"]
    for c in pairs:
        d, poi = c.difference.diff, c.improvement
        poi_text = "–" if math.isnan(poi.value) else (f"{poi.value:.2f}" + ("" if math.isnan(poi.low) else
                                                                           f" [{poi.low:.2f}, {poi.high:.2f}]"))
        lines.append(f"| {c.a}-{c.b} | {d.value:+.1%} [{d.low:+.1%}, {d.high:+.1%}] | {c.difference.p_value:.3g} | "
                     f"{poi_text} |")
    lines.append("")
    for number, title, rows in (("2", "driving performance (held-out) and the training's end", table2_rows(data)),
                                ("3", "training time", table3_rows(data)),
                                ("4", "TTC classes, jerk and emergency brakes (held-out)", table4_rows(data))):
        write_csv(out / f"{tag}-table{number}.csv", rows)
        arms = [a for a in data.arms if any(r["arm"] == a for r in rows)]
        lines += [f"### Table {number}: {title}", "", *markdown(rows, arms), f"(`{tag}-table{number}.csv`)", ""]
    lines += figures(store, config, tag, lr, data.evals, [r for a in config.algos for r in _with_arm(data, a)], out,
                     reference=(REFERENCE, reference_eval_id(config)))
    return lines


def _with_arm(data: Data, arm: str) -> list[Row]:
    return [{**r, "arm": arm} for r in data.iters[arm]]

