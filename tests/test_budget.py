"""Budgets that reproduce: a tick budget gives the same weights on a busy machine and a quiet one, a budget flag
is never capped by a default, and the learning curve's val points sit on the iterations' rows."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
import torch

from drivelog.store.home import Home
from drivelog.train.base.run_config import TrainConfig, train_session
from drivelog.train.evaluation import curve
from drivelog.train.evaluation.curve import curve_due, curve_points, time_to
from drivelog.train.trainer import Trainer
from tests.support import run_cli

_SPIN = "import time\nend = time.monotonic() + 600\nwhile time.monotonic() < end:\n    pass\n"


def _tiny(run_name: str, **fields: object) -> TrainConfig:
    values: dict[str, object] = {"ticks": 150, "episodes_per_iteration": 2, "envs": 1, "seed": 4,
                                 "session": train_session(max_steps=30), "index_after": False,
                                 "run_name": run_name, **fields}
    return TrainConfig(**values)  # type: ignore[arg-type]


def test_the_same_tick_budget_and_seed_give_the_same_weights_with_a_busy_core(tmp_path: Path) -> None:
    """The schedule runs over ticks: a run beside a process that keeps a core busy (slower iterations) ends with
    the weights of the same run on a quiet machine, bit for bit; wall time is no input, not even with a
    --minutes stop that is not reached (it once moved the learning rate's annealing)."""
    quiet = Trainer(Home(tmp_path / "quiet"), _tiny("quiet", minutes=500.0)).run()
    spinners = [subprocess.Popen([sys.executable, "-c", _SPIN]) for _ in range(2)]
    try:
        busy = Trainer(Home(tmp_path / "busy"), _tiny("busy", minutes=500.0)).run()
    finally:
        for p in spinners:
            p.kill()
            p.wait()
    assert busy.iterations == quiet.iterations >= 2
    assert [r["total_ticks"] for r in busy.rows] == [r["total_ticks"] for r in quiet.rows]
    assert busy.state_hash == quiet.state_hash
    other_seed = Trainer(Home(tmp_path / "other"), _tiny("other", seed=5)).run()
    assert other_seed.state_hash != quiet.state_hash  # the hash tells runs apart


def test_a_budget_flag_is_never_capped_by_a_default(tmp_path: Path) -> None:
    """``--ticks`` alone, or ``--minutes`` alone, leaves no iteration cap; ``--ticks`` with ``--iterations`` is
    refused (one line, exit 2)."""
    from drivelog.cli import build_parser
    from drivelog.commands._flags import build
    from drivelog.train.base.run_config import DEFAULT_TICKS

    parser = build_parser()
    for argv, ticks in ((["train", "--ticks", "50000000"], 50_000_000), (["train", "--minutes", "90"], DEFAULT_TICKS)):
        args = parser.parse_args(argv)
        config = build(TrainConfig, args, skip=("ppo", "levy", "session"))
        assert config.iterations is None and config.budget.ticks == ticks and config.budget.iterations is None
    both = run_cli("train", "--home", str(tmp_path), "--ticks", "100", "--iterations", "3")
    assert both.returncode == 2 and "--ticks" in both.stderr and len(both.stderr.strip().splitlines()) == 1


def test_the_curve_evaluates_on_val_off_the_clock(tmp_path: Path) -> None:
    """With --curve-episodes, every --curve-every of the budget (and at its end) a row carries the greedy val
    success and SUMO's on the same episodes; the evaluation's seconds are not in the iteration's wall_s."""
    home = Home(tmp_path)
    config = _tiny("curved", ticks=120, curve_episodes=2, curve_every=0.5)
    result = Trainer(home, config).run()
    points = curve_points(result.rows)
    assert len(points) == 2 and points[-1].iteration == result.iterations  # the middle and the end
    assert all(0.0 <= p.success <= 1.0 and 0.0 <= p.expert <= 1.0 for p in points)
    marked = [r for r in result.rows if r.get("val_success") is not None]
    assert all(r["val_s"] > 0 and r["val_eval_id"].startswith("curved-curve-i") for r in marked)
    table = pq.read_table(home.tables / "train_iterations" / "curved.parquet").to_pylist()
    assert [r["val_success"] for r in table if r["val_success"] is not None] == [p.success for p in points]
    evals = {p.name for p in (home.tables / "evaluations").glob("*.parquet")}
    assert any(n.startswith("curve-sumo-val-") for n in evals) and len(evals) == 3  # the expert once


def test_runs_started_together_share_one_expert_evaluation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two trainers that start at once in one home need SUMO's curve figure: the first evaluates it, the second
    waits for it and reads its rows (it was refused, 'being written by another drivelog process', and its run
    never started). The evaluation is a stand-in here that holds the first caller until the test lets go."""
    written: dict[str, list[dict[str, Any]]] = {}
    entered = [threading.Event(), threading.Event()]
    let_go = threading.Event()

    def fake_evaluate(home: Home, config: Any, **_: Any) -> Any:
        calls = sum(e.is_set() for e in entered)
        entered[min(calls, 1)].set()
        let_go.wait(30)
        written[config.eval_id] = [{"success": i % 2 == 0} for i in range(config.episodes)]
        return type("Result", (), {"rows": written[config.eval_id]})()

    monkeypatch.setattr(curve, "evaluate", fake_evaluate)
    monkeypatch.setattr(curve, "read_rows", lambda home, eval_id: list(written.get(eval_id, [])))
    home, got, errors = Home(tmp_path), [], []

    def one_run() -> None:
        try:
            got.append(curve.expert_success(home, 4, 60))
        except Exception as exc:  # noqa: BLE001  (the refusal the test rules out)
            errors.append(exc)

    first = threading.Thread(target=one_run)
    first.start()
    assert entered[0].wait(30)  # the first run is evaluating
    second = threading.Thread(target=one_run)
    second.start()
    second_evaluated = entered[1].wait(2)  # it must not: it waits on the lock (the wait bounds a failing run)
    let_go.set()
    first.join(30)
    second.join(30)
    assert not errors and not second_evaluated and got == [0.5, 0.5]


def test_time_to_target_is_the_first_point_within_five_points_of_the_expert() -> None:
    rows = [{"iteration": i + 1, "total_ticks": 1000 * (i + 1), "wall_s": 60.0, "val_success": s,
             "val_expert_success": 0.9} for i, s in enumerate((0.5, None, 0.84, 0.86, 0.95))]
    points = curve_points(rows)
    assert [p.iteration for p in points] == [1, 3, 4, 5]
    hit = time_to(points)
    assert hit is not None and hit.iteration == 4 and hit.ticks == 4000 and hit.minutes == 4.0
    assert time_to(points, bar=0.99) is None
    assert curve_due(0.05, 0.12, 0.1) and not curve_due(0.12, 0.18, 0.1) and curve_due(0.95, 1.0, 0.1)


def test_a_tick_budget_run_resumed_midway_ends_where_the_uninterrupted_one_ends(tmp_path: Path) -> None:
    """The schedules' position is the ticks already recorded: a run stopped after two iterations and resumed
    (the budget taken from its checkpoint) ends with the uninterrupted run's weights and rows."""
    full = Trainer(Home(tmp_path / "full"), _tiny("whole", assist=1.0, assist_until=0.5)).run()
    home = Home(tmp_path / "part")
    first = Trainer(home, _tiny("whole", assist=1.0, assist_until=0.5))
    try:
        first.iterate()
        first.iterate()
    finally:
        first.close()
    checkpoint = home.root / "checkpoints" / "whole" / "iter-0002.pt"
    resumed = Trainer(home, TrainConfig(envs=1, index_after=False), resume=checkpoint).run()
    assert resumed.state_hash == full.state_hash and resumed.iterations == full.iterations > 2
    assert [(r["total_ticks"], r["assist"]) for r in resumed.rows] == [(r["total_ticks"], r["assist"])
                                                                      for r in full.rows]


def test_a_run_that_died_during_a_curve_evaluation_evaluates_that_point_when_resumed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The checkpoint is saved before the curve evaluation it made due: a process killed during the evaluation
    leaves a checkpoint without the point, and the resumed run evaluates it before its next iteration."""
    calls: list[int] = []

    def dies(checkpoint: Path, iteration: int) -> dict[str, object]:
        raise KeyboardInterrupt  # the process killed while it evaluates

    def probe(checkpoint: Path, iteration: int) -> dict[str, object]:
        assert checkpoint.name == f"iter-{iteration:04d}.pt" and checkpoint.exists()
        calls.append(iteration)
        return {"val_success": 0.5, "val_expert_success": 0.9, "val_eval_id": f"c{iteration}", "val_s": 0.0}

    home = Home(tmp_path)
    config = _tiny("curved", curve_episodes=2, curve_every=0.5)  # 60 ticks an iteration: due at 2 (0.8) and 3
    monkeypatch.setattr(Trainer, "_curve_probe", lambda self: dies)
    first = Trainer(home, config)
    try:
        first.iterate()
        with pytest.raises(KeyboardInterrupt):
            first.iterate()
    finally:
        first.close()
    checkpoint = home.root / "checkpoints" / "curved" / "iter-0002.pt"
    assert checkpoint.exists() and "val_success" not in torch.load(checkpoint, weights_only=False)["history"][-1]
    monkeypatch.setattr(Trainer, "_curve_probe", lambda self: probe)
    resumed = Trainer(home, TrainConfig(envs=1, index_after=False), resume=checkpoint).run()
    assert calls == [2, 3] and resumed.iterations == 3
    assert [r.get("val_success") for r in resumed.rows] == [None, 0.5, 0.5]
    assert [p.iteration for p in curve_points(resumed.rows)] == [2, 3]
