"""The learnable task: decisions apart from ticks, an action set random exploration moves in, per-decision
discounting, the assist curriculum (never in evaluation), the gymnasium ids, and learning itself."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from drivelog.errors import ConfigError, FormatError
from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.scenarios import EGO_ID
from drivelog.ingest.sim.session import SPEED_MODE_ASSISTED, SPEED_MODE_CONTROLLED, Session, SessionConfig
from drivelog.ingest.sim.session_types import LANE_CHANGE_MODE_CONTROLLED, LANE_CHANGE_MODE_SUMO, LANE_CHANGES
from drivelog.ingest.sim.shaping import (
    ACCEL_ACTIONS,
    GENTLE_ACTIONS,
    GENTLE_SETTLE,
    GUARDED_BRAKE,
    GUARDS,
    MAX_BRAKE,
    OBS_DIM,
    OBS_FIELDS,
    REWARD_PRESETS,
    SKILL_ACTIONS,
    SPEED_ACTIONS,
    red_ahead_m,
    reward_preset,
    session_actions,
    signal_reach,
    speed_control,
)
from drivelog.ingest.sim.tickrules import drive_accel
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RunFile
from drivelog.store.metrics import EMERGENCY_BRAKE_MPS2
from drivelog.train import registration
from drivelog.train.base.run_config import TrainConfig, assist_at, train_session
from drivelog.train.core.ppo import compute_gae
from drivelog.train.env import DriveEnv, EnvConfig
from drivelog.train.sources.rollout import TransitionCollector
from drivelog.train.trainer import Trainer

from .support import SHARED_NETWORKS, run_cli

RANDOM_SPEED_FLOOR_MPS = 2.0
"""A uniform-random policy on urban must move at least this fast on average (the old action set: 0.09 m/s)."""


def test_random_exploration_moves_on_urban() -> None:
    speeds: list[float] = []
    rng = np.random.default_rng(3)
    with DriveEnv(EnvConfig.of(max_steps=600), networks_dir=SHARED_NETWORKS) as env:
        for seed in (11, 12):
            env.reset(seed=seed)
            while True:
                *_, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
                speeds.append(env.last_tick.ego.speed_mps)  # type: ignore[union-attr]
                if terminated or truncated:
                    break
    assert np.mean(speeds) > RANDOM_SPEED_FLOOR_MPS
    # the old set's mean acceleration is negative, the new set's mean target is a real speed
    assert np.mean([a.accel_mps2 for a in ACCEL_ACTIONS]) < -0.5
    assert np.mean([a.target_speed or 0.0 for a in SPEED_ACTIONS]) > 0.3


def test_stop_brakes_hard_enough_for_a_light_from_the_limit() -> None:
    speed, travelled = 13.89, 0.0
    while speed > 0:
        accel = speed_control(0.0, speed, 0.05)
        travelled += speed * 0.05
        speed = max(0.0, speed + accel * 0.05)
    assert travelled < 25.0  # a stop line seen at 25 m is always reachable from 50 km/h


def _drive_to(target: float, speed: float, *, gentle: bool, ticks: int = 200) -> list[float]:
    """The accelerations the target-speed controller asks for, tick by tick, on a free road."""
    accels = []
    for _ in range(ticks):
        accels.append(speed_control(target, speed, 0.05, gentle))
        speed = max(0.0, speed + accels[-1] * 0.05)
    return accels


def test_the_gentle_controller_reaches_its_target_without_a_jump() -> None:
    assert [a.target_speed for a in GENTLE_ACTIONS] == [a.target_speed for a in SPEED_ACTIONS]
    assert all(a.gentle for a in GENTLE_ACTIONS) and not any(a.gentle for a in SPEED_ACTIONS)
    for target, start in ((13.89, 12.5), (12.5, 13.89), (13.89, 0.0), (0.0, 5.0)):
        sharp, gentle = _drive_to(target, start, gentle=False), _drive_to(target, start, gentle=True)
        step = [abs(b - a) for a, b in zip(gentle, gentle[1:], strict=False)]
        # the speed set's controller jumps to the error's rate on its last tick; the gentle one never jumps by
        # more than its settling acceleration, and a change of target asks for less at its first tick
        assert max(abs(b - a) for a, b in zip(sharp, sharp[1:], strict=False)) > 2.0
        assert max(step) <= GENTLE_SETTLE + 1e-9, (target, start, max(step))
        assert abs(gentle[0]) <= abs(sharp[0])
        speed = start + 0.05 * sum(gentle)
        assert abs(speed - target) < 1e-6 and gentle[-1] == 0.0  # arrived, and holds the target exactly


def test_the_held_action_is_recorded_on_every_tick_of_its_interval(tmp_path: Path) -> None:
    config = RunConfig(scenario="urban", driver="random", seed=5, episodes=1,
                       session=SessionConfig(max_steps=57, decision_ticks=10))
    summary = Recorder(Home(tmp_path), config, make_driver("random")).record()
    assert summary.path is not None
    with RunFile(summary.path) as run:
        egos = [codec.decode(Channel.EGO, m.data) for m in run.messages([Channel.EGO])]
    assert [e.step for e in egos] == list(range(len(egos)))  # every tick recorded at 20 Hz
    for ego in egos[:-1]:
        assert isinstance(ego, codec.Ego)
        decision = egos[ego.step - ego.step % 10]
        assert ego.action_held == (ego.step % 10 != 0)
        assert ego.action == decision.action and ego.action >= 0  # type: ignore[union-attr]
        assert math.isnan(ego.behaviour_logprob) == ego.action_held
    assert egos[-1].action == -1  # type: ignore[union-attr]
    with RunFile(summary.path) as run:
        assert '"decision_ticks": 10' in str(run.metadata())


def _ego(step: int, *, reward: float = 0.0, held: bool = False, value: float = 0.0, done: bool = False,
         truncated: bool = False) -> codec.Ego:
    return codec.Ego(episode=0, step=step, sim_time_ns=step * 50_000_000, obs=[0.0] * OBS_DIM, reward=reward,
                     action=-1 if (done or truncated) else 1, action_held=held, value=value,
                     behaviour_logprob=math.nan if held or done or truncated else -1.0,
                     terminated=done, truncated=truncated)


def test_discounting_is_per_decision() -> None:
    """Decisions at ticks 0, 2 and 4 (two ticks each, the last cut short by the end at tick 5): three
    transitions whose rewards are the tick sums, discounted once per decision."""
    ticks = [_ego(0, value=0.5), _ego(1, reward=1.0, held=True), _ego(2, reward=2.0, value=0.25),
             _ego(3, reward=4.0, held=True), _ego(4, reward=8.0, value=0.125), _ego(5, reward=16.0, done=True)]
    collector = TransitionCollector(lambda obs: 99.0)
    for ego in ticks:
        collector.add(ego)
    arrays = collector.arrays()
    assert arrays["rewards"].tolist() == [3.0, 12.0, 16.0]
    assert arrays["terminated"].tolist() == [False, False, True]
    assert arrays["next_values"].tolist() == [0.25, 0.125, 0.0]
    gamma = 0.5
    _, returns = compute_gae(torch.tensor(arrays["rewards"]), torch.tensor(arrays["values"]),
                             torch.tensor(arrays["next_values"]), torch.tensor(arrays["terminated"]),
                             torch.tensor(arrays["truncated"]), gamma, 1.0)
    assert returns.tolist() == pytest.approx([3 + gamma * 12 + gamma**2 * 16, 12 + gamma * 16, 16])


def test_a_truncated_last_decision_bootstraps_from_the_final_observation() -> None:
    ticks = [_ego(0, value=1.0), _ego(1, reward=1.0, held=True), _ego(2, reward=1.0, truncated=True)]
    collector = TransitionCollector(lambda obs: 7.0)
    for ego in ticks:
        collector.add(ego)
    arrays = collector.arrays()
    assert arrays["rewards"].tolist() == [2.0] and arrays["truncated"].tolist() == [True]
    assert arrays["next_values"].tolist() == [7.0]


def test_curriculum_schedule_falls_to_zero_over_the_budget_share() -> None:
    assert [assist_at(1.0, 0.4, i / 10) for i in range(6)] == pytest.approx([1.0, 0.75, 0.5, 0.25, 0.0, 0.0])
    assert assist_at(1.0, 0.0, 0.0) == 0.0


def _ego_modes(monkeypatch: pytest.MonkeyPatch, getter: str) -> list[int]:
    """Record the ego's SUMO mode that libsumo's ``vehicle.<getter>`` reads (``getSpeedMode``,
    ``getLaneChangeMode``) at the start of every episode any session begins."""
    modes: list[int] = []
    original = Session.begin_episode_raw

    def spy(self: Session, episode: int, seed: int, *, controlled: bool, **kwargs):  # type: ignore[no-untyped-def]
        raw = original(self, episode, seed, controlled=controlled, **kwargs)
        modes.append(int(getattr(self._sim.t.vehicle, getter)(EGO_ID)))
        return raw

    monkeypatch.setattr(Session, "begin_episode_raw", spy)
    return modes


def _speed_modes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    return _ego_modes(monkeypatch, "getSpeedMode")


def test_assisted_training_episodes_let_sumo_enforce_lights(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    modes = _speed_modes(monkeypatch)
    config = RunConfig(scenario="urban", driver="random", seed=5, episodes=2,
                       session=SessionConfig(max_steps=20, assist=1.0))
    Recorder(Home(tmp_path), config, make_driver("random")).record()
    assert modes == [SPEED_MODE_ASSISTED, SPEED_MODE_ASSISTED]


def test_the_curriculum_never_applies_during_evaluation(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from drivelog.train.base.run_config import TrainConfig
    from drivelog.train.evaluation.evaluate import EvalConfig, evaluate
    from drivelog.train.trainer import Trainer

    home = Home(tmp_path)
    config = TrainConfig(iterations=1, episodes_per_iteration=1, envs=1, session=train_session(max_steps=30, guard="none"),
                         assist=1.0, assist_until=1.0, index_after=False, run_name="assisted")
    modes = _speed_modes(monkeypatch)
    result = Trainer(home, config).run()
    assert modes == [SPEED_MODE_ASSISTED]  # the training rollout was assisted
    modes.clear()
    evaluate(home, EvalConfig(checkpoint=result.checkpoint, episodes=2, session=SessionConfig(max_steps=30)))
    assert modes == [SPEED_MODE_CONTROLLED, SPEED_MODE_CONTROLLED]  # evaluation: the real task


def test_a_guarded_ego_drives_inside_sumos_checks_in_training_and_evaluation(monkeypatch: pytest.MonkeyPatch,
                                                                           tmp_path: Path) -> None:
    from drivelog.train.evaluation.evaluate import EvalConfig, evaluate
    from drivelog.train.trainer import Trainer

    home = Home(tmp_path)
    config = TrainConfig(iterations=1, episodes_per_iteration=1, envs=1, session=train_session(max_steps=30),
                         index_after=False, run_name="guarded")
    assert config.session.guard == "sumo"  # the default task
    modes = _speed_modes(monkeypatch)
    result = Trainer(home, config).run()
    evaluate(home, EvalConfig(checkpoint=result.checkpoint, episodes=1, session=SessionConfig(max_steps=30)))
    assert modes == [SPEED_MODE_ASSISTED, SPEED_MODE_ASSISTED]  # the checkpoint carries its guard into evaluation


def test_sumo_lane_changes_reach_the_ego_and_travel_with_the_checkpoint(monkeypatch: pytest.MonkeyPatch,
                                                                        tmp_path: Path) -> None:
    from drivelog.train.evaluation.evaluate import EvalConfig, evaluate
    from drivelog.train.trainer import Trainer

    modes = _ego_modes(monkeypatch, "getLaneChangeMode")
    for lanes in LANE_CHANGES:
        config = RunConfig(scenario="urban", driver="random", seed=5, episodes=1, run_id=f"lanes-{lanes}",
                           session=SessionConfig(max_steps=20, lane_changes=lanes))
        Recorder(Home(tmp_path), config, make_driver("random")).record()
    assert modes == [LANE_CHANGE_MODE_CONTROLLED, LANE_CHANGE_MODE_SUMO]
    home = Home(tmp_path / "train")
    config = TrainConfig(iterations=1, episodes_per_iteration=1, envs=1, index_after=False, run_name="lanes",
                         session=train_session(max_steps=30, lane_changes="sumo"))
    result = Trainer(home, config).run()
    assert modes[2:] == [LANE_CHANGE_MODE_SUMO]  # the training rollout
    modes.clear()
    evaluate(home, EvalConfig(checkpoint=result.checkpoint, episodes=1, session=SessionConfig(max_steps=30)))
    assert modes == [LANE_CHANGE_MODE_SUMO]  # the checkpoint carries its lane changes into evaluation


def test_record_gives_a_random_driver_its_action_set_and_lane_changes(tmp_path: Path) -> None:
    out = run_cli("record", "--driver", "random", "--episodes", "1", "--max-steps", "20", "--action-set", "speed",
                  "--lane-changes", "sumo", "--run-id", "rnd", "--quiet", "--home", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert run_cli("index", "--home", str(tmp_path)).returncode == 0
    from drivelog.store.query import open_store
    with open_store(Home(tmp_path)) as store:
        info = store.sql("SELECT info_json FROM runs WHERE run_id = 'rnd'").to_pylist()[0]["info_json"]
    session = SessionConfig.from_dict(json.loads(info)["session"])
    assert (session.action_set, session.lane_changes) == ("speed", "sumo")
    bad = run_cli("record", "--driver", "random", "--lane-changes", "all", "--home", str(tmp_path))
    assert bad.returncode == 2 and "--lane-changes" in bad.stderr and "Traceback" not in bad.stderr


def test_the_guard_stops_for_the_red_light_that_full_speed_runs() -> None:
    outcomes = {}
    for guard in GUARDS:  # the same episode, every decision v100 (full speed behind the leader)
        env = gym.make("drivelog/Urban-v0", guard=guard, max_steps=1200)
        env.reset(seed=0)
        while True:
            _obs, _reward, terminated, truncated, info = env.step([a.name for a in SKILL_ACTIONS].index("v100"))
            if terminated or truncated:
                break
        env.close()
        outcomes[guard] = info["outcome"]
    assert outcomes == {"none": "red_light", "sumo": "success"}


def test_a_guarded_action_brakes_comfortably_and_leaves_harder_braking_to_sumo() -> None:
    stop = SKILL_ACTIONS[0]
    free = (math.inf, 0.0)
    assert drive_accel(stop, 15.0, 15.0, free, math.inf, 0.05) == -MAX_BRAKE
    guarded = dict(zip(SKILL_ACTIONS, session_actions("skills", "sumo")))
    assert drive_accel(guarded[stop], 15.0, 15.0, free, math.inf, 0.05) == -GUARDED_BRAKE > EMERGENCY_BRAKE_MPS2
    assert session_actions("skills", "none") == SKILL_ACTIONS
    with pytest.raises(ConfigError, match="unknown guard"):
        SessionConfig(guard="rules")


def test_envs_by_id_pass_the_checker() -> None:
    for env_id in registration.ENV_IDS:
        env = gym.make(env_id, decision_ticks=5, max_steps=60, reward="progress",
                       networks_dir=SHARED_NETWORKS)
        try:
            assert env.unwrapped.config.session.decision_ticks == 5  # type: ignore[attr-defined]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                check_env(env.unwrapped, skip_render_check=True)  # its close check makes a second env
        finally:
            env.close()
            env.close()  # closing twice is safe


SHIPPED_TASK = {"decision_ticks": 10, "action_set": "gentle", "guard": "sumo", "lane_changes": "sumo",
                "idle_ticks": 300, "reward": REWARD_PRESETS["smooth"]}
"""The task both shipped policies (release r3's) were trained in: their checkpoints say, the policy driver
drives them so."""
SHIPPED_GUARDS = {"urban-ppo": "sumo", "urban-lfppo": "sumo"}


def test_train_help_shows_the_shipped_policys_recipe() -> None:
    """``drivelog train --help`` leads its examples with the command that made ``urban-ppo`` (its provenance's,
    up to the run name), so a user sees the shipped recipe where the flags are."""
    import json

    from drivelog.commands import train as train_command
    from drivelog.train.core.policy_driver import resolve_policy

    doc = " ".join((train_command.run.__doc__ or "").replace("\\\n", " ").split())
    info = json.loads(resolve_policy("urban-ppo").with_suffix(".json").read_text())
    assert info["command"].split(" --run-name")[0] in doc


def test_urban_v1_is_the_shipped_policies_task() -> None:
    """``gymnasium.make("drivelog/Urban-v1")`` is the task release r3's policies were trained in (what they
    drive in, below); ``Urban-v0`` stays release r2's, every default; keyword arguments override either."""
    from drivelog.train.base.run_config import TRAIN_SESSION

    env = gym.make("drivelog/Urban-v1")
    try:
        session = env.unwrapped.config.session  # type: ignore[attr-defined]
        shipped = {k: getattr(session, k) for k in SHIPPED_TASK}
        assert shipped == {**SHIPPED_TASK, "reward": REWARD_PRESETS["smooth"]}
        assert env.unwrapped.config.scenario == "urban"  # type: ignore[attr-defined]
    finally:
        env.close()
    v0 = gym.make("drivelog/Urban-v0")
    try:
        assert v0.unwrapped.config.session == TRAIN_SESSION  # type: ignore[attr-defined]
    finally:
        v0.close()
    custom = gym.make("drivelog/Urban-v1", action_set="speed")
    try:
        assert custom.unwrapped.config.session.action_set == "speed"  # type: ignore[attr-defined]
        assert custom.unwrapped.config.session.lane_changes == "sumo"  # type: ignore[attr-defined]
    finally:
        custom.close()


