"""Offline datasets end to end: recordings made here -> index -> dataset build -> Minari/Parquet -> BC -> PPO.

Real components throughout: SUMO recordings through ``drivelog record``, the DuckDB store, the ``minari``
package, torch checkpoints that ``drivelog eval`` drives. Expected values come from reading the MCAP files
back with the replay API, not from the code under test.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from drivelog.errors import ConfigError
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM, OBS_FIELDS
from drivelog.replay import open_replay
from drivelog.store import codec
from drivelog.store.home import Home
from drivelog.store.query import open_store
from drivelog.train.core.policy import load_checkpoint
from drivelog.train.env import obs_bounds
from drivelog.train.offline import inference, read_dataset
from drivelog.train.offline.bc import BCConfig, train_bc
from drivelog.train.research.compare_config import CompareConfig
from tests.support import assert_learned_beats_random, run_cli

TICKS = 120
RUNS = {"idm-r": ("idm", 5), "rnd-r": ("random", 6)}


def _ok(*args: str, env: dict[str, str] | None = None) -> str:
    out = run_cli(*args, env=env)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Home:
    """Two recorded runs (SUMO's driver and a random one, 2 episodes of up to 120 ticks each), indexed, and
    the dataset ``all`` built over every episode."""
    root = tmp_path_factory.mktemp("datasets") / "home"
    for run_id, (driver, seed) in RUNS.items():
        _ok("record", "--home", str(root), "--driver", driver, "--episodes", "2", "--max-steps", str(TICKS),
            "--seed", str(seed), "--run-id", run_id, "--quiet")
    _ok("index", "--home", str(root))
    _ok("dataset", "build", "all", "--where", "true", "--home", str(root))
    return Home(root)


def _recorded_decisions(home: Home, run_id: str, decided: bool) -> list[dict[str, Any]]:
    """The decisions of a recording read back with the replay API: a decision tick is one whose action was not
    held (every 10th tick for SUMO's driver, which holds nothing), its reward the sum of the ticks up to the
    next decision tick or the episode's end."""
    by_episode: dict[int, list[Any]] = defaultdict(list)
    with open_replay(run_id, home=home, channels=["ego"]) as replay:
        for ego in replay.records():
            by_episode[ego.episode].append(ego)
    out: list[dict[str, Any]] = []
    for episode, ticks in sorted(by_episode.items()):
        starts = [k for k, e in enumerate(ticks[:-1])
                  if (not e.action_held if decided else e.step % 10 == 0)]
        for k, end in zip(starts, [*starts[1:], len(ticks) - 1]):
            first, last = ticks[k], ticks[end]
            out.append({"episode": episode, "step": first.step, "ticks": last.step - first.step,
                        "obs": np.asarray(first.obs, np.float32), "next_obs": np.asarray(last.obs, np.float32),
                        "action": first.action, "logprob": first.behaviour_logprob,
                        "reward": np.float32(sum(float(t.reward) for t in ticks[k + 1:end + 1])),
                        "terminated": bool(last.terminated) and end == len(ticks) - 1,
                        "truncated": bool(last.truncated) and end == len(ticks) - 1})
    return out


def test_dataset_equals_the_recorded_decision_ticks(home: Home) -> None:
    ds = read_dataset(home, "all")
    runs = ds.table.column("run_id").to_pylist()
    for run_id, (driver, _) in RUNS.items():
        rows = [i for i, r in enumerate(runs) if r == run_id]
        expected = _recorded_decisions(home, run_id, decided=driver != "idm")
        assert len(rows) == len(expected) > 10
        for i, want in zip(rows, expected):
            got = {name: ds.array(name)[i] for name in ("episode", "step", "ticks", "action", "reward",
                                                          "terminated", "truncated", "decided", "logprob")}
            assert (got["episode"], got["step"], got["ticks"]) == (want["episode"], want["step"], want["ticks"])
            assert np.array_equal(ds.array("obs")[i], want["obs"]) and ds.array("obs")[i].shape == (OBS_DIM,)
            assert np.array_equal(ds.array("next_obs")[i], want["next_obs"])
            assert got["reward"] == want["reward"]
            assert (bool(got["terminated"]), bool(got["truncated"])) == (want["terminated"], want["truncated"])
            if driver == "idm":  # SUMO chose nothing: the action is inferred, in range, with its residual
                assert want["action"] == -1 and not got["decided"] and 0 <= got["action"] < N_ACTIONS
                assert math.isnan(got["logprob"]) and ds.array("infer_error_mps2")[i] >= 0
            else:
                assert got["decided"] and got["action"] == want["action"]
                assert got["logprob"] == np.float32(want["logprob"]) == np.float32(-math.log(N_ACTIONS))
    m = ds.manifest
    assert m["guard"] == "sumo" and ds.session.guard == "sumo"  # what the runs' actions (and labels) mean
    assert m["action_inference"]["rule"] == inference.RULE and m["action_inference"]["version"] == 2
    assert m["counts"]["episodes"] == 4 and m["counts"]["transitions"] == ds.table.num_rows
    assert m["counts"]["inferred"] == len(_recorded_decisions(home, "idm-r", decided=False))
    assert m["data_contract"]["telemetry_format_version"] == codec.FORMAT_VERSION
    with open_store(home) as store:
        files = {r["run_id"]: r["sha256"] for r in store.sql("SELECT run_id, sha256 FROM files").to_pylist()}
    assert {r["run_id"]: r["sha256"] for r in m["runs"]} == files
    low, high = obs_bounds()
    assert m["observation_space"]["low"] == low.tolist() and m["observation_space"]["high"] == high.tolist()


def test_rebuild_is_byte_identical_and_names_are_not_replaced(home: Home) -> None:
    folder = home.root / "datasets"
    before = {f: (folder / "all" / f).read_bytes() for f in ("transitions.parquet", "manifest.json")}
    refused = run_cli("dataset", "build", "all", "--where", "true", "--home", str(home.root))
    assert refused.returncode == 2 and "--overwrite" in refused.stderr and len(refused.stderr.splitlines()) == 1
    _ok("dataset", "build", "all", "--where", "true", "--overwrite", "--home", str(home.root))
    assert {f: (folder / "all" / f).read_bytes() for f in before} == before
    _ok("dataset", "build", "copy", "--where", "true", "--home", str(home.root))
    assert (folder / "copy" / "transitions.parquet").read_bytes() == before["transitions.parquet"]
    for args in (["dataset", "build", "x", "--where", "no_such_column = 1"], ["dataset", "build", "../x",
                 "--where", "true"], ["dataset", "export", "nope", "--format", "minari"],
                 ["dataset", "build", "x", "--where", "false"]):
        bad = run_cli(*args, "--home", str(home.root))
        assert bad.returncode == 2 and len(bad.stderr.splitlines()) == 1 and "Traceback" not in bad.stderr


def test_minari_round_trip_matches_the_store(home: Home, monkeypatch: pytest.MonkeyPatch) -> None:
    import minari
    from gymnasium import spaces

    _ok("dataset", "export", "all", "--format", "minari", "--home", str(home.root))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(home.root / "minari"))
    loaded = minari.load_dataset("drivelog/all-v0")
    ds = read_dataset(home, "all")
    low, high = obs_bounds()
    assert loaded.observation_space == spaces.Box(low, high, shape=(OBS_DIM,), dtype=np.float32)
    assert loaded.action_space == spaces.Discrete(N_ACTIONS)
    assert loaded.total_episodes == ds.manifest["counts"]["episodes"] == 4
    assert loaded.total_steps == ds.table.num_rows
    with open_store(home) as store:
        ego = {(r["run_id"], r["episode"], r["step"]): np.asarray(r["obs"], np.float32) for r in
               store.sql("SELECT run_id, episode, step, obs FROM ego").to_pylist()}
    metadata = list(loaded.storage.get_episode_metadata(range(loaded.total_episodes)))
    for episode, meta, (run_id, number, rows) in zip(loaded.iterate_episodes(), metadata, ds.episodes(),
                                                       strict=True):
        steps = ds.array("step")[rows]
        end = int(steps[-1] + ds.array("ticks")[rows][-1])
        want_obs = np.stack([ego[(run_id, number, int(s))] for s in [*steps, end]])
        assert episode.observations.dtype == np.float32 and np.array_equal(episode.observations, want_obs)
        assert np.array_equal(episode.observations[:-1], ds.array("obs")[rows])
        assert np.array_equal(episode.actions, ds.array("action")[rows])
        assert np.array_equal(episode.rewards, ds.array("reward")[rows])
        assert np.array_equal(episode.terminations, ds.array("terminated")[rows])
        assert np.array_equal(episode.truncations, ds.array("truncated")[rows])
        assert list(episode.infos["step"]) == [*steps.tolist(), end]
        assert meta["options"] == {"run_id": run_id, "episode": number}
        assert meta["seed"] == int(ds.array("seed")[rows][0])
    again = run_cli("dataset", "export", "all", "--format", "minari", "--home", str(home.root))
    assert again.returncode == 2 and "--overwrite" in again.stderr


def test_minari_recovers_the_task_the_dataset_was_recorded_in(tmp_path: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """A dataset of release r3's task (gentle actions, SUMO's lane changes, the smooth reward) exported to Minari
    recovers that task's env, not the id's defaults (the spec carried only the interval and the action set)."""
    import minari

    from drivelog.ingest.sim.shaping import preset_name

    root = str(tmp_path / "home")
    _ok("record", "--home", root, "--driver", "random", "--episodes", "1", "--max-steps", "60", "--seed", "3",
        "--run-id", "r3-task", "--action-set", "gentle", "--lane-changes", "sumo", "--reward", "smooth",
        "--guard", "none", "--quiet")
    _ok("index", "--home", root)
    _ok("dataset", "build", "r3", "--where", "true", "--action-set", "gentle", "--home", root)
    _ok("dataset", "export", "r3", "--format", "minari", "--home", root)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "home" / "minari"))
    loaded = minari.load_dataset("drivelog/r3-v0")
    assert loaded.env_spec is not None and loaded.env_spec.id == "drivelog/Urban-v1"  # the id of r3's task
    env = loaded.recover_environment()
    try:
        session = env.unwrapped.config.session
        assert (session.action_set, session.lane_changes, session.guard) == ("gentle", "sumo", "none")
        assert preset_name(session.reward) == "smooth"
        assert session.decision_ticks == 10
    finally:
        env.close()


