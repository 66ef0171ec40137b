"""Evaluation: held-out seeds only, recorded and indexed runs, the evaluations view, eval --replay, demo hook."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivelog.errors import UsageError
from drivelog.ingest.sim.session import SessionConfig
from drivelog.replay.source import RunSource, Selection
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.query import open_store
from drivelog.train.base.run_config import train_session
from drivelog.train.base.seeds import EVAL_RUN_SEED_BASE, TRAIN_RUN_SEEDS, is_training_run_seed
from drivelog.train.core.config import PPOConfig
from drivelog.train.evaluation.evaluate import EvalConfig, evaluate, held_out_run_seeds, read_rows, summarize
from drivelog.train.trainer import TrainConfig, Trainer
from tests.support import record_run, run_cli

TICKS = 40


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Home, Path]:
    """A data home with one tiny indexed training run (1 iteration x 2 episodes x 40 ticks) and its checkpoint."""
    home = Home(tmp_path_factory.mktemp("eval") / "home")
    config = TrainConfig(algo="lfppo", iterations=1, episodes_per_iteration=2, session=train_session(max_steps=TICKS), seed=3,
                         run_name="tiny-lfppo", ppo=PPOConfig(lr=1e-3))
    result = Trainer(home, config, index=True).run()
    return home, result.checkpoint


def test_held_out_range_refuses_training_seeds() -> None:
    seeds = held_out_run_seeds(0, 2500)
    assert seeds == (EVAL_RUN_SEED_BASE, EVAL_RUN_SEED_BASE + 1, EVAL_RUN_SEED_BASE + 2)
    assert not any(is_training_run_seed(s) for s in seeds)
    for bad in (-1, -EVAL_RUN_SEED_BASE, 600_000):
        with pytest.raises(UsageError) as err:
            held_out_run_seeds(bad, 10)
        assert err.value.flag == "--seed-base"
    with pytest.raises(UsageError, match="seed-base"):
        EvalConfig(checkpoint=Path("x.pt"), seed_base=-5)


def test_the_splits_never_overlap_each_other_or_training() -> None:
    """val and test are disjoint ranges above every training run seed; an evaluation stays inside its split,
    and every episode seed of both fits SUMO's 32-bit seed."""
    from drivelog.train.base.seeds import MAX_EPISODE_SEED, SPLITS, split_of

    (v0, v1), (t0, t1) = SPLITS["val"], SPLITS["test"]
    assert TRAIN_RUN_SEEDS <= v0 < v1 <= t0 < t1 and (t1 - 1) * 1000 + 999 <= MAX_EPISODE_SEED
    assert split_of(v0) == "val" and split_of(v1 - 1) == "val" and split_of(t0) == "test"
    assert split_of(TRAIN_RUN_SEEDS - 1) is None and split_of(t1) is None
    val, test = held_out_run_seeds(0, 1000, "val"), held_out_run_seeds(0, 1000, "test")
    assert val == (v0, v0 + 1) and test == (t0, t0 + 1)
    assert {split_of(s) for s in val} == {"val"} and {split_of(s) for s in test} == {"test"}
    last_val = v1 - v0 - 1
    assert held_out_run_seeds(last_val, 10, "val") == (v1 - 1,)
    for split, base in (("val", last_val + 1), ("test", t1 - t0)):
        with pytest.raises(UsageError, match="split") as err:
            held_out_run_seeds(base, 10, split)  # would run into test, or past SUMO's largest seed
        assert err.value.flag == "--seed-base"
    with pytest.raises(UsageError) as err:
        EvalConfig(driver="sumo", split="train")  # type: ignore[arg-type]
    assert err.value.flag == "--split"


def test_evaluation_never_uses_a_training_seed(trained: tuple[Home, Path]) -> None:
    home, ckpt = trained
    result = evaluate(home, EvalConfig(checkpoint=ckpt, episodes=2, session=SessionConfig(max_steps=TICKS), seed_base=7),
                      index=True)
    assert len(result.rows) == 2 and read_rows(home, result.eval_id) == result.rows
    with open_store(home) as store:
        train_seeds = set(store.sql("SELECT seed FROM episodes WHERE run_id LIKE 'tiny-lfppo-%'").column(0).to_pylist())
        eval_seeds = store.sql("SELECT seed FROM episodes WHERE run_id LIKE 'eval-%'").column(0).to_pylist()
        view = store.sql("SELECT eval_id, algo, train_seed, seed, outcome, steps FROM evaluations "
                         "ORDER BY episode").to_pylist()
    assert len(train_seeds) == 2 and all(s < TRAIN_RUN_SEEDS * 1000 for s in train_seeds)
    assert sorted(eval_seeds) == [(EVAL_RUN_SEED_BASE + 7) * 1000, (EVAL_RUN_SEED_BASE + 7) * 1000 + 1]
    assert not train_seeds & set(eval_seeds)
    assert [r["seed"] for r in view] == sorted(eval_seeds)
    assert {r["algo"] for r in view} == {"lfppo"} and {r["train_seed"] for r in view} == {3}
    assert all(r["steps"] <= TICKS + 1 for r in view)
    summary = summarize(result.rows)
    assert summary.episodes == 2 and 0.0 <= summary.success.low <= summary.success.high <= 1.0
    assert sum(count for count, _, _ in summary.ttc_classes.values()) == 2
    again = evaluate(home, EvalConfig(checkpoint=ckpt, episodes=2, session=SessionConfig(max_steps=TICKS), seed_base=7,
                                       overwrite=True))
    strip = [{k: v for k, v in r.items() if k != "created_at"} for r in again.rows]
    assert strip == [{k: v for k, v in r.items() if k != "created_at"} for r in result.rows]  # deterministic