@pytest.mark.parametrize("name", sorted(SHIPPED_GUARDS))
def test_the_shipped_policy_drives_by_name(tmp_path: Path, name: str) -> None:
    import json

    from drivelog.train.core.policy_driver import load_policy_driver, resolve_policy

    path = resolve_policy(name)
    assert path.is_file() and path.parent.name == "policies"
    info = json.loads(path.with_suffix(".json").read_text())
    assert {"command", "commit", "budget", "held_out", "train_run"} <= set(info)
    assert info["held_out"]["episodes"] >= 100
    assert info["algo"] == name.removeprefix("urban-")
    driver = make_driver(f"policy:{name}", load_policy_driver)
    assert driver.session_hints == {**SHIPPED_TASK, "guard": SHIPPED_GUARDS[name]}
    config = RunConfig(scenario="urban", driver=f"policy:{name}", seed=3, episodes=1,
                       session=SessionConfig(max_steps=600, **driver.session_hints))  # type: ignore[arg-type]
    summary = Recorder(Home(tmp_path), config, driver).record()
    assert summary.episodes[0].metrics.distance_m > 20.0  # it drives off


def test_a_recording_of_another_observation_width_is_refused() -> None:
    """Ego records of an older format (39 observation values before 1.2) give one clear error, not a torch one."""
    old = codec.Ego(episode=0, step=0, sim_time_ns=0, obs=[0.0] * 39, action=1, behaviour_logprob=-1.0)
    with pytest.raises(FormatError, match="39 observation values"):
        TransitionCollector(lambda obs: 0.0).add(old)


