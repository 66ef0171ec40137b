"""The bench scripts' docstrings name the training defaults they run with (issue 33: bench/learn.py said
"progress reward" and "target-speed actions" after the defaults had become ``signal`` and ``skills``)."""

from __future__ import annotations

import ast
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from drivelog.ingest.sim.shaping import preset_name
from drivelog.train.base.run_config import TRAIN_SESSION, TrainConfig, train_session

BENCH = Path(__file__).resolve().parent.parent / "bench"
TRAINS_WITH_DEFAULTS = ("learn.py", "train.py", "offline.py")
"""Benches that run ``drivelog train``'s defaults and say so in their docstrings."""
USES_TRAIN_SESSION = (*TRAINS_WITH_DEFAULTS, "env.py", "reward_terms.py")
"""Benches whose episodes run with ``drivelog train``'s session (its reward and actions)."""


def _doc(name: str) -> str:
    doc = ast.get_docstring(ast.parse((BENCH / name).read_text()))
    assert doc, f"bench/{name} has no docstring"
    return " ".join(doc.split())  # one line: a phrase may wrap


@pytest.mark.parametrize("name", USES_TRAIN_SESSION)
def test_docstring_names_the_default_reward_and_actions(name: str) -> None:
    doc = _doc(name)
    reward, actions = preset_name(TRAIN_SESSION.reward), TRAIN_SESSION.action_set
    assert reward is not None and (f"``{reward}`` reward" in doc or f"(default ``{reward}``" in doc), \
        f"bench/{name} does not name the {reward} reward"
    assert f"``{actions}`` actions" in doc, f"bench/{name} does not name the {actions} actions"
    assert "target-speed actions" not in doc and "``progress`` reward," not in doc


@pytest.mark.parametrize("name", TRAINS_WITH_DEFAULTS)
def test_docstring_names_the_default_envs(name: str) -> None:
    assert re.search(rf"\b{TrainConfig().envs} (rollout )?envs", _doc(name)), name


def test_learn_docstring_states_the_curriculum_and_decision_period() -> None:
    doc, config = _doc("learn.py"), TrainConfig()
    assert f"a decision every {config.session.decision_ticks} ticks" in doc
    assert f"{config.assist} at the start falling to 0 at {config.assist_until:.0%} of the budget" in doc
    assert f"default {config.budget.ticks:,}" in doc
    assert f"{config.episodes_per_iteration} episodes per iteration" in doc


def test_every_bench_usage_line_names_a_quick_mode() -> None:
    """CI runs each bench in its short mode: every script's docstring shows that command."""
    for path in sorted(BENCH.glob("*.py")):
        assert f"python bench/{path.name} --quick" in _doc(path.name), path.name


def test_the_peer_benchs_r3_task_is_release_r3s_recipe() -> None:
    """``bench/peer.py --task r3`` trains every arm in the settings release r3's runs were made with."""
    peer: Any = _bench("peer")
    run_sh = (BENCH.parent / "docs" / "results" / "gentle-r3" / "run.sh").read_text()
    recipe = re.search(r'^RECIPE="([^"]*)"', run_sh, re.M)
    assert recipe is not None
    assert peer.task_flags(peer.TASKS["r3"]) == recipe.group(1).split()
    session = train_session(**peer.TASKS["r3"])
    assert (session.action_set, session.lane_changes, preset_name(session.reward)) == ("gentle", "sumo", "smooth")
    assert peer.task_flags(peer.TASKS["skills"]) == []
    env = peer._make_env(100, peer.TASKS["r3"])  # the SB3 arms' env: the id of r3's task
    try:
        assert env.spec.id == "drivelog/Urban-v1"
        assert env.unwrapped.config.session == replace(session, max_steps=100)
    finally:
        env.close()


def test_the_peer_benchs_r4_task_is_release_r4s_recipe() -> None:
    """``bench/peer.py --task r4`` trains drivelog's arm with release r4's recipe: r3's task, four episodes an
    update; the ``sb3-ours`` arm's rollout mirrors that update size (256 decisions per env over 2 envs)."""
    peer: Any = _bench("peer")
    run_sh = (BENCH.parent / "docs" / "results" / "updates-r4" / "run.sh").read_text()
    recipe = re.search(r'^RECIPE="([^"]*)"', run_sh, re.M)
    assert recipe is not None
    flags = [*peer.task_flags(peer.TASKS["r4"]), "--episodes-per-iteration", str(peer.ITERATION["r4"])]
    assert flags == recipe.group(1).split()
    assert peer.sb3_steps(peer.ITERATION["r4"], 2) == 256 and peer.sb3_steps(peer.ITERATION["r3"], 2) == 1024


