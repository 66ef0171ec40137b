"""``compare --protocol paper``: the budget, its flags, and a CI-sized protocol end to end (every table and figure)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from drivelog.errors import UsageError
from drivelog.store.home import Home
from drivelog.store.metrics import TTC_CLASSES
from drivelog.train.base import iterations
from drivelog.train.evaluation.evaluate import write_rows
from drivelog.train.research.compare_config import TABLE1_LR
from drivelog.train.research.paper_report import write_paper_report
from drivelog.train.research.paper_summary import write_summary
from drivelog.train.research.protocol import run_protocol
from drivelog.train.research.protocol_config import ProtocolConfig, reference_eval_id, split_episodes
from tests.support import run_cli
from tests.test_compare import _eval_row, _iteration_row

FIGURES = ("training", "ttc-distribution", "ttc-episode", "jerk-training", "success-vs-ttc")
ARMS = ("ppo", "lfppo", "ppo_gauss")


def test_split_is_exact() -> None:
    assert split_episodes(100) == (10, 10) and split_episodes(50) == (5, 10) and split_episodes(2) == (1, 2)
    for total in range(1, 300):
        per, iterations = split_episodes(total)
        assert per * iterations == total and 1 <= per <= 10


def test_the_paper_budget() -> None:
    p = ProtocolConfig()
    assert (p.runs, p.episodes_per_run, p.max_steps, p.scenarios) == (10, 100, 2000, ("urban", "suburban"))
    c = p.compare_config("urban")
    assert c.seeds == 10 and c.iterations * c.episodes_per_iteration == 100 and c.episodes >= 20
    assert c.max_steps == c.eval_max_steps == 2000 and c.label == "paper-urban"
    assert "uses the paper's training budget" in " ".join(p.budget_lines())
    small = ProtocolConfig(runs=2, episodes_per_run=2, eval_episodes=2, max_steps=100, scenarios=("urban",))
    assert small.compare_config("urban").label == "paper-urban-e2-t100"  # never shares runs with the paper's
    assert "does not use the paper's budget" in " ".join(small.budget_lines())


def test_protocol_config_names_the_flag() -> None:
    for kwargs, flag in (({"runs": 0}, "--runs"), ({"episodes_per_run": 0}, "--episodes-per-run"),
                         ({"eval_episodes": 0}, "--eval-episodes"), ({"max_steps": 0}, "--max-steps"),
                         ({"scenarios": ("urban", "urban")}, "--scenario"), ({"algos": ("sac",)}, "--algos")):
        with pytest.raises(UsageError) as err:
            ProtocolConfig(**kwargs)  # type: ignore[arg-type]
        assert getattr(err.value, "flag", None) == flag


@pytest.mark.parametrize(("args", "flag"), [
    (("--runs", "2"), "--protocol"),                                    # a protocol flag without the protocol
    (("--protocol", "paper", "--runs", "0"), "--runs"),
    (("--protocol", "paper", "--seeds", "3"), "--seeds"),               # the protocol sets it: use --runs
    (("--protocol", "paper", "--eval-max-steps", "50"), "--eval-max-steps"),
])
def test_bad_protocol_input_is_one_line_and_exit_2(tmp_path: Path, args: tuple[str, ...], flag: str) -> None:
    done = run_cli("compare", "--home", str(tmp_path / "home"), *args, "--quiet")
    assert done.returncode == 2 and flag in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr


def _table(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _value(rows: list[dict[str, str]], metric: str, arm: str) -> float:
    hits = [float(r["value"]) for r in rows if r["metric"] == metric and r["arm"] == arm]
    assert len(hits) == 1, f"{metric} of {arm}: {len(hits)} rows"
    return hits[0]


OUTCOMES = {"lfppo": ("success", "success"), "ppo": ("success", "collision"), "ppo_gauss": ("collision",) * 2}


def _small_store(home: Home, protocol: ProtocolConfig) -> None:
    """Per scenario and seed: lfppo succeeds twice, ppo once (and collides once), ppo_gauss collides twice;
    SUMO's driver succeeds on both held-out episodes."""
    for scenario in protocol.scenarios:
        config = protocol.compare_config(scenario)
        for algo in ARMS:
            for seed in (1, 2):
                name = config.run_name(algo, seed, TABLE1_LR)
                iterations.write_rows(home, name, [_iteration_row(name, algo, seed, i, 0.5) for i in (1, 2)])
                eid = config.eval_id(algo, seed, TABLE1_LR)
                write_rows(home, eid, [_eval_row(eid, algo, seed, k, o, 0.0 if o == "collision" else 3.0 + k * 20)
                                       for k, o in enumerate(OUTCOMES[algo])])
        ref = reference_eval_id(config)
        write_rows(home, ref, [{**_eval_row(ref, "sumo", -1, k, "success", 30.0), "reward_sum": 12.0}
                               for k in range(2)])