def test_signal_reach_puts_the_red_light_decision_in_one_linear_test() -> None:
    """tls_eta shares tls_change's scale (arrives before the light changes: tls_eta < tls_change) and
    stop_decel is v²/2d over 12 m/s²; with no light ahead they are (1, 0)."""
    eta, decel = signal_reach(10.0, 40.0)  # 4 s to the line; a stop there needs 100 / 80 = 1.25 m/s²
    assert eta == pytest.approx(4.0 / 30.0) and decel == pytest.approx(1.25 / 12.0)
    assert signal_reach(0.0, 40.0) == (1.0, 0.0)  # standing: never arrives, needs no braking
    assert signal_reach(20.0, 1.0) == (pytest.approx(0.05 / 30.0), 1.0)  # capped: cannot stop
    assert signal_reach(5.0, math.inf) == (1.0, 0.0)
    i = OBS_FIELDS.index("tls_eta")
    assert OBS_FIELDS[i - 1] == "foe_time" and OBS_FIELDS[i + 1] == "stop_decel" and OBS_DIM == 51


def test_the_signal_reward_warns_in_the_dilemma_zone_of_a_yellow_light() -> None:
    """A yellow light that the ego reaches after it turns red counts as red for red_approach under `signal`
    (14 m/s, 50 m ahead, 3 s of yellow left: 42 m before the change), not one it clears, and never under
    `progress`; a red light always counts. The warning grows as a comfortable stop slips away."""
    signal, progress = reward_preset("signal"), reward_preset("progress")
    assert signal.red_approach_yellow and not progress.red_approach_yellow
    assert red_ahead_m("y", 50.0, 14.0, 3.0, yellow=True) == 50.0
    assert red_ahead_m("y", 40.0, 14.0, 3.0, yellow=True) == math.inf  # 42 m before the change: clears it
    assert red_ahead_m("y", 50.0, 14.0, 3.0, yellow=False) == math.inf
    assert red_ahead_m("r", 50.0, 0.0, 20.0, yellow=False) == 50.0
    assert red_ahead_m("G", 50.0, 14.0, 3.0, yellow=True) == math.inf

    def approach(d: float) -> float:
        return signal.terms(progress_m=0.0, jerk_mps3=0.0, ttc_s=math.inf, speed_mps=14.0, speed_limit_mps=14.0,
                            emergency_brake=False, outcome=None, red_ahead_m=d)["red_approach"]

    assert approach(50.0) == 0.0  # 1.96 m/s² stops it: no warning yet
    assert approach(30.0) < 0.0 and approach(15.0) < approach(30.0)


