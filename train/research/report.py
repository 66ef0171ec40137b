"""The comparison report: ``<home>/reports/<name>/report.md`` plus PNG figures, all from SQL over the store.

Reading order: :func:`write_report` (one section per setting), then one ``_table*`` function per table and
:func:`figures`. Every number comes from the store's views (``train_iterations``, ``evaluations``,
``episodes``, ``ego``) through :class:`drivelog.store.Store` — the report reads nothing else — so anyone
can check a figure with ``drivelog sql``.

Tables, as analogues of the paper's: **Table 2** (success, collisions, min TTC, |jerk|, emergency brakes,
reward per arm; Wilson intervals for rates over the pooled held-out episodes, BCa bootstrap intervals of means
over episodes, percentile bootstrap intervals of the per-seed success across training seeds), **Table 3**
(training time per run and per iteration, with the paper's figures beside), **Table 4** (TTC classes: counts,
shares, mean min-TTC). Intervals are 95% and seeded; every bound lies within its quantity's range.
"""

from __future__ import annotations

import math
import shlex
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivelog.store.home import Home
from drivelog.store.metrics import TTC_CLASSES
from drivelog.store.query import Store, open_store
from drivelog.train.evaluation.evaluate import summarize
from drivelog.train.evaluation.stats import MEAN_CI, RATE_CI, Interval, bootstrap_ci, mean_ci
from drivelog.train.research import report_figures as figs
from drivelog.train.research.compare_config import TABLE1_LR, CompareConfig
from drivelog.train.research.sweep import sweep_scores

PAPER = {"success": {"ppo": 0.81, "lfppo": 0.99}, "train_s": {"ppo": 726.76, "lfppo": 3242.54}}
"""The paper's CARLA Town 10 figures (Sensors 2025, 25(6):1941): success rate and training time (s)."""
TARGET_SUCCESS = 0.95
_INTERVALS = (f"Intervals: rates {RATE_CI} over pooled episodes; means over episodes or iterations {MEAN_CI}; "
              "across seeds (success, training wall per run) mean, 95% percentile bootstrap over the seeds.")
CURVE_METRICS = (("return_mean", "episode return"), ("success_rate", "rollout success"),
                 ("entropy", "policy entropy (nats)"), ("policy_loss", "policy loss"))


def settings(tuned_lr: float) -> list[tuple[str, float]]:
    """``table1`` (lr 3e-5), and ``tuned`` when the sweep chose another lr."""
    return [("table1", TABLE1_LR)] + ([("tuned", tuned_lr)] if tuned_lr != TABLE1_LR else [])


def run_names(config: CompareConfig, lr: float) -> list[str]:
    return [config.run_name(a, s, lr) for a in config.algos for s in range(1, config.seeds + 1)]


def eval_ids(config: CompareConfig, lr: float) -> list[str]:
    return [config.eval_id(a, s, lr) for a in config.algos for s in range(1, config.seeds + 1)]


def query(store: Store, sql: str, params: list[Any]) -> list[dict[str, Any]]:
    return store.sql(sql, params).to_pylist()


