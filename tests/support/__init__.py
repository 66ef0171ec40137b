"""Helpers the tests share: small real recordings, a CLI runner, the shared network cache (``support.kafka``:
the Kafka tests' helpers). Fixtures stay in ``conftest.py``; helpers live here, so a test imports them from
one place and ``conftest.py`` is only pytest's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from drivelog.ingest.recorder import Recorder, RunConfig, RunSummary
from drivelog.ingest.sim.drivers import make_driver
from drivelog.ingest.sim.session import SessionConfig
from drivelog.store.home import Home

SHARED_NETWORKS = Path(os.environ.get("DRIVELOG_TEST_CACHE", "/tmp/drivelog-test-networks"))


def record_run(root: Path, *, scenario: str = "urban", driver: str = "idm", seed: int = 7, episodes: int = 2,
               max_steps: int = 150, run_id: str | None = None) -> RunSummary:
    """Record a small real run into the data home ``root``."""
    config = RunConfig(scenario=scenario, driver=driver, seed=seed, episodes=episodes,
                       session=SessionConfig(max_steps=max_steps), run_id=run_id)
    return Recorder(Home(root), config, make_driver(driver)).record()


def run_cli(*args: str, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run ``python -m drivelog ARGS`` in a subprocess (real exit codes, real stderr)."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "drivelog", *args], capture_output=True, text=True,
                          timeout=timeout, env=full_env)