def test_a_wall_stop_ends_training_but_never_moves_the_schedule(tmp_path: Path) -> None:
    """--minutes only stops a run: the learning rate anneals over the tick budget whatever the iterations'
    wall times say. The rows' wall times are set by hand (no clock)."""
    config = TrainConfig(scenario="urban", ticks=10_000, minutes=1.0, episodes_per_iteration=1, envs=1,
                         session=train_session(max_steps=40), index_after=False)
    trainer = Trainer(Home(tmp_path), config)
    try:
        assert trainer.spent() == 0.0 and not trainer.done()
        trainer.iterate()
        trainer.iterate()
        trainer.rows[0]["wall_s"], trainer.rows[1]["wall_s"] = 15.0, 30.0  # 45 s of the 60 s stop
        ticks = trainer.ticks
        assert 0 < ticks < 10_000 and trainer.spent() == pytest.approx(ticks / 10_000)
        trainer.iterate()
        lr = trainer.learner.optimizer.param_groups[0]["lr"]
        assert lr == pytest.approx((1.0 - ticks / 10_000) * config.ppo.lr)  # the ticks' share, not 0.75
        trainer.rows[-1]["wall_s"] = 15.0  # now exactly 60 s: the stop is reached, the budget is not
        assert trainer.spent() < 1.0 and trainer.done()
        before = trainer.iteration
        trainer.run()
        assert trainer.iteration == before  # run() does no iteration past the stop
    finally:
        trainer.source.close()
    with pytest.raises(ConfigError, match="minutes"):
        TrainConfig(minutes=-1.0)


