"""Reward terms: each term's share of the episode return for a random, SUMO-driven and trained policy.

Drives held-out urban episodes of up to 2,000 ticks (run seed 1,000,000 + ``--seed-base``, the evaluation seeds)
with each driver through the recorder (no file written), under the ``--reward`` preset (default ``signal``,
``drivelog train``'s) and the session's other defaults (``skills`` actions, a decision every 10 ticks), sums
each term of ``RewardConfig.terms`` over every episode, and prints the mean per episode and its share of the
summed absolute terms, plus a JSON last line. Drivers: ``random`` (uniform random actions), ``idm`` (SUMO drives
the ego with its IDM car-following model) and, when ``--checkpoint`` resolves to a file (default: the bundled
``urban-ppo``), that policy, greedy.

    python bench/reward_terms.py                       # 10 episodes per driver
    python bench/reward_terms.py --episodes 3 --reward legacy
    python bench/reward_terms.py --quick               # CI: 1 episode of 100 ticks per driver
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivelog.ingest.recorder import Recorder, RunConfig
from drivelog.ingest.sim.drivers import Driver, make_driver
from drivelog.ingest.sim.session import SessionConfig, Tick
from drivelog.ingest.sim.shaping import REWARD_TERMS, reward_preset
from drivelog.store.home import Home
from drivelog.train.base.seeds import EVAL_RUN_SEED_BASE
from drivelog.train.core.policy_driver import load_policy_driver, resolve_policy


def terms_of(home: Home, driver: Driver, spec: str, session: SessionConfig, episodes: int, seed_base: int
             ) -> list[dict[str, float]]:
    found: list[dict[str, float]] = []

    def on_tick(tick: Tick) -> None:
        if tick.done and tick.reward_terms is not None:
            found.append({**tick.reward_terms, "_outcome": tick.outcome})  # type: ignore[dict-item]

    config = RunConfig(scenario="urban", driver=spec, seed=EVAL_RUN_SEED_BASE + seed_base, episodes=episodes,
                       session=replace(session, **driver.session_hints))
    Recorder(home, config, driver, write_mcap=False, on_tick=on_tick).record()
    return found


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = max(len(rows), 1)
    means = {t: sum(float(r.get(t, 0.0)) for r in rows) / n for t in REWARD_TERMS}
    scale = sum(abs(v) for v in means.values()) or 1.0
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[r["_outcome"]] = outcomes.get(r["_outcome"], 0) + 1
    return {"episodes": len(rows), "return": sum(means.values()), "mean": means,
            "share": {t: abs(v) / scale for t, v in means.items()}, "outcomes": outcomes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed-base", type=int, default=0)
    parser.add_argument("--reward", default="signal", help="reward preset (signal, progress, legacy)")
    parser.add_argument("--checkpoint", default="urban-ppo", help="policy to measure (default: bundled urban-ppo)")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    session = SessionConfig(reward=reward_preset(args.reward), max_steps=100 if args.quick else 2000)
    episodes = 1 if args.quick else args.episodes
    drivers: dict[str, tuple[Driver, str]] = {"random": (make_driver("random"), "random"),
                                              "idm": (make_driver("idm"), "idm")}
    if resolve_policy(args.checkpoint).is_file():
        drivers["policy"] = (load_policy_driver(args.checkpoint), f"policy:{args.checkpoint}")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="drivelog-terms-") as tmp:
        for name, (driver, spec) in drivers.items():
            results[name] = summarize(terms_of(Home(Path(tmp)), driver, spec, session, episodes, args.seed_base))
    print(f"reward preset {args.reward!r}, {episodes} held-out urban episodes per driver "
          "(mean per episode; share of the summed |terms|)")
    print(f"{'term':<16}" + "".join(f"{name:>24}" for name in results))
    for term in REWARD_TERMS:
        print(f"{term:<16}" + "".join(f"{r['mean'][term]:>14.3f} ({100 * r['share'][term]:4.1f}%)"
                                      for r in results.values()))
    print(f"{'return':<16}" + "".join(f"{r['return']:>24.3f}" for r in results.values()))
    print(f"{'outcomes':<16}" + "".join(f"{json.dumps(r['outcomes'], sort_keys=True):>24}" for r in results.values()))
    print(json.dumps({"bench": "reward_terms", "quick": args.quick, "reward": args.reward, "episodes": episodes,
                      "drivers": {k: {"return": round(v["return"], 4),
                                      "share": {t: round(s, 4) for t, s in v["share"].items()}}
                                  for k, v in results.items()}}))


if __name__ == "__main__":
    main()
