"""Training from the simulator: determinism, resume, recorded rollouts, checkpoints, metrics rows, learning."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import duckdb
import pytest
import torch

from drivelog.ingest.sim.session import SessionConfig
from drivelog.ingest.sim.shaping import OBS_DIM
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RunFile
from drivelog.train.base.checkpoints import resolve_resume
from drivelog.train.base.iterations import COLUMNS, TABLE
from drivelog.train.base.run_config import SimConfig, TrainConfig, train_session
from drivelog.train.base.seeds import EVAL_RUN_SEED_BASE, TRAIN_RUN_SEEDS, rollout_run_seed
from drivelog.train.core.config import PPOConfig
from drivelog.train.core.policy import ActorCritic, load_checkpoint, state_hash
from drivelog.train.core.policy_driver import PolicyDriver, load_policy_driver
from drivelog.train.demo import demo_train
from drivelog.train.sources.rollout import PolicySnapshot, RolloutPart, TransitionCollector, to_batch
from drivelog.train.sources.sim import SimSource
from drivelog.train.trainer import Trainer, TrainResult

from .support import assert_learned_beats_random, run_cli

torch.set_num_threads(1)

TINY = TrainConfig(algo="lfppo", iterations=2, episodes_per_iteration=2, session=train_session(max_steps=60), seed=5, envs=1,
                   ppo=PPOConfig(lr=3e-4))
TINY_FLAGS = ("--algo", "lfppo", "--episodes-per-iteration", "2", "--max-steps", "60", "--seed", "5",
              "--lr", "3e-4", "--envs", "1", "--quiet")
BATCH_FIELDS = ("obs", "actions", "behaviour_logprobs", "rewards", "terminated", "truncated", "values",
                "next_values")


INDEXED: list[tuple[Path, list[Path]]] = []


def fake_indexer(home: Home, paths: object) -> None:
    INDEXED.append((home.root, list(paths)))  # type: ignore[call-overload]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Home, TrainResult]:
    home = Home(tmp_path_factory.mktemp("tiny"))
    with pytest.MonkeyPatch.context() as patch:  # the trainer imports the indexer where it indexes
        patch.setattr("drivelog.store.indexer.index_runs", fake_indexer)
        return home, Trainer(home, TINY, index=True).run()


def snapshot_of(seed: int = 0) -> PolicySnapshot:
    state = ActorCritic(OBS_DIM, 8, 128, seed=seed).state_dict()
    return PolicySnapshot(state=state, policy_version=3, version=state_hash(state)[:12])


def test_same_seed_twice_gives_identical_weights(tiny, tmp_path: Path) -> None:
    _home, first = tiny
    again = Trainer(Home(tmp_path / "again"), TINY).run()
    assert again.state_hash == first.state_hash
    assert [r["return_mean"] for r in again.rows] == [r["return_mean"] for r in first.rows]
    other = Trainer(Home(tmp_path / "other"), replace(TINY, seed=6, iterations=1)).run()
    assert other.rows[0]["state_hash"] != first.rows[0]["state_hash"]


def test_resumed_run_ends_bit_identical_to_the_uninterrupted_one(tiny, tmp_path: Path) -> None:
    _home, full = tiny
    home = Home(tmp_path / "resume")
    Trainer(home, replace(TINY, iterations=1)).run()
    checkpoint = resolve_resume(home, "latest", TINY)
    assert checkpoint.name == "iter-0001.pt"
    resumed = Trainer(home, TINY, resume=checkpoint)
    assert resumed.iteration == 1
    result = resumed.run()
    assert result.state_hash == full.state_hash and result.iterations == 2
    assert [r["state_hash"] for r in result.rows] == [r["state_hash"] for r in full.rows]


def test_cli_trains_resumes_and_matches_the_api(tiny, tmp_path: Path) -> None:
    _home, full = tiny
    home = str(tmp_path / "cli")
    first = run_cli("train", "--home", home, "--iterations", "1", *TINY_FLAGS)
    assert first.returncode == 0, first.stderr
    second = run_cli("train", "--home", home, "--iterations", "2", "--resume", *TINY_FLAGS)
    assert second.returncode == 0, second.stderr
    assert "resuming" in second.stderr and f"weights {full.state_hash}" in second.stdout
    for flags, needle in ((("--source", "kafka"), "--source"), (("--source", "tape"), "--source"),
                          (("--envs", "0"), "--envs"), (("--iterations", "0"), "--iterations"),
                          (("--resume", "no-such-run"), "--resume")):
        bad = run_cli("train", "--home", home, *flags, "--quiet")
        assert bad.returncode == 2 and needle in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_checkpoints_hold_model_config_versions_and_drive_as_policies(tiny) -> None:
    home, result = tiny
    names = sorted(p.name for p in (home.checkpoints / result.train_run).iterdir())
    assert names == ["iter-0000.pt", "iter-0001.pt", "iter-0002.pt"]
    payload = load_checkpoint(result.checkpoint)
    assert {"model", "config", "versions", "state_hash", "learner", "iteration", "history"} <= set(payload)
    assert payload["state_hash"] == result.state_hash and payload["iteration"] == 2
    assert set(payload["versions"]) >= {"drivelog", "torch"}
    assert TrainConfig.from_dict(payload["config"]) == replace(TINY, run_name=result.train_run)
    driver = load_policy_driver(result.checkpoint)
    assert (driver.name, driver.version, driver.policy_version) == ("policy", result.state_hash[:12], 2)
    ego = codec.Ego(episode=0, step=0, sim_time_ns=0, obs=[0.1] * OBS_DIM)
    greedy = driver.act(ego)
    assert greedy.logprob == 0.0 and greedy == driver.act(ego)  # deterministic: probability 1
    sampler = load_policy_driver(result.checkpoint, mode="sample", sample_seed=9)
    sampler.reset(1234)
    first = [sampler.act(ego) for _ in range(20)]
    sampler.reset(1234)
    assert first == [sampler.act(ego) for _ in range(20)] and all(d.logprob < 0 for d in first)


def test_every_iteration_is_a_row_of_train_iterations(tiny) -> None:
    home, result = tiny
    glob = str(home.tables / TABLE / "*.parquet")
    con = duckdb.connect()
    rel = con.sql(f"SELECT * FROM read_parquet('{glob}', union_by_name = true) ORDER BY iteration")
    assert tuple(rel.columns) == COLUMNS
    rows = [dict(zip(rel.columns, r, strict=True)) for r in rel.fetchall()]
    assert [r["iteration"] for r in rows] == [1, 2] and [r["policy_version"] for r in rows] == [0, 1]
    runs = sorted(p.stem for p in home.runs.glob("*.mcap"))
    assert [i for r in rows for i in r["rollout_run_ids"]] == runs
    assert runs == [f"{result.train_run}-i0000-e00", f"{result.train_run}-i0001-e00"]
    for r in rows:
        assert (home.root / r["checkpoint"]).is_file() and r["episodes"] == 2 and r["env_steps"] > 0
        assert r["wall_s"] > 0 and r["steps_per_s"] > 0 and 0 <= r["success_rate"] <= 1
        assert r["entropy"] > 0 and r["levy_lambda"] == 1.5
    assert rows[1]["levy_beta"] == pytest.approx(rows[0]["levy_beta"] * 0.95)
    assert rows[-1]["state_hash"] == result.state_hash
    assert INDEXED == [(home.root, [home.run_file(run)]) for run in runs]  # each iteration's runs, once


def test_index_after_off_keeps_an_indexing_trainer_from_indexing(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    called: list[object] = []
    monkeypatch.setattr("drivelog.store.indexer.index_runs", lambda *a: called.append(a))
    config = replace(TINY, iterations=1, episodes_per_iteration=1, index_after=False)
    Trainer(Home(tmp_path), config, index=True).run()
    assert called == [] and len(list(Home(tmp_path).runs.glob("*.mcap"))) == 1


def test_the_batch_is_exactly_what_the_rollout_recorded(tmp_path: Path) -> None:
    snap = snapshot_of()
    config = SimConfig(home=tmp_path, scenario="urban", train_run="t", seed=3,
                       session=SessionConfig(max_steps=50), episodes=2)
    rollout = SimSource(config, start_iteration=4).next_batch(snap)
    assert rollout.run_ids == ["t-i0004-e00"] and len(rollout.episodes) == 2
    collector = TransitionCollector(PolicyDriver(ActorCritic(OBS_DIM, 8, 128, seed=0), policy_version=3).value_of)
    with RunFile(rollout.run_paths[0]) as rf:
        info = rf.run_info()
        for _channel, rec in rf.records([Channel.EGO]):
            assert isinstance(rec, codec.Ego)
            assert rec.policy_version == (3 if rec.action >= 0 else -1)
            collector.add(rec)
    assert info["driver_name"] == "policy" and info["driver_version"] == snap.version
    assert info["seed"] == rollout_run_seed(3, 4, 0)
    from_file = to_batch([_part(collector)])
    for name in BATCH_FIELDS:
        assert torch.equal(getattr(from_file, name), getattr(rollout.batch, name)), name


def _part(collector: TransitionCollector) -> RolloutPart:
    return RolloutPart(run_id="", path=None, **collector.arrays(), episodes=[], ticks=0, wall_s=0.0)


def test_worker_processes_give_the_same_batch_as_one_process(tmp_path: Path) -> None:
    snap = snapshot_of(1)
    base = SimConfig(home=tmp_path / "a", scenario="urban", train_run="w", seed=2,
                     session=SessionConfig(max_steps=40), envs=2, episodes=3)
    with SimSource(base) as pooled:
        assert base.use_processes
        parallel = pooled.next_batch(snap)
    serial = SimSource(replace(base, home=tmp_path / "b", processes=False)).next_batch(snap)
    assert parallel.run_ids == serial.run_ids == ["w-i0000-e00", "w-i0000-e01"]
    assert [e.seed for e in parallel.episodes] == [e.seed for e in serial.episodes]
    assert len(parallel.episodes) == 3 and base.env_episodes == (2, 1)
    for name in BATCH_FIELDS:
        assert torch.equal(getattr(parallel.batch, name), getattr(serial.batch, name)), name


def test_training_seeds_stay_out_of_the_evaluation_range() -> None:
    seeds = {rollout_run_seed(s, i, e) for s in (0, 1, 99) for i in range(2000) for e in range(4)}
    assert len(seeds) == 3 * 2000 * 4 and max(seeds) < TRAIN_RUN_SEEDS <= EVAL_RUN_SEED_BASE


LEARN = TrainConfig(algo="ppo", iterations=12, episodes_per_iteration=4, seed=1, envs=1,
                    session=train_session(max_steps=200, decision_ticks=2, guard="none"), assist=0.0, index_after=False,
                    ppo=PPOConfig(lr=1e-3))
"""CI budget: 12 iterations x 4 episodes of 200 ticks (10 s of driving) at a decision every 2 ticks (~4,800
decisions), no curriculum, unguarded: under the ``sumo`` guard SUMO's checks already keep a random driver off
leaders and red lights, so 10 s of driving leave too little for a learner to gain over it at this budget
(0.126 against random's 0.113, under the 0.015 margin)."""


@pytest.mark.slow
@pytest.mark.parametrize("lr", [1e-3, 1e-12])
def test_ppo_learns_to_cover_more_route_than_random(tmp_path: Path, lr: float) -> None:
    """Route completion in 10 s of held-out urban driving: the trained policy covers more of its route than a
    uniform-random one by a margin; the same run with a no-op learner (lr 1e-12) stays at the random level."""
    home = Home(tmp_path)
    result = Trainer(home, replace(LEARN, ppo=PPOConfig(lr=lr))).run()
    policy = load_policy_driver(result.checkpoint, mode="sample", sample_seed=1)
    assert_learned_beats_random(home, policy, lr, SessionConfig(
        max_steps=200, decision_ticks=LEARN.session.decision_ticks, guard=LEARN.session.guard))


def test_demo_hook_trains_a_few_lfppo_iterations(tmp_path: Path) -> None:
    home = Home(tmp_path)
    checkpoint, lines = demo_train(home, "urban", 7)
    assert checkpoint.is_file() and checkpoint.name == "iter-0003.pt"
    assert load_checkpoint(checkpoint)["algo"] == "lfppo"
    assert len(lines) == 6 and "policy:" in lines[-1] and len(list(home.runs.glob("*.mcap"))) == 3


def test_rollouts_are_indexed_and_rows_reach_the_sql_view(tmp_path: Path) -> None:
    from drivelog.store import query

    home = Home(tmp_path)
    result = Trainer(home, replace(TINY, iterations=1), index=True).run()
    with query.open_store(home) as store:
        rows = store.sql("SELECT iteration, rollout_run_ids, policy_hash FROM train_iterations").to_pylist()
        runs = store.sql("SELECT run_id, driver_version FROM runs").to_pylist()
    run_id = f"{result.train_run}-i0000-e00"
    assert rows == [{"iteration": 1, "rollout_run_ids": [run_id], "policy_hash": runs[0]["driver_version"]}]
    assert [r["run_id"] for r in runs] == [run_id]


def test_a_truncated_episode_is_bootstrapped_when_the_arrays_are_taken() -> None:
    """The collector values a truncated episode's final observation in ``arrays()`` (on the caller's thread: the
    recorder feeds ``on_tick`` from its writer thread), with the same critic call, and a terminated one not at all."""
    import threading

    calls: list[tuple[float, str]] = []

    def bootstrap(obs: object) -> float:
        calls.append((float(obs[0]), threading.current_thread().name))  # type: ignore[index]
        return 7.5

    def ego(episode: int, step: int, *, held: bool = False, end: str = "") -> codec.Ego:
        return codec.Ego(episode=episode, step=step, sim_time_ns=0, obs=[float(10 * episode + step)] * OBS_DIM,
                         action=-1 if end else 2, behaviour_logprob=math.nan if held or end else -1.0,
                         value=math.nan if held or end else 0.5, reward=1.0, action_held=held,
                         truncated=end == "truncated", terminated=end == "terminated")

    collector = TransitionCollector(bootstrap)
    worker = threading.Thread(target=lambda: [collector.add(e) for e in (
        ego(0, 0), ego(0, 1, held=True), ego(0, 2, end="truncated"), ego(1, 0), ego(1, 1, end="terminated"))],
        name="writer")
    worker.start()
    worker.join()
    assert calls == []  # nothing valued while the ticks arrive
    arrays = collector.arrays()
    assert calls == [(2.0, threading.current_thread().name)]  # episode 0's final observation, here
    assert arrays["next_values"].tolist() == [7.5, 0.0] and arrays["truncated"].tolist() == [True, False]
    assert collector.arrays()["next_values"].tolist() == [7.5, 0.0] and len(calls) == 1


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.data) for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def test_a_rollout_prepared_during_the_update_gives_the_same_batches_and_files(tmp_path: Path, monkeypatch) -> None:
    from drivelog.train import env as train_env
    from drivelog.train.sources import sim

    given: list[bool] = []
    run_rollout = sim.run_rollout
    monkeypatch.setattr(sim, "run_rollout", lambda task, session=None: (given.append(session is not None),
                                                                         run_rollout(task, session))[1])
    snap = snapshot_of(2)
    base = SimConfig(home=tmp_path / "a", scenario="urban", train_run="p", seed=4,
                     session=SessionConfig(max_steps=40), episodes=2)

    def play(config: SimConfig, *, env_between: bool = False) -> list:
        with SimSource(config) as source:
            rollouts = [source.next_batch(snap), source.next_batch(snap)]
            if env_between:  # another simulation in this process takes the slot: the prepared one yields it
                with train_env.DriveEnv(train_env.EnvConfig.of(max_steps=20), networks_dir=config.home / "networks") as e:
                    e.reset(seed=1)
                    e.step(0)
            rollouts.append(source.next_batch(snap))
            return rollouts

    ahead = play(base)
    assert given == [False, True, True]  # iteration 0 opens its own; 1 and 2 were prepared during the "update"
    given.clear()
    fresh = play(replace(base, home=tmp_path / "b", prepare_ahead=False))
    assert given == [False, False, False]
    given.clear()
    yielded = play(replace(base, home=tmp_path / "c"), env_between=True)
    assert given == [False, True, False]
    for a, f, y in zip(ahead, fresh, yielded):
        assert a.run_ids == f.run_ids == y.run_ids
        for name in BATCH_FIELDS:
            assert torch.equal(getattr(a.batch, name), getattr(f.batch, name)), name
            assert torch.equal(getattr(y.batch, name), getattr(f.batch, name)), name
        assert _messages(a.run_paths[0]) == _messages(f.run_paths[0]) == _messages(y.run_paths[0])