def write_report(home: Home, config: CompareConfig, *, tuned_lr: float, compare_wall_s: float | None = None
                 ) -> Path:
    """Write ``<home>/reports/<name>/report.md`` and its figures; returns the report's path."""
    out = home.reports / config.report_name
    out.mkdir(parents=True, exist_ok=True)
    lines = _header(config, tuned_lr, compare_wall_s)
    with open_store(home) as store:
        scores = sweep_scores(home, config) if len(config.lrs) > 1 else {}
        if scores:
            lines += ["## The sweep (training rollouts, every arm pooled)", "",
                      "| lr | rollout success, last quarter | rollout return, last quarter |", "| --- | --- | --- |"]
            lines += [f"| {lr:g}{' (Table 1)' if lr == TABLE1_LR else ''}{' **chosen**' if lr == tuned_lr else ''} "
                      f"| {s:.1%} | {r:.2f} |" for lr, (s, r) in scores.items()]
            lines.append("")
        for tag, lr in settings(tuned_lr):
            lines += _section(store, config, tag, lr, out)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _header(config: CompareConfig, tuned_lr: float, wall_s: float | None) -> list[str]:
    c = config
    cmd = ["drivelog", "compare", "--scenario", c.scenario, "--algos", ",".join(c.algos), "--seeds", str(c.seeds),
           "--iterations", str(c.iterations), "--episodes", str(c.episodes), "--episodes-per-iteration",
           str(c.episodes_per_iteration), "--max-steps", str(c.max_steps), "--eval-max-steps", str(c.eval_max_steps),
           "--seed-base", str(c.seed_base), "--envs", str(c.envs), "--name", c.label]
    if c.sample:
        cmd.append("--sample")
    if c.sweep_lr:
        cmd += ["--sweep-lr", ",".join(f"{lr:g}" for lr in c.sweep_lr), "--sweep-seeds", str(c.sweep_seeds)]
    if c.dataset is not None:
        cmd += ["--dataset", c.dataset, "--bc-epochs", str(c.bc_epochs)]
    lines = [f"# Compare {', '.join(c.algos)} on {c.scenario}: {c.label}", "",
             ("Every number below is a SQL query over the store of the data home that ran the comparison "
             "(views `train_iterations`, `evaluations`, `episodes`, `ego`). Intervals are 95%: Wilson for rates "
             "over pooled held-out episodes, the BCa bootstrap of the mean for means over episodes or iterations "
             "(seeded; its bounds are resampled means, so a time, a count or a TTC never gets a negative bound), "
             "percentile bootstrap for the spread of per-seed figures across training seeds."), "",
             (f"- Arms: {', '.join(c.algos)} (`ppo_gauss` = PPO with Gaussian parameter jumps on LFPPO's schedule "
             "and scale: the noise ablation)."),
             (f"- Training: seeds 1..{c.seeds} per arm and setting, {c.iterations} iterations x "
             f"{c.episodes_per_iteration} episodes of up to {c.max_steps} ticks ({c.max_steps * 0.05:g} s); "
             "otherwise the paper's Table 1 (hidden 128, gamma 0.99, eps_clip 0.15, k_epochs 10, max_norm 1.0, "
             "Lévy lambda 1.5, decay 0.95 of the jump scale, weight decay 1e-4)."),
             (f"- Evaluation: the final checkpoint of every run, {'sampling (seeded per episode)' if c.sample else 'greedy'}, on the same {c.episodes} held-out episodes "
             f"(run seed {1_000_000 + c.seed_base:,}, episode seeds from {(1_000_000 + c.seed_base) * 1000:,}; "
             f"never a training seed), up to {c.eval_max_steps} ticks each."),
             f"- Settings: `table1` = lr {TABLE1_LR:g}" + (f"; `tuned` = lr {tuned_lr:g}, chosen by one sweep over "
                                                          f"{', '.join(f'{lr:g}' for lr in c.lrs)} on every arm "
                                                          "equally (training rollouts only)"
                                                          if tuned_lr != TABLE1_LR else
                                                          " (the sweep kept Table 1's lr)" if c.sweep_lr else ""),
             *([f"- Offline arms: `bc` = behaviour cloning on dataset `{c.dataset}` for {c.bc_epochs} epochs (no "
                "simulator budget); `bc+ppo` = that checkpoint fine-tuned by PPO with the same iterations and "
                "episodes as the online arms (drivelog dataset show " + str(c.dataset) + " for the data)."]
               if c.dataset is not None else []),
             f"- Command: `{shlex.join(cmd)}`"]
    if wall_s is not None:
        lines.append(f"- Wall time of this `compare` invocation: {wall_s:.0f} s (a resumed comparison counts only its own part)")
    return [*lines, ""]


def arms_of(config: CompareConfig, lr: float) -> tuple[dict[str, str], dict[str, str]]:
    """(eval id -> arm, train run -> arm): rows are an arm's by their names (bc+ppo's runs are ppo runs)."""
    seeds = range(1, config.seeds + 1)
    return ({config.eval_id(a, s, lr): a for a in config.algos for s in seeds},
            {config.run_name(a, s, lr): a for a in config.algos for s in seeds})


