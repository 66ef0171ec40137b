"""Discrete CQL (``train --algo cql``) on small synthetic datasets written straight into a data home."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from drivelog.cli import main
from drivelog.errors import ConfigError
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM, reward_preset
from drivelog.store.home import Home
from drivelog.store.query import open_store
from drivelog.train.core.config import PPOConfig
from drivelog.train.core.policy import load_checkpoint
from drivelog.train.core.policy_driver import load_policy_driver
from drivelog.train.offline.bc import BCConfig, train_bc
from drivelog.train.offline.config import CQLConfig
from drivelog.train.offline.cql import td_targets, train_cql
from drivelog.train.offline.layout import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    SCHEMA,
    TRANSITIONS,
    dataset_dir,
    read_dataset,
)
from drivelog.train.offline.learner import OfflineResult
from drivelog.train.offline.lineage import load_init
from tests.support import run_cli


def write_dataset(home: Home, name: str, *, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                  next_obs: np.ndarray, terminated: np.ndarray, truncated: np.ndarray) -> None:
    """A dataset of format 1 in ``home`` from [n] / [n, OBS_DIM] arrays in time order: an episode ends at each
    terminated or truncated row (and at the last). Its session: decisions every 10 ticks, the skills set, the
    sumo guard, the signal reward."""
    n = len(actions)
    ends = np.asarray(terminated, bool) | np.asarray(truncated, bool)
    episode = np.concatenate([[0], np.cumsum(ends)[:-1]]).astype(np.int32)
    step = np.array([10 * (k - np.flatnonzero(episode == episode[k])[0]) for k in range(n)], np.int32)
    flat = lambda a: pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(a, np.float32).reshape(-1)), OBS_DIM)  # noqa: E731
    table = pa.table({
        "run_id": pa.array(["synthetic"] * n), "episode": episode, "seed": episode.astype(np.int64), "step": step,
        "ticks": np.full(n, 10, np.int32), "obs": flat(obs), "action": np.asarray(actions, np.int64),
        "reward": np.asarray(rewards, np.float32), "terminated": np.asarray(terminated, bool),
        "truncated": np.asarray(truncated, bool) & ~np.asarray(terminated, bool), "next_obs": flat(next_obs),
        "decided": np.ones(n, bool), "logprob": np.full(n, -np.log(N_ACTIONS), np.float32),
        "infer_error_mps2": np.full(n, np.nan, np.float32)}, schema=SCHEMA)
    folder = dataset_dir(home, name)
    folder.mkdir(parents=True)
    pq.write_table(table, folder / TRANSITIONS)
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "name": name, "query": "synthetic",
                "decision_ticks": 10, "action_set": "skills", "guard": "sumo",
                "reward": asdict(reward_preset("signal")), "scenarios": ["urban"],
                "observation_space": {"shape": [OBS_DIM]}, "action_space": {"n": N_ACTIONS},
                "files": {"transitions": {"path": TRANSITIONS, "sha256": hashlib.sha256(
                    (folder / TRANSITIONS).read_bytes()).hexdigest()}}}
    (folder / MANIFEST).write_text(json.dumps(manifest))


def _one_step(obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> dict[str, np.ndarray]:
    """Episodes of one decision each (Q(s, a) is the reward itself)."""
    ends = np.ones(len(actions), bool)
    return {"obs": obs, "actions": actions, "rewards": rewards, "next_obs": obs, "terminated": ends,
            "truncated": ~ends}


def _probe(*hot: int) -> torch.Tensor:
    """One observation per index in ``hot``: zeros with a 1 there."""
    out = torch.zeros(len(hot), OBS_DIM)
    out[range(len(hot)), list(hot)] = 1.0
    return out


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Home:
    """Synthetic datasets: ``two`` (two kinds of states, the better action in the minority in one of them),
    ``one`` (a single action, always -1), ``chain`` (reward after a truncation, none after a termination)."""
    home = Home(tmp_path_factory.mktemp("cql") / "home")
    rng = np.random.default_rng(0)
    n = 2048
    kind_a = rng.random(n) < 0.5
    obs = (0.1 * rng.normal(size=(n, OBS_DIM))).astype(np.float32)
    obs[:, 0] = np.where(kind_a, 1.0, -1.0)
    u = rng.random(n)
    # A: action 5 (60 %) earns 0, action 2 (40 %) earns 1; B: action 6 (70 %) earns 1, action 2 (30 %) earns 0
    actions = np.where(kind_a, np.where(u < 0.6, 5, 2), np.where(u < 0.7, 6, 2))
    rewards = np.where(kind_a, actions == 2, actions == 6).astype(np.float64)
    write_dataset(home, "two", **_one_step(obs, actions, rewards))
    obs = (0.3 * rng.normal(size=(1024, OBS_DIM))).astype(np.float32)
    write_dataset(home, "one", **_one_step(obs, np.full(1024, 3), np.full(1024, -1.0)))
    # one-decision episodes of three kinds, every one with next_obs = s1 (feature 1 hot), action 0:
    # s1 earns 1 and terminates; s0 earns 0 and is truncated (so Q(s0) = gamma * Q(s1)); s2 earns 0 and terminates
    m = 1200
    kind = np.arange(m) % 3
    noise = (0.05 * rng.normal(size=(m, OBS_DIM))).astype(np.float32)
    obs, next_obs = noise.copy(), noise.copy()
    obs[np.arange(m), np.choose(kind, [1, 0, 2])] += 1.0
    next_obs[:, 1] += 1.0
    write_dataset(home, "chain", obs=obs, actions=np.zeros(m, np.int64), rewards=(kind == 0).astype(np.float64),
                  next_obs=next_obs, terminated=kind != 1, truncated=kind == 1)
    return home


def _q(result: OfflineResult, obs: torch.Tensor) -> torch.Tensor:
    """Q(obs, .) of a run's last checkpoint, as the policy driver loads it."""
    with torch.no_grad():
        return load_policy_driver(result.checkpoint).model.actor(obs)