def test_init_refuses_a_checkpoint_of_another_action_set(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 33: an ``accel`` checkpoint loaded into a ``skills`` run silently (both have 8 outputs, meaning other
    actions). Now one line naming --init, exit 2, nothing trained; the same set is taken."""
    from drivelog.cli import main
    from drivelog.ingest.sim.shaping import N_ACTIONS
    from drivelog.train.core.policy import save_checkpoint
    from drivelog.train.offline.lineage import load_init

    ckpt = tmp_path / "accel.pt"
    save_checkpoint(ckpt, ActorCritic(OBS_DIM, N_ACTIONS, 16, seed=1),
                    {"algo": "ppo", "decision_ticks": 10, "action_set": "accel"}, {"train_run": "old"})
    home = tmp_path / "home"
    capsys.readouterr()
    code = main(["train", "--init", str(ckpt), "--iterations", "1", "--episodes-per-iteration", "1", "--envs", "1",
                 "--max-steps", "20", "--run-name", "mixed", "--quiet", "--home", str(home)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "--init" in err and "'accel'" in err, err
    assert not (home / "checkpoints" / "mixed").exists()
    assert load_init(ckpt, action_set="accel").hidden == 16  # the checkpoint's own set: taken


def test_init_temperature_keeps_the_greedy_actions_and_widens_the_sampling(tiny, tmp_path: Path) -> None:
    """--init-temperature T divides the start checkpoint's logits by T: on any observation the argmax (every
    greedy action) is the checkpoint's, the entropy grows with T; without --init it is refused."""
    from drivelog.errors import ConfigError

    _home, result = tiny
    start = load_checkpoint(result.checkpoint)
    source = ActorCritic(OBS_DIM, 8, TINY.ppo.hidden)
    source.load_state_dict(start["model"])
    obs = torch.randn(256, OBS_DIM, generator=torch.Generator().manual_seed(0))
    entropies = {}
    for t in (0.25, 1.0, 4.0):
        home = Home(tmp_path / f"t{t}")
        trainer = Trainer(home, replace(TINY, init_temperature=t, run_name="tempered"), init=result.checkpoint)
        trainer.close()
        model = ActorCritic(OBS_DIM, 8, TINY.ppo.hidden)
        model.load_state_dict(load_checkpoint(home.root / "checkpoints" / "tempered" / "iter-0000.pt")["model"])
        with torch.no_grad():
            assert torch.equal(model.dist(obs).logits.argmax(-1), source.dist(obs).logits.argmax(-1))
            assert torch.allclose(model.dist(obs).logits, torch.log_softmax(source.actor(obs) / t, -1), atol=1e-5)
            entropies[t] = float(model.dist(obs).entropy().mean())
    assert entropies[0.25] < entropies[1.0] < entropies[4.0]
    with pytest.raises(ConfigError, match="--init"):
        Trainer(Home(tmp_path / "none"), replace(TINY, init_temperature=2.0, run_name="untempered"))
    with pytest.raises(ConfigError, match="init temperature"):
        replace(TINY, init_temperature=0.0)
