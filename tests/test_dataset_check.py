"""``drivelog dataset check``: a dataset's actions driven back through SUMO reproduce its episodes (issue 31).

Real recordings (``drivelog record``, tiny episodes), the real store and libsumo. Expected values come from the
recordings themselves: a random driver's own actions must drive the ego along its recorded path to the tick
(distance 0); a dataset whose actions were overwritten must be caught.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from drivelog.errors import UsageError
from drivelog.store.home import Home
from drivelog.store.query import open_store
from drivelog.train.offline import read_dataset
from drivelog.train.offline.checker import TABLE, CheckConfig, check_dataset
from drivelog.train.offline.layout import TRANSITIONS
from tests.support import run_cli

TICKS = 120


def _ok(*args: str) -> str:
    out = run_cli(*args)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Home:
    """A random driver's run (2 episodes of up to 120 ticks), indexed; the dataset ``rnd`` of its episodes and
    ``rnd-stop``, the same with every action overwritten by ``stop``."""
    root = tmp_path_factory.mktemp("check") / "home"
    _ok("record", "--home", str(root), "--driver", "random", "--episodes", "2", "--max-steps", str(TICKS),
        "--seed", "6", "--run-id", "rnd-r", "--quiet")
    _ok("index", "--home", str(root))
    _ok("dataset", "build", "rnd", "--where", "driver = 'random'", "--home", str(root))
    home = Home(root)
    ds = read_dataset(home, "rnd")
    wrong = ds.path.parent / "rnd-stop"
    shutil.copytree(ds.path, wrong)
    stop = ds.manifest["actions"].index("stop")
    table = ds.table.set_column(ds.table.schema.get_field_index("action"), "action",
                                pa.array([stop] * ds.table.num_rows, pa.int64()))
    pq.write_table(table, wrong / TRANSITIONS)
    return home


def test_own_rollouts_reproduce_exactly(home: Home) -> None:
    result = check_dataset(home, CheckConfig(name="rnd", overwrite=True))
    with open_store(home) as store:
        recorded = store.sql("SELECT episode, outcome, steps FROM episodes WHERE run_id = 'rnd-r' "
                             "ORDER BY episode").to_pylist()
    assert [(e.episode, e.recorded_outcome, e.recorded_steps) for e in result.episodes] == \
        [(r["episode"], r["outcome"], r["steps"]) for r in recorded]
    assert result.fidelity.value == 1.0 and result.fidelity.n == 2
    for e in result.episodes:
        assert e.actions == "recorded" and e.reproduced
        assert (e.resim_outcome, e.resim_steps) == (e.recorded_outcome, e.recorded_steps)
        assert e.max_distance_m == 0.0 and e.missing_actions == 0 and e.departed_step is None


def test_wrong_labels_are_flagged(home: Home) -> None:
    with open_store(home) as store:  # the recorded ego travelled far enough for a stopped one to fall behind
        moved = store.sql("SELECT min(distance_m) AS d FROM episodes WHERE run_id = 'rnd-r'").to_pylist()[0]["d"]
    assert moved > 10
    result = check_dataset(home, CheckConfig(name="rnd-stop", overwrite=True))
    assert result.fidelity.value < 1.0
    flagged = [e for e in result.episodes if not e.reproduced]
    assert flagged
    for e in flagged:
        assert e.diverged_step is not None and 0 < e.diverged_step <= e.recorded_steps
        assert e.max_distance_m > 5.0 and e.departed_action == "stop"


def test_cli_prints_fidelity_and_writes_the_table(home: Home) -> None:
    root = str(home.root)
    out = _ok("dataset", "check", "rnd-stop", "--home", root, "--overwrite")
    assert "label fidelity 0.00 [0.00, 0.66] (Wilson 95%): 0 of 2 episodes reproduced" in out
    assert "worst episodes (2 of 2 not reproduced):" in out and "rnd-r episode 0:" in out
    path = home.tables / TABLE / "rnd-stop.parquet"
    rows = pq.read_table(path).to_pylist()
    assert [(r["dataset"], r["run_id"], r["episode"], r["reproduced"]) for r in rows] == \
        [("rnd-stop", "rnd-r", 0, False), ("rnd-stop", "rnd-r", 1, False)]
    sql = _ok("sql", "SELECT dataset, count(*) AS n, sum(reproduced::INT) AS ok FROM dataset_checks "
              "WHERE dataset = 'rnd-stop' GROUP BY dataset", "--home", root)
    assert "rnd-stop" in sql and "(1 row)" in sql


def test_bad_input_is_one_line_exit_2(home: Home) -> None:
    root = str(home.root)
    missing = run_cli("dataset", "check", "nope", "--home", root)
    assert missing.returncode == 2 and missing.stdout == ""
    assert len(missing.stderr.strip().splitlines()) == 1 and "no dataset 'nope'" in missing.stderr
    check_dataset(home, CheckConfig(name="rnd", overwrite=True))
    again = run_cli("dataset", "check", "rnd", "--home", root)  # the table exists: not silently replaced
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1 and "--overwrite" in again.stderr
    bad = run_cli("dataset", "check", "rnd", "--max-distance", "0", "--home", root)
    assert bad.returncode == 2 and "--max-distance" in bad.stderr and "Traceback" not in bad.stderr
    with pytest.raises(UsageError, match="--max-distance"):
        CheckConfig(name="rnd", max_distance_m=float("nan"))


LANES_EPISODE, LANES_TICKS = 58, 560
"""An urban episode of run seed 5 where SUMO's driver changes lanes to pass (found by ``dataset check`` on 92 such
episodes): an ego that SUMO changes lanes for by route only is more than 5 m from it by tick 507."""


def test_sumo_s_driver_is_reproduced_in_the_speed_actions_with_its_own_lane_changes(tmp_path: Path) -> None:
    """Labelled in the ``speed`` set, SUMO's own driver is ``v100`` on every decision (drive at the limit, the
    guard doing the rest); driven back with SUMO's lane changes it is reproduced, with route-only lane changes
    (the same recording, labelled for that task) it is not: the lane setting reaches the re-simulation."""
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.ingest.sim.drivers import make_driver
    from drivelog.ingest.sim.session import SessionConfig

    home = Home(tmp_path / "home")
    for lanes in ("sumo", "route"):
        session = SessionConfig(max_steps=LANES_TICKS, lane_changes=lanes)
        Recorder(home, RunConfig(scenario="urban", driver="sumo", seed=5, episodes=1, only_episodes=(LANES_EPISODE,),
                                 run_id=f"sumo-{lanes}", session=session), make_driver("sumo")).record()
    _ok("index", "--home", str(home.root))
    results = {}
    for lanes in ("sumo", "route"):
        _ok("dataset", "build", f"speed-{lanes}", "--where", f"run_id = 'sumo-{lanes}'", "--action-set", "speed",
            "--home", str(home.root))
        ds = read_dataset(home, f"speed-{lanes}")
        assert ds.manifest["lane_changes"] == lanes and ds.session.lane_changes == lanes
        assert set(ds.array("action").tolist()) == {ds.manifest["actions"].index("v100")}
        results[lanes] = check_dataset(home, CheckConfig(name=f"speed-{lanes}")).episodes
    (same,), (other,) = results["sumo"], results["route"]
    assert same.reproduced and same.max_distance_m < 1.0, same
    assert not other.reproduced and other.max_distance_m > 5.0 and other.departed_step is not None, other