def test_paper_report_from_a_small_store(tmp_path: Path) -> None:
    """Hand-made store: the tables, the statistics and the conclusion hold exactly their numbers."""
    home = Home(tmp_path / "home").ensure_writable()
    protocol = ProtocolConfig(runs=2, episodes_per_run=2, eval_episodes=2, max_steps=100)
    _small_store(home, protocol)
    config = protocol.compare_config("urban")
    text = write_paper_report(home, protocol, config, tuned_lr=TABLE1_LR).read_text()
    out = home.reports / config.label
    t2, t3, t4, stats = (_table(out / f"table1-{n}.csv") for n in ("table2", "table3", "table4", "stats"))
    assert (_value(t2, "success", "lfppo"), _value(t2, "success", "ppo"), _value(t2, "success", "sumo")) == (1, .5, 1)
    assert _value(t2, "collision", "ppo_gauss") == 1.0 and _value(t2, "reward", "sumo") == 12.0
    assert _value(t2, "entropy", "ppo") == pytest.approx(1.8)  # the last iteration's (2.0 - 0.1 * 2)
    assert _value(t3, "train_s", "lfppo") == 4.0 and _value(t3, "train_ratio", "lfppo") == 1.0  # 2 x 2.0 s
    assert _value(t4, "share_near_miss", "lfppo") == 0.5 and _value(t4, "share_safe", "sumo") == 1.0
    assert _value(t4, "emergency_brakes", "ppo") == 0.5 and _value(t4, "jerk_max", "sumo") == 40.0
    row = next(r for r in stats if r["metric"] == "success_difference" and r["arm"] == "lfppo-ppo")
    assert float(row["value"]) == 0.5 and float(row["p_value"]) == pytest.approx(30 / 70)  # Fisher, [[4,0],[2,2]]
    assert _value(stats, "probability_of_improvement", "lfppo-ppo") == 1.0  # every lfppo run beats every ppo run
    assert "No difference in held-out success between lfppo and ppo detected" in text
    assert "| success (Wilson, pooled episodes) | 50.0% [15.0%, 85.0%] | 100.0% [51.0%, 100.0%] |" in text
    assert "| 81.0% | 99.0% |" in text  # the paper's column
    signed = {"reward", "policy_loss", "entropy"}  # every other quantity is a rate, a time, a count or a TTC
    for r in (*t2, *t3, *t4):
        if math.isfinite(float(r["low"])) and r["metric"] not in signed:
            assert 0.0 <= float(r["low"]) <= float(r["value"]) <= float(r["high"]), r
    assert "| emergency brakes / episode: mean, 95% BCa bootstrap (var) |" in text
    summary = write_summary(home, protocol)
    assert summary is not None and "| lfppo | 1.00 [1.00, 1.00] | – |" in summary.read_text()
    rows = _table(summary.with_suffix(".csv"))
    assert _value(rows, "success_iqm", "ppo") == 0.5 and _value(rows, "probability_of_improvement", "lfppo-ppo") == 1


def test_ci_sized_protocol_writes_every_table_and_figure(tmp_path: Path) -> None:
    """2 runs x 2 episodes of 100 ticks per arm, 2 held-out episodes, urban, through the CLI; then resumed."""
    home = tmp_path / "home"
    done = run_cli("compare", "--protocol", "paper", "--runs", "2", "--episodes-per-run", "2", "--eval-episodes", "2",
                   "--max-steps", "100", "--scenario", "urban", "--home", str(home), "--quiet", timeout=600)
    assert done.returncode == 0, done.stderr
    out = Home(home).reports / "paper-urban-e2-t100"
    report = out / "report.md"
    assert f"report {report}" in done.stdout and "SUMO's driver driven" in done.stdout
    text = report.read_text()
    assert "2 runs per arm x 2 training episodes (2 iterations x 1 episodes) of at most 100 ticks" in text
    assert "does not use the paper's budget" in text and "### Conclusion" in text
    assert "lfppo and ppo" in text or "lfppo's held-out success" in text  # the generated sentence
    for number in ("2", "3", "4"):
        assert f"### Table {number}" in text
    assert text.count("| paper: PPO | paper: LFPPO |") == 3
    t2, t3, t4 = (_table(out / f"table1-table{n}.csv") for n in ("2", "3", "4"))
    for arm in ARMS:
        for metric in ("success", "success_iqm", "success_per_run", "collision", "reward", "entropy", "policy_loss"):
            assert math.isfinite(_value(t2, metric, arm))
        for metric in ("train_s", "iteration_s", "update_s", "train_ratio"):
            assert math.isfinite(_value(t3, metric, arm))
    for arm in (*ARMS, "sumo"):  # SUMO's driver stands in the held-out tables
        assert math.isfinite(_value(t2, "success", arm)) and math.isfinite(_value(t2, "reward", arm))
        shares = [_value(t4, f"share_{c}", arm) for c in TTC_CLASSES]
        assert sum(shares) == pytest.approx(1.0)
        for metric in ("jerk_mean", "jerk_min", "jerk_max", "emergency_brakes"):
            assert math.isfinite(_value(t4, metric, arm))
    assert _value(t3, "train_ratio", "ppo") == pytest.approx(1.0)
    assert float(next(r for r in t2 if r["metric"] == "success" and r["arm"] == "lfppo")["paper"]) == 0.99
    stats = _table(out / "table1-stats.csv")
    assert {(r["metric"], r["arm"]) for r in stats} >= {("success_difference", "lfppo-ppo"),
                                                          ("probability_of_improvement", "lfppo-ppo")}
    assert all(math.isfinite(float(r["value"])) for r in stats)
    for fig in FIGURES:
        png = out / f"table1-{fig}.png"
        assert png.stat().st_size > 1000 and f"]({png.name})" in text
    again = run_protocol(Home(home), ProtocolConfig(runs=2, episodes_per_run=2, eval_episodes=2, max_steps=100,
                                                    scenarios=("urban",)), report=False)
    (result,) = again.results
    assert result.compare.trained == [] and len(result.compare.skipped) == 6 and not result.reference_driven