def test_parquet_export_is_a_flat_table(home: Home) -> None:
    _ok("dataset", "export", "all", "--format", "parquet", "--home", str(home.root))
    flat = pq.read_table(home.root / "datasets" / "all" / "all.parquet")
    ds = read_dataset(home, "all")
    assert flat.num_rows == ds.table.num_rows
    for j, name in enumerate(OBS_FIELDS):
        assert np.array_equal(flat.column(f"obs_{name}").to_numpy(), ds.array("obs")[:, j])
        assert np.array_equal(flat.column(f"next_obs_{name}").to_numpy(), ds.array("next_obs")[:, j])
    assert flat.column("action").to_pylist() == ds.table.column("action").to_pylist()


def test_inference_rule_on_known_states() -> None:
    from drivelog.ingest.sim.shaping import SKILL_ACTIONS

    names = [a.name for a in SKILL_ACTIONS]
    free = inference.State(speed_mps=13.9, limit_mps=13.9, leader_gap_m=math.inf, leader_speed_mps=0.0,
                           tls_distance_m=math.inf)
    assert names[inference.infer_action(free, 13.9, 10, SKILL_ACTIONS)[0]] == "follow"  # cruising at the limit
    line = inference.State(speed_mps=10.0, limit_mps=13.9, leader_gap_m=math.inf, leader_speed_mps=0.0,
                           tls_distance_m=25.0)
    end = 10.0 + 10 * 0.05 * inference.rollout_accel(SKILL_ACTIONS[1], line, 10)
    assert names[inference.infer_action(line, end, 10, SKILL_ACTIONS)[0]] == "line"  # braking for the line
    assert names[inference.infer_action(line, 10.0 - 6.0 * 0.5, 10, SKILL_ACTIONS)[0]] == "stop"


