"""The bench scripts' docstrings name the training defaults they run with (issue 33: bench/learn.py said
"progress reward" and "target-speed actions" after the defaults had become ``signal`` and ``skills``)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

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
    import importlib.util

    spec = importlib.util.spec_from_file_location("peer", BENCH / "peer.py")
    assert spec is not None and spec.loader is not None
    peer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(peer)
    run_sh = (BENCH.parent / "docs" / "results" / "gentle-r3" / "run.sh").read_text()
    recipe = re.search(r'^RECIPE="([^"]*)"', run_sh, re.M)
    assert recipe is not None
    assert peer.task_flags(peer.TASKS["r3"]) == recipe.group(1).split()
    session = train_session(**peer.TASKS["r3"])
    assert (session.action_set, session.lane_changes, preset_name(session.reward)) == ("gentle", "sumo", "smooth")
    assert peer.task_flags(peer.TASKS["skills"]) == []
