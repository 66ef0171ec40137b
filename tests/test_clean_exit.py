"""A drivelog command ends quietly: no teardown noise from the libraries it loaded (issue 33)."""

from __future__ import annotations

import gc
from pathlib import Path

from drivelog.ingest.sim.scenarios import get_scenario
from drivelog.ingest.sim.session import Session, SessionConfig

from .support import SHARED_NETWORKS, run_cli


def test_a_training_command_exits_without_nanobind_leak_reports(tmp_path: Path) -> None:
    """``drivelog train`` imports torch's optimisers, which import triton (nanobind). Sessions freeze the heap
    (``gc.freeze``); were it still frozen at exit, triton's module cycles would outlive the interpreter and
    nanobind would print "leaked 4 instances! ... leaked type triton._C.libtriton..." after every run."""
    done = run_cli("train", "--home", str(tmp_path / "home"), "--iterations", "1", "--envs", "1",
                   "--episodes-per-iteration", "1", "--max-steps", "30", "--no-index-after", "--quiet")
    assert done.returncode == 0, done.stderr
    assert "checkpoint" in done.stdout
    assert "leaked" not in done.stderr, done.stderr[-2000:]


def test_a_closed_session_leaves_nothing_frozen() -> None:
    """What a session froze for its life goes back to the collector when it closes."""
    scenario = get_scenario("urban")
    gc.unfreeze()
    with Session(scenario, scenario.network(SHARED_NETWORKS), SessionConfig(max_steps=10)) as session:
        assert gc.get_freeze_count() > 0
        session.begin_episode(0, 1, controlled=False)
    assert gc.get_freeze_count() == 0