def test_a_tick_budget_ends_the_run_at_the_first_iteration_past_it(tmp_path: Path) -> None:
    """The run does iterations until its ticks reach the budget, never capped by an iteration default; the
    learning rate and the curriculum fall over the ticks' share (the rows' assist is the rollout's own)."""
    config = TrainConfig(scenario="urban", ticks=100, episodes_per_iteration=1, envs=1, assist=1.0, assist_until=1.0,
                         session=train_session(max_steps=30), index_after=False)
    assert config.budget.ticks == 100 and config.iterations is None
    result = Trainer(Home(tmp_path), config).run()
    ticks = [r["total_ticks"] for r in result.rows]
    assert ticks[-1] >= 100 and all(t < 100 for t in ticks[:-1]) and len(ticks) >= 4  # 30-tick episodes
    assert [r["assist"] for r in result.rows] == pytest.approx([1.0] + [1.0 - t / 100 for t in ticks[:-1]])


def test_one_budget_at_a_time_and_the_default_is_ticks() -> None:
    from drivelog.train.base.run_config import DEFAULT_TICKS

    assert TrainConfig().budget.ticks == DEFAULT_TICKS and TrainConfig(iterations=5).budget.iterations == 5
    with pytest.raises(ConfigError, match="one budget") as err:
        TrainConfig(ticks=1000, iterations=5)
    assert err.value.flag == "--ticks"
    with pytest.raises(ConfigError, match="ticks"):
        TrainConfig(ticks=0)
