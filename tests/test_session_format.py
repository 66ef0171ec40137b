"""One versioned serialisation of session settings (``SessionConfig.to_dict`` / ``from_dict``): every shape the
six writers ever wrote (checkpoint configs of each era, the policy topic's header, BC checkpoints, recordings'
``run_start``, dataset manifests) reads to the config it meant, and what is written now reads back the same."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import pytest
import torch

from drivelog.errors import ConfigError, FormatError
from drivelog.ingest.sim.session_types import SESSION_FORMAT, SessionConfig
from drivelog.ingest.sim.shaping import REWARD_PRESETS
from drivelog.train.base.run_config import TRAIN_SESSION, TrainConfig, train_session
from drivelog.train.core.session_hints import policy_session
from drivelog.train.evaluation.resim import session_of
from drivelog.train.offline.layout import manifest_session
from drivelog.train.sources.policy_bus import adopt_session, session_header
from tests.support import UNGUARDED_POLICY

POLICIES = Path(__file__).resolve().parents[1] / "train" / "policies"
LEGACY, PROGRESS, SIGNAL = (REWARD_PRESETS[n] for n in ("legacy", "progress", "signal"))
CUSTOM = replace(SIGNAL, success=7.0)


@pytest.mark.parametrize("config", [
    SessionConfig(),
    TRAIN_SESSION,
    SessionConfig(max_steps=300, stall_ticks=50, idle_ticks=20, decision_ticks=5, action_set="accel", assist=0.25,
                  actor_radius_m=80.0, insert_timeout_s=5.0, reward=CUSTOM),
])
def test_to_dict_round_trips_through_json(config: SessionConfig) -> None:
    data = config.to_dict()
    assert data["session_format"] == SESSION_FORMAT == 4
    assert data["reward"] == ("signal" if config.reward == SIGNAL else "progress" if config.reward == PROGRESS
                              else asdict(CUSTOM))  # a preset's name, else the weights
    assert SessionConfig.from_dict(json.loads(json.dumps(data))) == config
    flat = config.to_flat()
    assert "assist" not in flat and SessionConfig.from_flat({**flat, "assist": 0.9, "algo": "ppo"}) == \
        replace(config, assist=0.0)  # a flat config's assist is its own


def test_checkpoints_keep_their_flat_keys_and_name_the_format() -> None:
    config = TrainConfig(seed=4, assist=0.2, session=train_session(max_steps=300, decision_ticks=5, reward=CUSTOM))
    data = config.to_dict()
    assert data["session_format"] == 4 and data["max_steps"] == 300 and data["assist"] == 0.2
    assert "session" not in data and TrainConfig.from_dict(json.loads(json.dumps(data))) == config


R3_TASK = {"action_set": "gentle", "lane_changes": "sumo", "reward": "smooth"}
"""Release r3's task: what its shipped policies' checkpoints name beside the defaults."""
SHIPPED_FORMATS = {"urban-ppo": (4, "sumo", R3_TASK), "urban-lfppo": (4, "sumo", R3_TASK),
                   str(UNGUARDED_POLICY): (None, "none", {})}
"""Each pinned ``train/policies/*.pt``: the session format its config names (None: flat keys from before the
format key), the guard that format means and the settings it was trained in beside the defaults: urban-ppo
and urban-lfppo are release r3's (guarded, the gentle actions, SUMO's lane changes, the smooth reward), the
suite's unguarded fixture is run lf2 (shipped as urban-lfppo before r2)."""


@pytest.mark.parametrize("name", sorted(SHIPPED_FORMATS))
def test_the_shipped_policies_read_as_they_were_trained(name: str) -> None:
    fmt, guard, task = SHIPPED_FORMATS[name]
    path = Path(name) if name.endswith(".pt") else POLICIES / f"{name}.pt"
    cfg = torch.load(path, map_location="cpu", weights_only=False)["config"]
    reward = task.get("reward", "signal")
    assert cfg.get("session_format") == fmt and cfg["reward"] == reward
    assert TrainConfig.from_dict(cfg).session == train_session(guard=guard, **task)
    assert policy_session(cfg) == {"decision_ticks": 10, "action_set": "skills", "guard": guard,
                                   "lane_changes": "route", "idle_ticks": 300, **task,
                                   "reward": REWARD_PRESETS[reward]}


def test_checkpoint_configs_of_every_era() -> None:
    # aefe582..: the session's flags as TrainConfig fields (no stall_ticks, no insert_timeout_s)
    era1 = {"algo": "ppo", "scenario": "urban", "max_steps": 900, "decision_ticks": 5, "idle_ticks": 120,
            "reward": "legacy", "action_set": "speed", "actor_radius_m": 50.0, "assist": 0.5}
    want = replace(TRAIN_SESSION, max_steps=900, decision_ticks=5, idle_ticks=120, reward=LEGACY,
                   action_set="speed", actor_radius_m=50.0, guard="none")
    assert TrainConfig.from_dict(era1).session == want
    assert policy_session(era1) == want.policy_fields()
    # before decision intervals: every tick, the accel set, legacy rewards (for the trainer too, which read
    # them as the skills set decided every 10 ticks before this format table)
    era0 = {"algo": "ppo", "scenario": "urban", "max_steps": 400, "actor_radius_m": None, "assist": 0.0}
    old = replace(SessionConfig(), max_steps=400, decision_ticks=1, action_set="accel", reward=LEGACY, guard="none")
    assert TrainConfig.from_dict(era0).session == old
    assert policy_session(era0) == {"decision_ticks": 1, "action_set": "accel", "guard": "none",
                                    "lane_changes": "route", "idle_ticks": 300, "reward": LEGACY}


def test_bc_checkpoints_before_the_format_key_act_in_progress_rewards() -> None:
    bc = {"algo": "bc", "scenario": "urban", "seed": 2, "decision_ticks": 10, "action_set": "skills",
          "dataset": "all", "epochs": 2, "val_fraction": 0.1, "fit_value": False, "threads": 1, "run_name": "b",
          "ppo": {"lr": 3e-4}}
    assert policy_session(bc) == {"decision_ticks": 10, "action_set": "skills", "guard": "none",
                                  "lane_changes": "route", "idle_ticks": 300, "reward": PROGRESS}


def test_the_policy_topic_header_of_learners_before_the_format_key() -> None:
    old = json.dumps({"decision_ticks": 5, "action_set": "speed", "idle_ticks": 120,
                      "reward": asdict(LEGACY)}, sort_keys=True).encode()
    actor = SessionConfig(max_steps=300, actor_radius_m=80.0)
    want = replace(actor, decision_ticks=5, action_set="speed", idle_ticks=120, reward=LEGACY)
    assert adopt_session(actor, old) == replace(want, guard="none")  # before guards
    learner = train_session(max_steps=999, decision_ticks=5, action_set="speed", idle_ticks=120, reward="legacy")
    assert json.loads(session_header(learner))["reward"] == "legacy"
    assert adopt_session(actor, session_header(learner)) == want  # the learner's length is not the actor's
    for bad in (b'{"decision_ticks": 5}', b"[1, 2]", b'{"decision_ticks": 5, "action_set": "speed", '
                b'"idle_ticks": 120, "reward": "nope"}', b"{"):
        with pytest.raises(FormatError, match="session settings this actor cannot use"):
            adopt_session(actor, bad)


def test_recordings_of_every_format() -> None:
    """``run_start``'s ``session`` is ``asdict(SessionConfig)`` (resim and dataset build read it)."""
    now = SessionConfig(max_steps=300, assist=0.5, idle_ticks=50, reward=CUSTOM)
    assert session_of({"session": json.loads(json.dumps(asdict(now)))}) == now
    weights = {k: v for k, v in asdict(LEGACY).items()
               if k not in ("idle_per_tick", "red_approach", "red_margin_mps2", "red_approach_yellow")}
    old = {"max_steps": 2000, "stall_ticks": 1200, "actor_radius_m": None, "leader_lookahead_m": 100.0,
           "insert_timeout_s": 60.0, "reward": weights}  # before decision intervals
    got = session_of({"session": old})
    assert (got.decision_ticks, got.action_set, got.max_steps) == (1, "accel", 2000)
    assert asdict(got.reward) == {**asdict(SessionConfig().reward), **weights}  # as resim read it before


def test_lane_changes_arrived_in_format_4_and_older_data_means_route() -> None:
    sumo_lanes = SessionConfig(lane_changes="sumo")
    assert SessionConfig.from_dict(json.loads(json.dumps(sumo_lanes.to_dict()))) == sumo_lanes
    three = {k: v for k, v in sumo_lanes.to_dict().items() if k != "lane_changes"} | {"session_format": 3}
    assert SessionConfig.from_dict(three) == SessionConfig()
    header = json.dumps({k: v for k, v in json.loads(session_header(replace(TRAIN_SESSION, lane_changes="sumo"))).items()
                         if k != "lane_changes"} | {"session_format": 3}).encode()
    assert adopt_session(SessionConfig(lane_changes="sumo"), header).lane_changes == "route"  # a format-3 learner's
    with pytest.raises(ConfigError, match="lane changes") as exc:
        SessionConfig(lane_changes="any")
    assert exc.value.flag == "--lane-changes"


def test_dataset_manifests_read_their_session_keys() -> None:
    m = {"decision_ticks": 5, "action_set": "speed", "reward": asdict(LEGACY), "name": "d"}
    assert manifest_session(m) == SessionConfig(decision_ticks=5, action_set="speed", reward=LEGACY, guard="none")


@pytest.mark.parametrize(("data", "match"), [
    ({"session_format": 5}, "format 5"),
    ({"session_format": 4, "lane_changes": "all"}, "lane changes"),
    ({"session_format": "2"}, "format '2'"),
    ({"session_format": 2, "leader_lookahead_m": 1.0}, "leader_lookahead_m"),
    ({"decision_ticks": 10, "max_step": 5}, "max_step"),
    ({"session_format": 2, "decision_ticks": 0}, "decision ticks"),
    ({"session_format": 2, "max_steps": "many"}, "bad session settings"),
    ({"session_format": 2, "reward": {"bonus": 1.0}}, "bad session settings"),
])
def test_data_of_no_format_is_a_format_error(data: dict[str, object], match: str) -> None:
    with pytest.raises(FormatError, match=match):
        SessionConfig.from_dict(data)