def test_the_better_action_wins_where_cloning_picks_the_majority(home: Home) -> None:
    cql = train_cql(home, CQLConfig(dataset="two", epochs=30, run_name="two-cql"))  # the defaults: alpha 1
    bc = train_bc(home, BCConfig(dataset="two", epochs=5, run_name="two-bc"))
    states = _probe(0, 0)
    states[1, 0] = -1.0  # kind A, kind B
    assert _q(cql, states).argmax(-1).tolist() == [2, 6]  # the rewarded action in each kind
    assert _q(bc, states).argmax(-1).tolist() == [5, 6]  # cloning: the most frequent one
    last = cql.rows[-1]
    assert 0.4 < last["train_accuracy"] < 0.8 and 0.4 < last["val_accuracy"] < 0.8  # 2 in A, 6 in B
    assert last["policy_loss"] == pytest.approx(last["td_loss"] + last["cql_loss"])


def test_the_cql_term_keeps_unseen_actions_below_the_data_action(home: Home) -> None:
    obs = torch.from_numpy(read_dataset(home, "one").array("obs"))
    gaps = {}
    for alpha in (0.0, 1.0):
        result = train_cql(home, CQLConfig(dataset="one", epochs=40, alpha=alpha, run_name=f"one-a{alpha}",
                                           ppo=PPOConfig(lr=1e-3)))
        q = _q(result, obs)
        assert q[:, 3].mean() == pytest.approx(-1.0, abs=0.1)  # the reward of the only action taken
        gaps[alpha] = q[:, 3] - torch.cat([q[:, :3], q[:, 4:]], 1).max(-1).values
    assert (gaps[0.0] < 0).all()  # plain Q-learning: untried actions keep their ~0 init, above -1
    assert (gaps[1.0] > 0).all()  # CQL: below the data action in every state


def test_bootstrap_after_a_truncation_and_not_after_a_termination(home: Home) -> None:
    result = train_cql(home, CQLConfig(dataset="chain", epochs=30, alpha=0.0, tau=0.05, run_name="chain",
                                       ppo=PPOConfig(gamma=0.9)))
    q = _q(result, _probe(1, 0, 2))[:, 0]
    assert q.tolist() == pytest.approx([1.0, 0.9, 0.0], abs=0.05)


def test_double_dqn_target() -> None:
    online, target = torch.nn.Linear(2, 2, bias=False), torch.nn.Linear(2, 2, bias=False)
    with torch.no_grad():  # online Q(e1) = [1, 3], Q(e2) = [5, 0]; target Q(e1) = [10, 20], Q(e2) = [30, 40]
        online.weight.copy_(torch.tensor([[1.0, 5.0], [3.0, 0.0]]))
        target.weight.copy_(torch.tensor([[10.0, 30.0], [20.0, 40.0]]))
    next_obs = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    y = td_targets(online, target, torch.tensor([1.0, 2.0, 3.0]), next_obs, torch.tensor([False, False, True]), 0.5)
    assert y.tolist() == [11.0, 17.0, 3.0]  # the online net's argmax, the target's value, nothing after the end


