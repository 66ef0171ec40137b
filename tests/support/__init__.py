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


UNGUARDED_POLICY = Path(__file__).parents[1] / "fixtures" / "lf2-unguarded.pt"
"""Run lf2 (LFPPO, the unguarded task, session data from before the format key; shipped as ``policy:urban-lfppo``
until release r2's LFPPO replaced it; provenance beside it): the suite's policy for unguarded driving, which
collides and runs lights where the guard would not let it."""

ROUTE_MARGIN = 0.015
"""Route completion (share of the route) a learner must gain over a uniform-random driver in 10 s of driving."""


def assert_learned_beats_random(home: Home, policy: object, lr: float, session: SessionConfig) -> None:
    """Route completion on 4 held-out urban episodes of ``session`` (run seed 1,000,001), the policy's against
    the random driver's: above random by :data:`ROUTE_MARGIN` for a real learning rate, below that for a no-op
    one (lr <= 1e-6: the learner did not move the initialisation)."""
    from drivelog.train.base.seeds import EVAL_RUN_SEED_BASE

    def completion(spec: str, driver: object) -> float:
        config = RunConfig(scenario="urban", driver=spec, seed=EVAL_RUN_SEED_BASE + 1, episodes=4, session=session)
        summary = Recorder(home, config, driver, write_mcap=False).record()  # type: ignore[arg-type]
        return sum(e.metrics.route_completion for e in summary.episodes) / len(summary.episodes)

    learned, random = completion("policy", policy), completion("random", make_driver("random"))
    print(f"route completion: lr {lr:g} {learned:.4f}, random {random:.4f}")
    if lr > 1e-6:
        assert learned > random + ROUTE_MARGIN, (learned, random)
    else:
        assert learned < random + ROUTE_MARGIN, (learned, random)


def run_cli(*args: str, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run ``python -m drivelog ARGS`` in a subprocess (real exit codes, real stderr)."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "drivelog", *args], capture_output=True, text=True,
                          timeout=timeout, env=full_env)
