"""One SessionConfig per run: the train, env, eval and actor configs contain it, every verb's session flags are
generated from it, and a checkpoint's config keeps the flat keys every checkpoint so far carried."""

from __future__ import annotations

from dataclasses import replace

import pytest

from drivelog import cli
from drivelog.errors import ConfigError
from drivelog.ingest.sim.session import SessionConfig
from drivelog.ingest.sim.shaping import REWARD_PRESETS
from drivelog.train.base.run_config import TRAIN_SESSION, TrainConfig, train_session
from drivelog.train.core.session_hints import policy_session
from drivelog.train.env import EnvConfig


def test_a_checkpoint_config_round_trips_with_flat_session_keys() -> None:
    custom = replace(REWARD_PRESETS["signal"], success=7.0)
    config = TrainConfig(seed=4, assist=0.2, session=train_session(max_steps=300, decision_ticks=5, reward=custom))
    data = config.to_dict()
    assert "session" not in data and data["max_steps"] == 300 and data["decision_ticks"] == 5
    assert data["reward"]["success"] == 7.0 and data["assist"] == 0.2  # custom weights; the curriculum's assist
    assert TrainConfig.from_dict(data) == config
    assert policy_session(data)["reward"] == custom and policy_session(data)["decision_ticks"] == 5
    assert TrainConfig().to_dict()["reward"] == "signal"


def test_an_old_checkpoint_config_still_reads() -> None:
    old = {"algo": "ppo", "scenario": "urban", "max_steps": 2000, "decision_ticks": 10, "idle_ticks": 300,
           "reward": "progress", "action_set": "skills", "actor_radius_m": None, "assist": 0.5}
    config = TrainConfig.from_dict(old)
    # a checkpoint from before the guard was trained unguarded, whatever today's default
    assert config.session == replace(TRAIN_SESSION, reward=REWARD_PRESETS["progress"], guard="none")
    assert config.assist == 0.5 and config.session.assist == 0.0


def test_the_session_assist_is_the_curriculum_s() -> None:
    with pytest.raises(ConfigError, match="curriculum"):
        TrainConfig(session=SessionConfig(assist=0.5))


def test_env_config_of_takes_session_fields_and_a_preset_name() -> None:
    env = EnvConfig.of("suburban", max_steps=600, reward="legacy", decision_ticks=4)
    assert env.scenario == "suburban" and env.session.max_steps == 600 and env.session.decision_ticks == 4
    assert env.session.reward == REWARD_PRESETS["legacy"]
    assert EnvConfig().session == TRAIN_SESSION
    with pytest.raises(ConfigError, match="max_steps"):
        EnvConfig.of(max_steps=1)


@pytest.mark.parametrize(("verb", "flags"), [
    ("train", ("--max-steps", "--decision-ticks", "--idle-ticks", "--reward", "--action-set", "--actor-radius")),
    ("eval", ("--max-steps", "--actor-radius")),
    ("actor", ("--max-steps", "--actor-radius")),
    ("record", ("--max-steps", "--decision-ticks", "--reward", "--actor-radius")),
])
def test_every_verb_s_session_flags_come_from_session_config(verb: str, flags: tuple[str, ...]) -> None:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices[verb]
    dests = {o: a.dest for a in sub._actions for o in a.option_strings}
    assert all(dests[f] == "session." + f[2:].replace("-", "_").replace("actor_radius", "actor_radius_m")
               for f in flags), dests
    args = parser.parse_args([verb, "--max-steps", "77"] + (["--checkpoint", "x.pt"] if verb == "eval" else []))
    assert getattr(args, "session.max_steps") == 77
