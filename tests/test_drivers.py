"""The drivers that let SUMO drive: ``idm`` gives the ego the Intelligent Driver Model, ``sumo`` Krauss."""

from __future__ import annotations

import json

import pytest

from drivelog.errors import UsageError
from drivelog.ingest.sim.drivers import car_follow_model, make_driver
from drivelog.ingest.sim.scenarios import EGO_ID, get_scenario
from drivelog.ingest.sim.session import Session, SessionConfig
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.mcap_io import RunFile

from .support import SHARED_NETWORKS

SPEED, GAP, LEADER_SPEED, LEADER_DECEL = 10.0, 20.0, 5.0, 4.5
"""A leader 20 m ahead, 5 m/s slower: Krauss (no imperfection, sigma 0) still speeds up, since its safe speed is
above 10 m/s; IDM, whose desired gap at 10 m/s closing at 5 m/s is about 18 m plus the braking term, slows."""
EGO_ACCEL_MPS2 = 3.0
"""The ego vType's ``accel`` (``scenarios.plan_episode``)."""


def _follow_speeds(driver: str) -> tuple[float, dict[str, float]]:
    """The ego's and the background's next speed (SUMO's ``getFollowSpeed``) in the same situation, at tick 0
    of the same episode, driven by ``driver``."""
    sc = get_scenario("urban")
    with Session(sc, sc.network(SHARED_NETWORKS), SessionConfig(max_steps=20)) as session:
        session.begin_episode(0, 7, controlled=False, car_follow_model=car_follow_model(make_driver(driver)))
        v = session._sim.t.vehicle
        follow = {vid: v.getFollowSpeed(vid, SPEED, GAP, LEADER_SPEED, LEADER_DECEL) for vid in v.getIDList()}
    return follow.pop(EGO_ID), follow


def test_idm_and_sumo_drive_the_ego_with_their_models() -> None:
    idm, idm_background = _follow_speeds("idm")
    krauss, krauss_background = _follow_speeds("sumo")
    assert krauss == pytest.approx(SPEED + EGO_ACCEL_MPS2 * 0.05)  # Krauss: free acceleration, safe speed higher
    assert idm < SPEED  # IDM brakes for the closing leader
    assert idm_background == krauss_background and len(idm_background) > 10  # the background stays Krauss
    default, _ = _follow_speeds("random")  # a driver that chooses actions: SUMO's default, Krauss
    assert default == krauss


@pytest.mark.parametrize(("driver", "model"), [("idm", "IDM"), ("sumo", "Krauss")])
def test_the_recording_names_the_egos_model(make_run, driver: str, model: str) -> None:
    """The episode's SUMO options carry the model (what ``sumo`` alone needs to re-simulate it); the route file
    is the same whoever drives."""
    run = make_run(driver=driver, episodes=1, max_steps=20)
    with RunFile(run.path) as rf:
        starts = [json.loads(rec.detail_json) for _c, rec in rf.records([Channel.EVENTS])
                  if isinstance(rec, codec.Event) and rec.kind == "episode_start"]
        routes = rf.attachments()["episode-0000.rou.xml"]
    args = starts[0]["sumo_args"]
    assert args[args.index("--default.carfollowmodel") + 1] == model
    policy_like = make_run(driver="random", episodes=1, max_steps=20)
    with RunFile(policy_like.path) as rf:
        assert rf.attachments()["episode-0000.rou.xml"] == routes
    assert b'id="car" carFollowModel="Krauss"' in routes and b'carFollowModel="IDM"' not in routes


def test_unknown_driver_names_the_flag_and_the_choices() -> None:
    with pytest.raises(UsageError, match="idm, sumo, random") as info:
        make_driver("krauss")
    assert info.value.flag == "--driver"