def test_guard_bound_labels_what_the_guard_holds() -> None:
    """SUMO's own driver in a guarded session drives at the guard's bound: standing 1 m before a line, every
    action that would move is held at 0 by the guard, so the label is the preferred ``follow`` (unbounded, the
    rule says ``line``); where SUMO outpaces every action (+3 m/s² towards a stopped car 58 m ahead, IDM
    eases), the bound does not change the nearest action."""
    from drivelog.ingest.sim.shaping import SKILL_ACTIONS

    names = [a.name for a in SKILL_ACTIONS]
    standing = inference.State(speed_mps=0.0, limit_mps=13.9, leader_gap_m=math.inf, leader_speed_mps=0.0,
                               tls_distance_m=1.0)
    assert names[inference.infer_action(standing, 0.0, 10, SKILL_ACTIONS)[0]] == "line"
    label, residual = inference.infer_action(standing, 0.0, 10, SKILL_ACTIONS, bound=[0.0] * 10)
    assert names[label] == "follow" and residual == 0.0
    krauss = [9.0 + 0.15 * (k + 1) for k in range(10)]
    behind = inference.State(speed_mps=9.0, limit_mps=16.0, leader_gap_m=58.0, leader_speed_mps=0.0,
                             tls_distance_m=70.0)
    free, bounded = (inference.infer_action(behind, krauss[-1], 10, SKILL_ACTIONS, b) for b in (None, krauss))
    assert free == bounded and bounded[1] > 0.5  # IDM brakes sooner than Krauss: no skill explains this
    with pytest.raises(ValueError, match="bound"):
        inference.rollout_accel(SKILL_ACTIONS[0], standing, 10, bound=[0.0] * 9)