def _bench(name: str) -> object:
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_offline_benchs_r3_task_is_release_r3s_recipe() -> None:
    """``bench/offline.py --task r3`` records, labels and trains in release r3's settings, its recordings
    carrying the reward weights of r3's rollouts (so those may join a dataset with them)."""
    offline: Any = _bench("offline")
    run_sh = (BENCH.parent / "docs" / "results" / "gentle-r3" / "run.sh").read_text()
    recipe = re.search(r'^RECIPE="([^"]*)"', run_sh, re.M)
    assert recipe is not None
    task = offline.TASKS["r3"]
    assert list(task["train"]) == recipe.group(1).split()
    assert ("--reward", task["reward"]) == tuple(task["train"][-2:])
    assert task["dataset"] == ("--action-set", "gentle")
    assert task["baseline"][:2] == ("--driver", "action:gentle/v100")


def test_the_clone_at_the_target_needs_no_ppo_in_the_logs_arms_time() -> None:
    """The logs arm's time counting the clone's point at 0 ticks: BC's seconds alone where the clone is at the
    target before any update, BC plus PPO's minutes where it is not, unknown without BC's time."""
    offline: Any = _bench("offline")
    scratch, logs = {"minutes_to_target": 8.0}, {"minutes_to_target": 2.0}
    at = offline.clone_time_to_target({"success": 0.84}, 0.86, logs, 60.0, scratch)
    assert (at["minutes"], at["ratio"]) == (1.0, 0.125)
    below = offline.clone_time_to_target({"success": 0.80}, 0.86, logs, 60.0, scratch)
    assert (below["minutes"], below["ratio"]) == (3.0, 0.375)
    never = offline.clone_time_to_target({"success": 0.5}, 0.86, {"minutes_to_target": None}, 60.0, scratch)
    assert never["minutes"] is None and never["ratio"] is None
    assert offline.clone_time_to_target({"success": 0.9}, 0.86, logs, None, scratch)["ratio"] is None


def test_the_peer_ratio_is_drivelog_over_the_fastest_sb3_arm_that_reached_the_target() -> None:
    """``bench/peer.py``'s per-seed ratio: drivelog's minutes to target over the faster SB3 arm's; none when an
    arm never reached it (a ratio against nothing would read as a win)."""
    peer: Any = _bench("peer")
    arms = {"drivelog": {"minutes_to_target": 1.5}, "sb3": {"minutes_to_target": 8.0},
            "sb3-ours": {"minutes_to_target": 3.0}}
    assert peer.ratio_to_peer(arms) == 0.5
    assert peer.ratio_to_peer({**arms, "sb3-ours": {"minutes_to_target": None}}) == 1.5 / 8.0
    assert peer.ratio_to_peer({**arms, "drivelog": {"minutes_to_target": None}}) is None
    assert peer.ratio_to_peer({"drivelog": arms["drivelog"]}) is None
    # SB3 never on the target in its budget: no ratio, a bound from its training minutes
    never = {"drivelog": {"minutes_to_target": 4.0}, "sb3-ours": {"minutes_to_target": None, "train_minutes": 16.0}}
    assert peer.ratio_to_peer(never) is None and peer.ratio_at_most(never) == 0.25
    assert peer.ratio_at_most(arms) is None  # known ratios need no bound
    assert peer.ratio_at_most({**never, "drivelog": {"minutes_to_target": None}}) is None
    assert peer.seed_list("1,2,3") == [1, 2, 3]
    for bad in ("", "1,1", "1,x", "-1"):
        with pytest.raises(SystemExit, match="--seeds"):
            peer.seed_list(bad)


def test_the_peer_sb3_ours_arm_anneals_its_learning_rate_over_the_tick_budget() -> None:
    """SB3's own schedule runs over ``total_timesteps`` (decisions), which the bench sets far past the tick
    budget as a cap; the ``sb3-ours`` arm's learning rate must instead fall to 0 over the ticks, as drivelog's."""
    peer: Any = _bench("peer")
    assert peer.annealed_lr(3e-4, 0, 1_000_000) == 3e-4
    assert peer.annealed_lr(3e-4, 250_000, 1_000_000) == pytest.approx(2.25e-4)
    assert peer.annealed_lr(3e-4, 1_000_019, 1_000_000) == 0.0  # the last iteration may overshoot the budget