def test_same_seed_same_weights_and_the_checkpoint_is_a_policy(home: Home) -> None:
    runs = [train_cql(home, CQLConfig(dataset="chain", epochs=2, seed=seed, run_name=name))
            for seed, name in ((3, "det-a"), (3, "det-b"), (4, "det-c"))]
    assert runs[0].state_hash == runs[1].state_hash != runs[2].state_hash
    payload = load_checkpoint(runs[0].checkpoint)
    assert payload["algo"] == "cql" and payload["value_head"] == "none" and payload["lineage"]["dataset"] == "chain"
    assert payload["config"]["alpha"] == 1.0 and payload["config"]["ppo"]["gamma"] == 0.99
    driver = load_policy_driver(runs[0].checkpoint)
    assert {k: driver.session_hints[k] for k in ("decision_ticks", "action_set", "guard")} == {
        "decision_ticks": 10, "action_set": "skills", "guard": "sumo"}  # the dataset's session
    init = load_init(runs[0].checkpoint, action_set="skills")  # what train --init starts from
    assert init.value_head == "none" and init.lineage["dataset"] == "chain"
    with open_store(home) as store:
        rows = store.sql("SELECT algo, source, iteration, td_loss, cql_loss, q_data_mean, policy_loss, value_loss, "
                         "train_accuracy, val_accuracy, value_head, state_hash FROM train_iterations "
                         "WHERE train_run = 'det-a' ORDER BY iteration").to_pylist()
    assert [(r["algo"], r["source"], r["iteration"], r["value_head"]) for r in rows] == [
        ("cql", "dataset:chain", 1, "none"), ("cql", "dataset:chain", 2, "none")]
    assert rows[-1]["state_hash"] == runs[0].state_hash and rows[-1]["value_loss"] is None
    for r in rows:
        assert r["policy_loss"] == pytest.approx(r["td_loss"] + r["cql_loss"]) and r["cql_loss"] > 0
        assert math.isfinite(r["q_data_mean"]) and 0.0 <= r["val_accuracy"] <= 1.0


def test_config_refusals_name_the_flag() -> None:
    for bad, flag in (({"alpha": -1.0}, "--cql-alpha"), ({"alpha": math.nan}, "--cql-alpha"),
                      ({"tau": 0.0}, "--cql-tau"), ({"batch_size": 0}, "--cql-batch-size"),
                      ({"epochs": 0}, "--epochs"), ({"dataset": "../x"}, "--dataset")):
        with pytest.raises(ConfigError) as err:
            CQLConfig(**{"dataset": "d", **bad})  # type: ignore[arg-type]
        assert err.value.flag == flag


def test_cli_trains_and_refuses(home: Home, capsys: pytest.CaptureFixture[str]) -> None:
    root = str(home.root)
    assert main(["train", "--algo", "cql", "--dataset", "two", "--epochs", "1", "--run-name", "cli", "--cql-alpha",
                 "0.5", "--gamma", "0.9", "--lr", "1e-3", "--quiet", "--home", root]) == 0
    ckpt = home.root / "checkpoints" / "cli" / "iter-0001.pt"
    assert f"checkpoint {ckpt}" in capsys.readouterr().out
    config = load_checkpoint(ckpt)["config"]
    assert (config["alpha"], config["ppo"]["gamma"], config["ppo"]["lr"]) == (0.5, 0.9, 1e-3)
    for args, flag in ((["--algo", "cql", "--dataset", "two", "--init", str(ckpt)], "--init"),
                       (["--algo", "ppo", "--resume", str(ckpt)], "--algo cql")):
        assert main(["train", *args, "--home", root]) == 2
        err = capsys.readouterr().err
        assert flag in err and len(err.splitlines()) == 1, err
    bad = run_cli("train", "--algo", "cql", "--home", root)  # the real process: exit status and stderr
    assert bad.returncode == 2 and "--dataset" in bad.stderr and len(bad.stderr.splitlines()) == 1, bad.stderr