def test_bc_checkpoint_drives_and_fine_tunes(home: Home) -> None:
    root = str(home.root)
    out = _ok("train", "--algo", "bc", "--dataset", "all", "--epochs", "2", "--run-name", "bc-t", "--no-fit-value",
              "--seed", "2", "--quiet", "--home", root)
    ckpt = home.root / "checkpoints" / "bc-t" / "iter-0002.pt"
    assert f"checkpoint {ckpt}" in out
    payload = load_checkpoint(ckpt)
    assert payload["algo"] == "bc" and payload["value_head"] == "none"
    assert payload["config"]["decision_ticks"] == 10 and payload["config"]["action_set"] == "skills"
    assert payload["config"]["guard"] == "sumo"  # the dataset's: the clone acts in the task its labels mean
    assert payload["lineage"]["dataset"] == "all"
    again = train_bc(home, BCConfig(dataset="all", epochs=2, seed=2, run_name="bc-t2", fit_value=False))
    assert again.state_hash == payload["state_hash"]  # same dataset, seed and config: the same weights
    _ok("eval", "--checkpoint", str(ckpt), "--episodes", "1", "--max-steps", "40", "--eval-id", "ev-bc", "--quiet",
        "--home", root)
    _ok("train", "--algo", "ppo", "--init", str(ckpt), "--iterations", "1", "--episodes-per-iteration", "1",
        "--envs", "1", "--max-steps", "40", "--run-name", "ft-t", "--quiet", "--home", root)
    tuned = load_checkpoint(home.root / "checkpoints" / "ft-t" / "iter-0001.pt")
    actor = [k for k in payload["model"] if k.startswith("actor.")]
    critic = [k for k in payload["model"] if k.startswith("critic.")]
    assert all(torch.equal(tuned["model"][k], payload["model"][k]) for k in actor)  # value warm-up only
    assert not all(torch.equal(tuned["model"][k], payload["model"][k]) for k in critic)
    assert tuned["lineage"]["init_train_run"] == "bc-t" and tuned["value_head"] == "returns"
    with open_store(home) as store:
        ev = store.sql("SELECT algo, checkpoint_hash FROM evaluations WHERE eval_id = 'ev-bc'").to_pylist()
        rows = store.sql("SELECT train_run, algo, source, dataset, init_train_run, init_hash, value_head "
                         "FROM train_iterations WHERE train_run IN ('bc-t', 'ft-t') ORDER BY train_run, iteration"
                         ).to_pylist()
    assert ev == [{"algo": "bc", "checkpoint_hash": payload["state_hash"]}]
    assert [(r["train_run"], r["algo"], r["dataset"], r["init_train_run"]) for r in rows] == [
        ("bc-t", "bc", "all", None), ("bc-t", "bc", "all", None), ("ft-t", "ppo", "all", "bc-t")]
    assert rows[0]["source"] == "dataset:all" and rows[-1]["init_hash"] == payload["state_hash"]
    tuned_again = _ok("train", "--algo", "ppo", "--init", str(home.root / "checkpoints" / "ft-t" / "iter-0001.pt"),
                      "--iterations", "1", "--episodes-per-iteration", "1", "--envs", "1", "--max-steps", "40",
                      "--run-name", "ft-t2", "--quiet", "--home", root)
    assert "checkpoint" in tuned_again
    bad = run_cli("train", "--algo", "bc", "--home", root)
    assert bad.returncode == 2 and "--dataset" in bad.stderr and len(bad.stderr.splitlines()) == 1


