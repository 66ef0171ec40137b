"""DriveEnv: gymnasium's checker, terminated vs truncated, and the env seeing exactly what a recording holds."""

from __future__ import annotations

import gc
import warnings
import weakref
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from drivelog.errors import ConfigError, SimulationError
from drivelog.ingest.sim.scenarios import EGO_ID
from drivelog.ingest.sim.shaping import N_ACTIONS, OBS_DIM, OBS_FIELDS
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.mcap_io import RunFile
from drivelog.train.core.policy_driver import load_policy_driver
from drivelog.train.env import DriveEnv, EnvConfig, obs_bounds

from .support import SHARED_NETWORKS, UNGUARDED_POLICY

FULL_SPEED, STOP = 7, 0  # the speed set's v100 and v000


@pytest.fixture
def env() -> Iterator[DriveEnv]:
    with DriveEnv(EnvConfig.of(max_steps=120), networks_dir=SHARED_NETWORKS) as made:
        yield made


def test_passes_gymnasiums_checker(env: DriveEnv) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    # the only warning: no registered spec (made without gymnasium.make), so the checker cannot re-make the env
    assert [str(w.message) for w in caught if "spec" not in str(w.message)] == []
    assert env.observation_space.shape == (OBS_DIM,) and env.observation_space.dtype == np.float32
    assert env.action_space.n == N_ACTIONS


def test_bounds_cover_every_field() -> None:
    low, high = obs_bounds()
    assert low.shape == high.shape == (len(OBS_FIELDS),) and bool(np.all(low < high))


def test_observations_of_real_ticks_lie_inside_the_bounds() -> None:
    """Every observation SUMO's driver produces on an urban episode (lights, queues, junctions) lies inside the
    declared space, and the signal and junction-foe features are live (not stuck at their "none" value)."""
    from drivelog.ingest.sim.scenarios import get_scenario
    from drivelog.ingest.sim.session import Session

    scenario = get_scenario("urban")
    low, high = obs_bounds()
    seen = []
    with Session(scenario, scenario.network(SHARED_NETWORKS)) as session:
        tick = session.begin_episode(0, 1000000005, controlled=False)
        seen.append(tick.ego.obs)
        while not tick.outcome and len(seen) < 1200:
            tick = session.step(None)
            seen.append(tick.ego.obs)
    obs = np.asarray(seen, dtype=np.float32)
    outside = np.argwhere((obs < low) | (obs > high))
    assert outside.size == 0, [(OBS_FIELDS[j], float(obs[i, j])) for i, j in outside[:5]]
    column = {name: obs[:, k] for k, name in enumerate(OBS_FIELDS)}
    assert len(set(np.round(column["tls_change"], 2).tolist())) > 20  # a countdown, not a constant
    assert column["tls_change"].min() < 0.2 and (column["foe_time"] < 1.0).any()
    assert (column["foe_ego_distance"] < 1.0).any()


def test_truncated_at_the_time_limit_terminated_at_a_real_end(env: DriveEnv) -> None:
    obs, info = env.reset(seed=7002)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs) and info["step"] == 0
    flags = []
    while True:  # standing at the start: 120 ticks are 12 decisions of 10 ticks (the last one 9)
        obs, reward, terminated, truncated, info = env.step(STOP)
        flags.append((terminated, truncated))
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        if terminated or truncated:
            break
    assert flags[-1] == (False, True) and info["outcome"] == "timeout" and len(flags) == 12
    assert not any(a or b for a, b in flags[:-1]) and info["metrics"]["steps"] == 120
    last = env.last_tick  # the last tick is a held one (119 = 110 + 9), and is built whole for last_tick
    assert last is not None and last.ego.step == 119 and last.done and last.reward_terms
    assert len(last.actors) > 0 and len(last.tls.state) == len(last.tls.id) > 0 and len(last.ego.obs) == OBS_DIM
    with pytest.raises(SimulationError):
        env.step(STOP)