def test_eval_cli_prints_intervals(trained: tuple[Home, Path]) -> None:
    home, ckpt = trained
    done = run_cli("eval", "--home", str(home.root), "--checkpoint", str(ckpt), "--episodes", "2",
                   "--max-steps", str(TICKS), "--seed-base", "9", "--quiet")
    assert done.returncode == 0, done.stderr
    for text in ("success", "Wilson 95%", "collisions", "near_miss", "mean |jerk|", "emergency brakes per episode",
                 "reward per episode", "evaluations"):
        assert text in done.stdout
    bad = run_cli("eval", "--home", str(home.root), "--checkpoint", str(ckpt), "--seed-base", "-1")
    assert bad.returncode == 2 and "--seed-base" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_eval_on_the_test_split_stores_the_split_and_counts_the_looks(trained: tuple[Home, Path]) -> None:
    from drivelog.train.base.seeds import SPLITS

    home, ckpt = trained
    args = ("eval", "--home", str(home.root), "--checkpoint", str(ckpt), "--episodes", "1", "--max-steps", str(TICKS),
            "--quiet", "--split", "test")
    first = run_cli(*args)
    assert first.returncode == 0, first.stderr
    assert "held-out test episodes" in first.stdout and "evaluation 1 of these weights on the test split" in first.stderr
    second = run_cli(*args, "--eval-id", "second-look")
    assert "evaluation 2 of these weights on the test split" in second.stderr
    on_val = run_cli(*args[:-2], "--eval-id", "val-look")  # no --split: val, the default; not a test look
    assert on_val.returncode == 0 and "test split" not in on_val.stderr, on_val.stderr
    with open_store(home) as store:
        rows = store.sql("SELECT eval_id, split, run_seed FROM evaluations WHERE split = 'test' "
                         "ORDER BY eval_id").to_pylist()
        val = store.sql("SELECT split, run_seed FROM evaluations WHERE eval_id = 'val-look'").to_pylist()
    assert [r["run_seed"] for r in rows] == [SPLITS["test"][0]] * 2 and "-test-b0-" in rows[0]["eval_id"]
    assert val == [{"split": "val", "run_seed": SPLITS["val"][0]}]


def test_replay_resimulates_the_same_traffic(trained: tuple[Home, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    from drivelog.train.evaluation.resim import (
        read_recorded,
        resimulate,
        side_by_side,
        write_side_by_side_view,
    )

    home, ckpt = trained
    recorded = record_run(home.root, driver="idm", seed=11, episodes=2, max_steps=TICKS, run_id="idm-run")
    resim = resimulate(home, ckpt, "idm-run", episodes=[1], index=True)
    assert resim.same_traffic and resim.episodes == [1]
    new = read_recorded(resim.new_path)
    assert new.starts[1]["seed"] == recorded.episodes[1].seed == 11_001
    assert new.starts[1]["ego_from"] == resim.original.starts[1]["ego_from"]
    assert new.routes[1] == resim.original.routes[1]
    assert new.run_start["episodes_played"] == [1] and "episodes_played" not in resim.original.run_start
    with RunSource(resim.new_path, Selection(channels=(Channel.EVENTS,))) as source:
        run_end = [rec.record for rec in source if rec.record.kind == "run_end"]  # type: ignore[union-attr]
    assert [e.episode for e in run_end] == [1]  # the episode it played, not its position (0)
    lines = side_by_side(resim)
    assert len(lines) == 4 and "idm" in lines[2] and "policy" in lines[3]
    monkeypatch.setenv("RERUN", "on")
    out, prefixes = write_side_by_side_view(home, resim)
    assert out.is_file() and out.stat().st_size > 0 and prefixes[0] == "idm-run"
    with pytest.raises(UsageError, match="episodes"):
        resimulate(home, ckpt, "idm-run", episodes=[5])


def test_demo_eval_hook(trained: tuple[Home, Path]) -> None:
    from drivelog.train.evaluation.evaluate import demo_eval

    home, ckpt = trained
    lines = demo_eval(home, ckpt, "urban")
    assert any("success" in line for line in lines)
    report = home.reports / "demo" / "eval.md"
    assert report.is_file() and any(str(report) in line for line in lines)


def test_an_existing_eval_id_is_refused_unless_overwrite(tmp_path: Path) -> None:
    """Re-running an evaluation under an id that exists replaces nothing: exit 2, one line naming --eval-id,
    the rows and the run file byte-for-byte as they were; --overwrite redoes it."""
    args = ("eval", "--driver", "idm", "--home", str(tmp_path), "--episodes", "1", "--max-steps", "30",
            "--eval-id", "same", "--quiet")
    assert run_cli(*args).returncode == 0
    table, run = tmp_path / "tables" / "evaluations" / "same.parquet", tmp_path / "runs" / "same-r0.mcap"
    before = (table.read_bytes(), run.read_bytes())
    again = run_cli(*args)
    assert again.returncode == 2
    lines = again.stderr.strip().splitlines()
    assert len(lines) == 1 and "--eval-id" in lines[0] and "--overwrite" in lines[0], again.stderr
    assert str(tmp_path) not in lines[0]  # paths inside the home are shown relative to it
    assert (table.read_bytes(), run.read_bytes()) == before
    assert run_cli(*args, "--overwrite").returncode == 0
    assert len(read_rows(Home(tmp_path), "same")) == 1