def test_compare_offline_arms_need_a_dataset() -> None:
    with pytest.raises(ConfigError) as err:
        CompareConfig(algos=("bc", "bc+ppo", "ppo"))
    assert err.value.flag == "--dataset"
    config = CompareConfig(algos=("bc", "bc+ppo", "ppo", "lfppo"), dataset="all", name="c")
    assert config.run_name("bc", 1, 3e-5) == config.run_name("bc", 1, 3e-4) == "c-bc-s1"
    assert config.run_name("bc+ppo", 2, 3e-4) == "c-lr0.0003-bc-ppo-s2"
    assert config.train_config("bc+ppo", 1, 3e-5).algo == "ppo" and config.online_algos == ("bc+ppo", "ppo", "lfppo")
    assert json.loads(json.dumps(config.bc_config(3).ppo.__dict__))["hidden"] == 128


def test_a_recording_with_train_s_reward_mixes_with_training_rollouts(tmp_path: Any) -> None:
    """``record --reward signal`` records SUMO's driver with the weights training rollouts carry, so one dataset
    holds both (expert and own rollouts); recorded with the default weights, the mix is refused with the flag."""
    root, h = tmp_path / "home", ["--home", str(tmp_path / "home")]
    _ok("train", "--ticks", "60", "--max-steps", "30", "--episodes-per-iteration", "2", "--envs", "1",
        "--run-name", "own", "--quiet", *h)
    for run_id, reward in (("sumo-signal", ["--reward", "signal"]), ("sumo-default", [])):
        _ok("record", "--driver", "sumo", "--episodes", "1", "--max-steps", "60", "--seed", "9", "--run-id", run_id,
            "--quiet", *reward, *h)
    _ok("index", *h)
    _ok("dataset", "build", "mixed", "--where", "run_id = 'sumo-signal' OR driver LIKE 'policy%'", *h)
    manifest = json.loads((root / "datasets" / "mixed" / "manifest.json").read_text())
    drivers = {r["driver"].split(":")[0] for r in manifest["runs"]}
    assert drivers == {"sumo", "policy"} and manifest["reward"]["red_approach_yellow"] is True
    assert {r["actions"] for r in manifest["runs"]} == {"recorded", "inferred"}
    refused = run_cli("dataset", "build", "refused", "--where", "run_id = 'sumo-default' OR driver LIKE 'policy%'", *h)
    assert refused.returncode == 2 and "--reward" in refused.stderr and "Traceback" not in refused.stderr
    refused_flag = run_cli("record", "--driver", "sumo", "--reward", "nope", *h)
    assert refused_flag.returncode == 2 and "--reward" in refused_flag.stderr