def test_unguarded_full_speed_terminates_at_a_red_light_or_a_collision() -> None:
    """Without the guard (SUMO's safety checks, the default, would brake for both), full speed through the grid
    ends the episode as terminated, not truncated, with the terminal penalty in the last step's reward."""
    with DriveEnv(EnvConfig.of(max_steps=120, guard="none"), networks_dir=SHARED_NETWORKS) as env:
        env.reset(seed=7006)
        for _ in range(12):
            _obs, reward, terminated, truncated, info = env.step(FULL_SPEED)
            if terminated or truncated:
                break
    assert (terminated, truncated) == (True, False) and info["outcome"] in ("red_light", "collision")
    assert reward < -4.0


def test_an_ego_leaving_the_network_on_a_held_tick_ends_with_a_whole_observation(env: DriveEnv) -> None:
    """The ego taken out of the network by SUMO's step on a held tick (put at its route's end, it arrives):
    the episode ends, and the final observation is a whole one (the decision tick's, the last the ego was
    observed at), not the held tick's empty one."""
    obs, _ = env.reset(seed=7002)
    obs, *_ = env.step(FULL_SPEED)
    session = env._require_session()
    step_raw, calls = session.step_raw, []

    def arrive_in_the_third_tick(*args: object, **kwargs: object) -> object:
        calls.append(1)
        if len(calls) == 3:  # the route cut to the ego's edge, the ego put at its lane's end: it arrives
            vehicle = session._sim.t.vehicle  # during the coming step
            lane = vehicle.getLaneID(EGO_ID)
            vehicle.setRoute(EGO_ID, [vehicle.getRoadID(EGO_ID)])
            vehicle.moveTo(EGO_ID, lane, session._sim.t.lane.getLength(lane) - 0.1)
        return step_raw(*args, **kwargs)

    session.step_raw = arrive_in_the_third_tick  # type: ignore[method-assign]
    final, _reward, terminated, truncated, info = env.step(FULL_SPEED)
    assert len(calls) == 3 and (terminated, truncated) == (True, False) and info["outcome"] == "success"
    assert final.shape == (OBS_DIM,) and env.observation_space.contains(final)
    assert np.array_equal(final, obs)  # the decision tick's observation, repeated
    assert env.last_tick is not None and env.last_tick.ego.step == 13 and env.last_tick.done


def _play(env: DriveEnv, seed: int, choose: Callable[[int], int]) -> list[tuple[object, ...]]:
    """Every value ``env`` returns over episode ``seed``, the action of step k ``choose(k)``."""
    obs, _ = env.reset(seed=seed)
    steps: list[tuple[object, ...]] = [(obs.tobytes(),)]
    for k in range(10_000):
        obs, reward, terminated, truncated, info = env.step(choose(k))
        steps.append((obs.tobytes(), reward, terminated, truncated, info["step"], info["outcome"]))
        if terminated or truncated:
            assert env.last_tick is not None
            return [*steps, (info["metrics"], env.last_tick.reward_terms)]
    raise AssertionError("the episode did not end")


def test_lean_held_ticks_change_nothing_the_env_returns() -> None:
    """DriveEnv's held ticks read only the tick rules' inputs from SUMO (``lean``: the ego, its leader, next
    light and lane; no other vehicle, light state or junction foe). The same episodes with every tick read whole
    return the same observations, rewards, ends and episode metrics, to the bit: an unguarded policy's (run lf2,
    ``UNGUARDED_POLICY``: a success and a collision, following leaders through junctions) and random actions'
    (red lights)."""
    driver = load_policy_driver(UNGUARDED_POLICY)
    rng = np.random.default_rng(5)
    random_plans = {seed: rng.integers(N_ACTIONS, size=100).tolist() for seed in (7001, 7006)}
    with DriveEnv(EnvConfig.of(max_steps=2000, **driver.session_hints), networks_dir=SHARED_NETWORKS) as env:

        def policy(_k: int) -> int:
            assert env.last_tick is not None
            return driver.act(env.last_tick.ego).action

        def episodes() -> list[list[tuple[object, ...]]]:
            return [_play(env, 9000001, policy), _play(env, 9000002, policy),
                    *(_play(env, seed, plan.__getitem__) for seed, plan in random_plans.items())]

        session = env._require_session()
        step_raw = session.step_raw
        lean = episodes()
        session.step_raw = lambda *a, **k: step_raw(*a, **{**k, "lean": False})  # type: ignore[method-assign]
        whole = episodes()
    assert [steps[-2][-1] for steps in lean] == ["collision", "success", "red_light", "red_light"]
    assert lean == whole