def _section(store: Store, config: CompareConfig, tag: str, lr: float, out: Path) -> list[str]:
    evals = query(store, "SELECT * FROM evaluations WHERE eval_id IN (SELECT unnest(?)) ORDER BY algo, train_seed, "
                         "run_id, episode", [eval_ids(config, lr)])
    iters = query(store, "SELECT * FROM train_iterations WHERE train_run IN (SELECT unnest(?)) "
                         "ORDER BY algo, seed, iteration", [run_names(config, lr)])
    eval_arm, run_arm = arms_of(config, lr)
    for r in iters:
        r["arm"] = run_arm[r["train_run"]]
    by_algo: dict[str, list[dict[str, Any]]] = {a: [r for r in evals if eval_arm.get(r["eval_id"]) == a]
                                                for a in config.algos}
    lines = [f"## Setting `{tag}` (lr {lr:g})", ""]
    lines += _table2(by_algo) + _verdict(by_algo) + _offline_verdict(by_algo)
    lines += _table3(config, iters) + _table4(by_algo)
    lines += figures(store, config, tag, lr, by_algo, iters, out)
    return lines


def _ci(i: Interval, digits: int = 2, pct: bool = False) -> str:
    if i.n == 0 or math.isnan(i.value):
        return "–"
    if i.n == 1 or math.isnan(i.low):
        return f"{100 * i.value:.0f}%" if pct else f"{i.value:.{digits}f}"
    return i.fmt(3 if pct else digits, pct=pct)


def per_seed_success(rows: Sequence[dict[str, Any]]) -> list[float]:
    seeds: dict[int, list[bool]] = defaultdict(list)
    for r in rows:
        seeds[int(r["train_seed"])].append(bool(r["success"]))
    return [sum(v) / len(v) for _, v in sorted(seeds.items())]


