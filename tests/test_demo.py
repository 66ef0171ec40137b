"""`drivelog demo` end to end on embedded defaults: every stage leaves real output behind."""

from __future__ import annotations

from pathlib import Path

import pytest

from .support import run_cli


@pytest.mark.slow
def test_demo_runs_every_stage(tmp_path: Path) -> None:
    home = tmp_path / "demo"
    result = run_cli("demo", "--home", str(home), "--episodes", "1", "--quiet",
                     env={"RERUN": "on", "RERUN_ANALYTICS": "false"}, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    out = result.stdout
    for stage in ("1. recorded run", "2. indexed 1 recording", "3. trained", "4. evaluated",
                  "5. wrote rerun recording", "6. SQL over the training run", "7. drove the policy shipped"):
        assert stage in out, out
    shipped = out.split("7. drove the policy shipped")[1]
    assert "trained policy urban-ppo" in shipped and "SUMO's driver" in shipped
    assert "side by side in rerun:" in shipped and list((home / "rerun").glob("demo-urban-ppo-r0+demo-sumo-r0*"))
    assert len(list((home / "runs").glob("*.mcap"))) >= 2  # the idm run plus the training rollouts
    assert list((home / "rerun").glob("*.rrd"))
    assert list((home / "checkpoints").rglob("iter-0003.pt"))
    assert "(3 rows)" in out.split("6. SQL over the training run")[1]
    again = run_cli("demo", "--home", str(home), "--episodes", "1", "--quiet",
                    env={"RERUN": "on", "RERUN_ANALYTICS": "false"}, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert len(list((home / "checkpoints").iterdir())) == 2  # two training runs in the home now
    indexed = again.stdout.split("2. indexed")[1].split("3. trained")[0]
    assert "(1 row)" in indexed  # the episode this demo recorded, not the first demo's as well
    assert "(3 rows)" in again.stdout.split("6. SQL over the training run")[1]  # this demo's training run