def test_env_sees_exactly_what_a_recording_holds(make_run, env: DriveEnv) -> None:
    env.close()  # one simulation per process: the recorder needs it
    run = make_run(driver="random", seed=7, episodes=1, max_steps=80)
    with RunFile(run.path) as rf:
        ego = [rec for _c, rec in rf.records([Channel.EGO]) if isinstance(rec, codec.Ego)]
    with DriveEnv(EnvConfig.of(max_steps=80), networks_dir=Path(run.path).parents[1] / "networks") as again:
        obs, _ = again.reset(seed=7000)  # run seed 7, episode 0
        assert np.array_equal(obs, np.asarray(ego[0].obs, dtype=np.float32))
        ticks = again.config.session.decision_ticks
        for k in range(0, len(ego) - 1, ticks):  # decision k's action held, then the state `ticks` later
            assert not ego[k].action_held and all(e.action_held for e in ego[k + 1:k + ticks][:len(ego) - k - 2])
            obs, reward, terminated, truncated, _ = again.step(ego[k].action)
            held = ego[k + 1:k + ticks + 1]
            nxt = held[-1]
            assert np.array_equal(obs, np.asarray(nxt.obs, dtype=np.float32)), k
            assert reward == pytest.approx(sum(e.reward for e in held), abs=1e-12), k
            assert (terminated, truncated) == (nxt.terminated, nxt.truncated), k
    assert ego[-1].terminated or ego[-1].truncated


def test_bad_seed_and_action_are_refused(env: DriveEnv) -> None:
    with pytest.raises(ConfigError):
        env.reset(seed=2**31)
    env.reset(seed=1)
    with pytest.raises(ConfigError):
        env.step(N_ACTIONS)


def test_the_sessions_long_lived_objects_are_out_of_the_collectors_reach(env: DriveEnv) -> None:
    """Entering a session freezes what is alive (``gc.freeze``): the parsed network is in no generation, so the
    full collections during stepping do not traverse it again and again; objects made later still are."""
    session = env._require_session()
    tracked = {id(o) for o in gc.get_objects()}
    assert id(session.roadnet.edges) not in tracked and gc.get_freeze_count() > 0
    env.reset(seed=3)
    env.step(0)
    assert env.last_tick is not None and gc.is_tracked(env.last_tick.events)
    assert id(env.last_tick.events) in {id(o) for o in gc.get_objects()}


def test_a_closed_session_is_freed_though_entering_one_freezes_the_heap() -> None:
    """``gc.freeze`` keeps whatever cyclic garbage exists at that moment for good, so a session must not be
    such garbage: once closed and dropped, it, its episode state and its ticks are gone, session after session."""
    gone = []
    for seed in (1, 2):
        with DriveEnv(EnvConfig.of(max_steps=60), networks_dir=SHARED_NETWORKS) as made:
            made.reset(seed=seed)
            made.step(0)
            session = made._require_session()
            refs = (weakref.ref(session), weakref.ref(session._ep), weakref.ref(session._ep.ticks))
        del made, session
        gone.append([r() is None for r in refs])
    assert gone == [[True, True, True], [True, True, True]]