def _table2(by_algo: dict[str, list[dict[str, Any]]]) -> list[str]:
    lines = ["### Table 2 analogue: driving performance on held-out episodes", "", _INTERVALS, "",
             ("| arm | seeds | episodes | success | success across seeds (bootstrap) | collisions | "
             "mean min-TTC (s, finite) | mean \\|jerk\\| (m/s³) | \\|jerk\\| range | emergency brakes / ep | "
             "reward / ep | route completion | outcomes |"),
             "| --- | ---: | ---: | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for algo, rows in by_algo.items():
        if not rows:
            lines.append(f"| {algo} | 0 | 0 | – | – | – | – | – | – | – | – | – | not evaluated |")
            continue
        s = summarize(rows)
        seeds = per_seed_success(rows)
        outcomes = ", ".join(f"{k} {v}" for k, v in sorted(s.outcomes.items()))
        lines.append(f"| {algo} | {len(seeds)} | {s.episodes} | {_ci(s.success, pct=True)} | "
                     f"{_ci(bootstrap_ci(seeds), pct=True)} | {_ci(s.collision, pct=True)} | {_ci(s.min_ttc_s)} | "
                     f"{_ci(s.mean_abs_jerk_mps3)} | {s.jerk_range_mps3[0]:.1f}–{s.jerk_range_mps3[1]:.1f} | "
                     f"{_ci(s.emergency_brakes)} | {_ci(s.reward, 1)} | "
                     f"{_ci(mean_ci([r['route_completion'] for r in rows]), pct=True)} | {outcomes} |")
    paper = ", ".join(f"{a} {v:.0%}" for a, v in PAPER["success"].items())
    return [*lines, "", f"Paper (CARLA Town 10, its Table 2): success {paper}.", ""]


def _verdict(by_algo: dict[str, list[dict[str, Any]]]) -> list[str]:
    """Plain sentences: LFPPO against PPO and the ablation, and the 0.95 target, from the intervals."""
    got = {a: summarize(r).success for a, r in by_algo.items() if r}
    if "lfppo" not in got:
        return []
    lf = got["lfppo"]
    out = [(f"LFPPO reached {lf.value:.0%} success [{lf.low:.0%}, {lf.high:.0%}] on {lf.n} held-out episodes: the "
           f"{TARGET_SUCCESS:.0%} target is {'met' if lf.value >= TARGET_SUCCESS else 'not met'}.")]
    for other in ("ppo", "ppo_gauss"):
        if other in got:
            o = got[other]
            overlap = not (lf.low > o.high or o.low > lf.high)
            out.append(f"Against {other} ({o.value:.0%} [{o.low:.0%}, {o.high:.0%}]) the 95% intervals "
                       f"{'overlap: no difference is shown' if overlap else 'do not overlap'}.")
    return [" ".join(out), ""]


def _offline_verdict(by_algo: dict[str, list[dict[str, Any]]]) -> list[str]:
    """Imitation against imitation-then-RL (and SUMO-free RL) on the same held-out episodes."""
    got = {a: summarize(r).success for a, r in by_algo.items() if r}
    if "bc" not in got:
        return []
    bc = got["bc"]
    out = [f"BC alone reached {bc.value:.0%} success [{bc.low:.0%}, {bc.high:.0%}] on {bc.n} held-out episodes."]
    for other in ("bc+ppo", "ppo"):
        if other in got:
            o = got[other]
            verdict = ("the intervals overlap: no difference is shown" if not (bc.low > o.high or o.low > bc.high)
                       else f"{other} is {'better' if o.value > bc.value else 'worse'} (intervals do not overlap)")
            out.append(f"{other}: {o.value:.0%} [{o.low:.0%}, {o.high:.0%}]; against BC {verdict}.")
    return [" ".join(out), ""]


def _table3(config: CompareConfig, iters: list[dict[str, Any]]) -> list[str]:
    runs: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in iters:
        per = runs[r["arm"]]
        per[r["train_run"]].append(r["wall_s"])
    lines = ["### Table 3 analogue: training time", "", _INTERVALS, "",
             ("| arm | runs | iterations | training wall per run (s) | wall per iteration (s) | update per iteration "
             "(s) | env steps / s | vs ppo | paper (s) |"), "| --- | ---: | ---: | --- | --- | --- | --- | --- | --- |"]
    ppo_mean = None
    for algo in config.algos:
        rows = [r for r in iters if r["arm"] == algo]
        if not rows:
            continue
        totals = bootstrap_ci([sum(v) for v in runs[algo].values()])
        ppo_mean = totals.value if algo == "ppo" else ppo_mean
        ratio = f"{totals.value / ppo_mean:.2f}x" if ppo_mean else "–"
        paper = PAPER["train_s"].get(algo)
        lines.append(f"| {algo} | {len(runs[algo])} | {len(rows)} | {_ci(totals, 1)} | "
                     f"{_ci(mean_ci([r['wall_s'] for r in rows]))} | {_ci(mean_ci([r['update_s'] for r in rows]), 3)} "
                     f"| {_ci(mean_ci([r['steps_per_s'] for r in rows]), 0)} | {ratio} | "
                     f"{paper if paper else '–'} |")
    return [*lines, "", ("The paper's LFPPO took 4.46x PPO's training time. Here the jump itself costs milliseconds "
                         "per iteration (see the update column); wall time is dominated by the SUMO rollouts and by "
                         "whatever else the machine was running at the time."), ""]


def _table4(by_algo: dict[str, list[dict[str, Any]]]) -> list[str]:
    lines = ["### Table 4 analogue: TTC classes of the held-out episodes", "",
             ("Classes from each episode's minimum TTC: collision (0), critical (< 0.5 s), near miss (0.5–5 s), "
             "moderate (5–10 s), safe (> 10 s, including never closing on a leader). Shares: Wilson 95%; mean "
             f"min-TTC: {MEAN_CI}."), "",
             "| arm | " + " | ".join(TTC_CLASSES) + " | mean min-TTC per class (s) |",
             "| --- | " + " | ".join("---" for _ in TTC_CLASSES) + " | --- |"]
    for algo, rows in by_algo.items():
        if not rows:
            continue
        s = summarize(rows)
        cells = [f"{c} ({_ci(share, pct=True)})" for c, share, _ in s.ttc_classes.values()]
        means = ", ".join(f"{k} {_ci(m)}" for k, (c, _, m) in s.ttc_classes.items() if c and m.n)
        lines.append(f"| {algo} | " + " | ".join(cells) + f" | {means or '–'} |")
    return [*lines, ""]


def curves(iters: list[dict[str, Any]], metric: str) -> dict[str, dict[int, list[float]]]:
    out: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in iters:
        out[r.get("arm", r["algo"])][int(r["iteration"])].append(figs.finite_or_nan(r[metric]))
    return out


def figures(store: Store, config: CompareConfig, tag: str, lr: float, by_algo: dict[str, list[dict[str, Any]]],
            iters: list[dict[str, Any]], out: Path, *, reference: tuple[str, str] | None = None) -> list[str]:
    """Write the section's five figures and return the markdown that shows them. ``reference`` is a
    (label, eval id) whose episodes join the held-out figures (SUMO's driver under ``--protocol paper``); its
    rows, when wanted in the TTC distribution, are ``by_algo[label]``."""
    title = f"{config.scenario}, {tag} (lr {lr:g})"
    held_out = [*config.algos, *([reference[0]] if reference else [])]
    made: list[tuple[str, Path]] = []
    if iters:
        made.append(("Reward, success, entropy and policy loss over iterations (mean over seeds, min–max band)",
                     figs.training_curves({label: curves(iters, m) for m, label in CURVE_METRICS},
                                          out / f"{tag}-training.png", title)))
    made.append(("Distribution of the held-out episodes' minimum TTC",
                 figs.ttc_distribution({a: [figs.finite_or_nan(r["min_ttc_s"]) for r in rows]
                                        for a, rows in by_algo.items()}, out / f"{tag}-ttc-distribution.png", title)))
    run_ids = [f"{config.eval_id(a, 1, lr)}-r0" for a in config.algos]
    run_ids += [f"{reference[1]}-r0"] if reference else []
    ego = query(store, "SELECT run_id, step, ttc_s FROM ego WHERE run_id IN (SELECT unnest(?)) AND episode = 0 "
                       "ORDER BY run_id, step", [run_ids])
    series = {a: ([r["step"] for r in ego if r["run_id"] == rid], [figs.finite_or_nan(r["ttc_s"]) for r in ego
                                                                   if r["run_id"] == rid])
              for a, rid in zip(held_out, run_ids, strict=True)}
    by_ref = f" and by {reference[0]}" if reference else ""
    made.append((("TTC over one representative episode: held-out episode 0 (the same traffic for every arm), "
                 f"driven by each arm's seed-1 policy{by_ref}"),
                 figs.ttc_over_steps(series, out / f"{tag}-ttc-episode.png", f"{title}, held-out episode 0")))
    eval_arm, run_arm = arms_of(config, lr)
    if reference:
        eval_arm[reference[1]] = reference[0]
    jerk = query(store, "SELECT t.train_run, t.algo, t.seed, t.iteration, avg(e.mean_abs_jerk_mps3) AS jerk "
                        "FROM train_iterations t "
                        "CROSS JOIN unnest(t.rollout_run_ids) AS u(rid) JOIN episodes e ON e.run_id = u.rid "
                        "WHERE t.train_run IN (SELECT unnest(?)) GROUP BY ALL ORDER BY ALL", [run_names(config, lr)])
    for r in jerk:
        r["arm"] = run_arm[r["train_run"]]
    made.append(("Mean |jerk| of the rollout episodes over training", figs.jerk_over_training(
        curves(jerk, "jerk"), out / f"{tag}-jerk-training.png", title)))
    counts = query(store, "SELECT eval_id, tau, sum(CASE WHEN success AND min_ttc_s >= tau THEN 1 ELSE 0 END) AS hits, "
                          "count(*) AS n FROM evaluations CROSS JOIN (SELECT i / 10.0 AS tau FROM range(0, 101) r(i)) "
                          "WHERE eval_id IN (SELECT unnest(?)) GROUP BY ALL ORDER BY ALL", [list(eval_arm)])
    pooled: dict[tuple[str, float], list[int]] = defaultdict(lambda: [0, 0])
    for r in counts:
        cell = pooled[(eval_arm[r["eval_id"]], float(r["tau"]))]
        cell[0], cell[1] = cell[0] + int(r["hits"]), cell[1] + int(r["n"])
    tau: list[dict[str, Any]] = [{"algo": a, "tau": t, "share": h / n} for (a, t), (h, n) in sorted(pooled.items())]
    made.append((("Success against a minimum-TTC threshold: share of held-out episodes that succeeded with min TTC "
                 "at or above the threshold"), figs.success_vs_threshold(
                     {a: ([r["tau"] for r in tau if r["algo"] == a], [r["share"] for r in tau if r["algo"] == a])
                      for a in held_out}, out / f"{tag}-success-vs-ttc.png", title)))
    lines = ["### Figures", ""]
    for caption, path in made:
        lines += [f"{caption}:", "", f"![{caption}]({path.name})", ""]
    return lines
