"""Training with the next rollout prepared during the update vs without: the same iterations, side by side.

``SimSource`` opens the next iteration's SUMO session and loads and warms up its first episode on a second
thread while the learner updates (``SimConfig.prepare_ahead``, train/sources/sim.py). This bench runs
``train --source sim --envs 1`` trainers with it on and off, alternating (``--reps`` pairs of the same seed,
so both sides play the same episodes with the same policies), and measures per iteration after the first:
(a) the rollout's start to its first policy decision (what the prepare takes off the critical path);
(b) rollout and update seconds, and recorded ticks per second of iteration wall time.
Ratios are prepared / not prepared: ``first_decision_ratio`` (medians), ``ticks_per_s_ratio`` (summed ticks
over summed wall time). The last line is JSON.

    python bench/prepare.py            # 4 pairs x 5 iterations x 4 urban episodes x up to 1,000 ticks
    python bench/prepare.py --quick    # CI: 1 pair x 3 iterations x 2 episodes x 60 ticks
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivelog.store.home import Home
from drivelog.train.base.run_config import TrainConfig, train_session
from drivelog.train.core import policy_driver
from drivelog.train.sources import sim
from drivelog.train.trainer import Trainer

_MARKS: dict[str, float] = {}


def _instrument() -> None:
    """Time each rollout's start (``sim.run_rollout``) and its first ``PolicyDriver.act``."""
    run_rollout, act = sim.run_rollout, policy_driver.PolicyDriver.act

    def timed_rollout(task: Any, session: Any = None) -> Any:
        _MARKS.clear()
        _MARKS["start"] = time.perf_counter()
        return run_rollout(task, session)

    def timed_act(self: Any, ego: Any) -> Any:
        _MARKS.setdefault("act", time.perf_counter())
        return act(self, ego)

    sim.run_rollout = timed_rollout  # type: ignore[assignment]
    policy_driver.PolicyDriver.act = timed_act  # type: ignore[method-assign]


def play(root: Path, ahead: bool, iterations: int, episodes: int, max_steps: int) -> list[dict[str, float]]:
    """One trainer's iterations after the first: first-decision delay, rollout, update and wall seconds."""
    config = TrainConfig(algo="ppo", scenario="urban", seed=0, iterations=iterations,
                         episodes_per_iteration=episodes, session=train_session(max_steps=max_steps), envs=1)
    trainer = Trainer(Home(root), config)
    source = trainer.source
    assert isinstance(source, sim.SimSource)
    source.config = replace(source.config, prepare_ahead=ahead)
    rows = []
    try:
        for i in range(iterations):
            row = trainer.iterate()
            if i:  # the first has nothing prepared either way (and pays torch's one-off set-up)
                rows.append({"first_s": _MARKS["act"] - _MARKS["start"], "rollout_s": float(row["rollout_s"]),
                             "update_s": float(row["update_s"]), "wall_s": float(row["wall_s"]),
                             "ticks": float(row["ticks"])})
    finally:
        source.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--reps", type=int, default=4)
    args = parser.parse_args()
    reps, iterations, episodes, max_steps = (1, 3, 2, 60) if args.quick else (max(1, args.reps), 5, 4, 1000)
    _instrument()
    got: dict[bool, list[dict[str, float]]] = {True: [], False: []}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            for ahead in (True, False):
                rows = play(Path(tmp) / f"{rep}-{ahead}", ahead, iterations, episodes, max_steps)
                got[ahead] += rows
                print(f"pair {rep} {'prepared' if ahead else 'not prepared'}: first decision "
                      f"{[round(1000 * r['first_s']) for r in rows]} ms, rollout "
                      f"{[round(r['rollout_s'], 2) for r in rows]} s, update "
                      f"{[round(r['update_s'], 3) for r in rows]} s", flush=True)
    summary = {}
    for ahead, rows in got.items():
        summary[ahead] = {
            "first_decision_ms": 1000 * statistics.median(r["first_s"] for r in rows),
            "rollout_s": sum(r["rollout_s"] for r in rows), "update_s": sum(r["update_s"] for r in rows),
            "ticks_per_s": sum(r["ticks"] for r in rows) / sum(r["wall_s"] for r in rows)}
    on, off = summary[True], summary[False]
    ratio = on["ticks_per_s"] / off["ticks_per_s"]
    first = on["first_decision_ms"] / off["first_decision_ms"]
    print(f"first decision {on['first_decision_ms']:.0f} ms prepared vs {off['first_decision_ms']:.0f} ms not "
          f"(x{first:.3f}); rollout {on['rollout_s']:.2f} vs {off['rollout_s']:.2f} s, update "
          f"{on['update_s']:.2f} vs {off['update_s']:.2f} s; {on['ticks_per_s']:,.0f} vs "
          f"{off['ticks_per_s']:,.0f} ticks/s: x{ratio:.3f} ({len(got[True])} iterations each)")
    print(json.dumps({"bench": "prepare", "quick": args.quick, "pairs": reps, "iterations_each": len(got[True]),
                      "prepared": {k: round(v, 4) for k, v in on.items()},
                      "not_prepared": {k: round(v, 4) for k, v in off.items()},
                      "first_decision_ratio": round(first, 4), "ticks_per_s_ratio": round(ratio, 4)}))


if __name__ == "__main__":
    main()