def test_a_policy_of_the_45_field_observation_drives_on_todays_observation() -> None:
    """``model_from_state`` widens an earlier observation's policy with zero weights: on today's observation
    its actions and values are the old network's on the fields it knew, whatever the new fields hold."""
    import torch

    from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM, OBS_FIELDS, OBS_LAYOUTS
    from drivelog.train.core.policy import ActorCritic
    from drivelog.train.core.policy_driver import model_from_state

    old = ActorCritic(45, N_ACTIONS, 16, seed=3)
    widened = model_from_state(old.state_dict(), 16)
    obs = torch.randn(64, OBS_DIM, generator=torch.Generator().manual_seed(4))
    known = obs[:, [OBS_FIELDS.index(name) for name in OBS_LAYOUTS[45]]]
    assert known.shape[1] == 45 < OBS_DIM
    with torch.no_grad():
        assert torch.allclose(widened.dist(obs).logits, old.dist(known).logits, atol=1e-6)
        assert torch.allclose(widened.value(obs), old.value(known), atol=1e-6)
        moved = obs.clone()
        moved[:, OBS_FIELDS.index("turn_foes")] += 5.0  # a field it never saw changes nothing
        assert torch.equal(widened.dist(moved).logits, widened.dist(obs).logits)


def test_a_constant_action_drives_as_holding_it_in_the_gymnasium_env(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """``eval --driver action:follow`` (the trivial baseline beside a policy) drives its held-out episodes as
    holding ``follow`` through ``DriveEnv`` does: same outcome, ticks and distance, episode by episode."""
    from drivelog.ingest.sim.shaping import SKILL_ACTIONS
    from drivelog.store.home import Home
    from drivelog.train.env import DriveEnv, EnvConfig
    from drivelog.train.evaluation.evaluate import EvalConfig, evaluate

    result = evaluate(Home(tmp_path), EvalConfig(driver="action:follow", episodes=2,
                                                 session=SessionConfig(max_steps=300)))
    follow = [a.name for a in SKILL_ACTIONS].index("follow")
    with DriveEnv(EnvConfig.of("urban", max_steps=300)) as env:
        for row in result.rows:
            env.reset(seed=row["seed"])
            done, info = False, {}
            while not done:
                _obs, _r, terminated, truncated, info = env.step(follow)
                done = terminated or truncated
            metrics = info["metrics"]
            assert (info["outcome"], metrics["steps"]) == (row["outcome"], row["steps"])
            assert (metrics["distance_m"], metrics["emergency_brakes"]) == (row["distance_m"], row["emergency_brakes"])
    assert {r["algo"] for r in result.rows} == {"action:follow"} and result.eval_id.startswith("eval-action-follow-")
    with pytest.raises(UsageError, match="no action named"):
        EvalConfig(driver="action:fly", episodes=1)


def test_action_set_slash_name_picks_that_set_s_action() -> None:
    from drivelog.ingest.sim.drivers import ConstantDriver
    from drivelog.ingest.sim.shaping import SPEED_ACTIONS

    skills, speed = ConstantDriver("v100"), ConstantDriver("speed/v100")  # v100 is in both: skills first
    assert skills.session_hints == {"action_set": "skills"} and speed.session_hints == {"action_set": "speed"}
    assert SPEED_ACTIONS[speed.index].name == "v100" and not SPEED_ACTIONS[speed.index].follows_leader
    with pytest.raises(UsageError, match="no action set 'fast'"):
        ConstantDriver("fast/v100")
    with pytest.raises(UsageError, match="no action named 'follow' in the speed set"):
        ConstantDriver("speed/follow")


def test_eval_ids_name_sumo_lane_changes_for_drivers_that_act() -> None:
    from drivelog.train.evaluation.evaluate import EvalConfig, default_eval_id

    lanes = SessionConfig(lane_changes="sumo")
    assert default_eval_id({}, EvalConfig(driver="action:speed/v100", episodes=5, session=lanes), "urban") == \
        "eval-action-speed-v100-sumolanes-urban-b0-n5"
    assert default_eval_id({}, EvalConfig(driver="sumo", episodes=5, session=lanes), "urban") == \
        "eval-sumo-urban-b0-n5"  # SUMO drives its own ego: the setting does not apply
    assert default_eval_id({}, EvalConfig(driver="action:follow", episodes=5), "urban") == \
        "eval-action-follow-urban-b0-n5"
