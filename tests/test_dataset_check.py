"""``drivelog dataset check``: a dataset's actions driven back through SUMO reproduce its episodes (issue 31).

Real recordings (``drivelog record``, tiny episodes), the real store and libsumo. Expected values come from the
recordings themselves: a random driver's own actions must drive the ego along its recorded path to the tick
(distance 0); a dataset whose actions were overwritten must be caught.
"""

from __future__ import annotations

import shutil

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