@pytest.fixture(scope="module")
def sumo_home(tmp_path_factory: pytest.TempPathFactory) -> Home:
    """SUMO's driver on episodes 0-3 of run seed 5 (up to 400 ticks each), once in a guarded session (run
    ``sumo-sumo``, the default) and once unguarded (``sumo-none``), indexed; dataset ``sumo``/``none`` of each."""
    root = tmp_path_factory.mktemp("sumo-datasets") / "home"
    h = ["--home", str(root)]
    for guard in ("sumo", "none"):
        _ok("record", "--driver", "sumo", "--episodes", "4", "--max-steps", "400", "--seed", "5", "--guard", guard,
            "--run-id", f"sumo-{guard}", "--quiet", *h)
    _ok("index", *h)
    for guard in ("sumo", "none"):
        _ok("dataset", "build", guard, "--where", f"run_id = 'sumo-{guard}'", *h)
    return Home(root)


def test_sumo_s_own_stands_are_labelled_as_the_guard_holds_them(sumo_home: Home) -> None:
    """SUMO's driver in a guarded session stands at red lines: rule 2 labels every decision it stands through
    ``follow`` (the guard holds a policy's ego there as it held SUMO's); recorded with ``--guard none`` the
    recorded speeds bound nothing and the same stands are labelled a stop, as rule 1 did."""
    labels: dict[str, set[str]] = {}
    for guard in ("sumo", "none"):
        ds = read_dataset(sumo_home, guard)
        names = ds.manifest["actions"]
        with open_store(sumo_home) as store:
            speeds = {(r["episode"], r["step"]): r["speed_mps"] for r in store.sql(
                f"SELECT episode, step, speed_mps FROM ego WHERE run_id = 'sumo-{guard}'").to_pylist()}
        stands = [names[int(a)] for e, s, n, a in zip(*(ds.array(c) for c in ("episode", "step", "ticks", "action")))
                  if all(speeds[(int(e), int(s) + k)] == 0.0 for k in range(int(n) + 1))]
        assert len(stands) >= 5, "episodes 0-3 of run seed 5 stand at a red light"
        labels[guard] = set(stands)
    assert labels["sumo"] == {"follow"}
    assert labels["none"] <= {"line", "stop"}


@pytest.mark.slow
@pytest.mark.parametrize("lr", [1e-3, 1e-12])
def test_bc_covers_more_route_than_random(sumo_home: Home, lr: float) -> None:
    """Route completion in 10 s of held-out urban driving (the guarded task, actions sampled): a clone of the
    four SUMO-driven episodes covers more of its route than a uniform-random driver by a margin; the same run
    with a no-op learner (lr 1e-12: the PPO initialisation, nearly uniform) stays at the random level."""
    from drivelog.ingest.sim.session import SessionConfig
    from drivelog.train.core.config import PPOConfig
    from drivelog.train.core.policy_driver import load_policy_driver

    clone = train_bc(sumo_home, BCConfig(dataset="sumo", epochs=30, seed=1, val_fraction=0.0, fit_value=False,
                                         run_name=f"clone-{lr:g}", ppo=PPOConfig(lr=lr)))
    policy = load_policy_driver(clone.checkpoint, mode="sample", sample_seed=1)
    assert_learned_beats_random(sumo_home, policy, lr, SessionConfig(max_steps=200))
