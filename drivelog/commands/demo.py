"""``drivelog demo``: the whole loop on embedded defaults, no Kafka needed."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._ranges import EPISODES_PER_RUN, RUN_SEEDS

FINAL_QUERY = ("SELECT iteration, round(return_mean, 2) AS return_mean, round(success_rate, 2) AS success, "
               "round(entropy, 3) AS entropy, round(steps_per_s) AS steps_per_s FROM train_iterations "
               "WHERE train_run = '{train_run}' ORDER BY iteration")
"""The demo's last query: this demo's training run only (a home the demo ran in before holds earlier ones)."""


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("demo", help="record -> index -> train -> eval -> view -> sql on embedded defaults",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="urban", help="scenario (default urban)")
    p.add_argument("--episodes", type=EPISODES_PER_RUN, default=2, help="episodes to record (default 2)")
    p.add_argument("--seed", type=RUN_SEEDS, default=7, help="seed (default 7)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run drivelog's main job end to end on embedded defaults (no Kafka):
    record -> index -> train (LFPPO) -> eval -> view (rerun .rrd) -> sql, then the policy shipped with
    drivelog (policy:urban-ppo) beside SUMO's driver on the same held-out episodes, both in one rerun view.

    examples:
      drivelog demo
      drivelog demo --home /tmp/dl-demo --scenario suburban
    """
    from drivelog.commands._wiring import episode_line, progress
    from drivelog.commands.index import demo_index_and_query
    from drivelog.commands.view import demo_view
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.ingest.sim.drivers import make_driver
    from drivelog.store.home import Home

    started = time.perf_counter()
    home = Home(resolve_home(args.home)).ensure_writable()
    print(f"drivelog demo: data home {home.root.resolve()}")
    config = RunConfig(scenario=args.scenario, driver="idm", seed=args.seed, episodes=args.episodes)
    with progress(config.episodes, f"1. record {config.scenario}/idm", args.quiet) as bar:
        summary = Recorder(home, config, make_driver("idm"), on_tick=bar.on_tick,
                           on_episode=bar.on_episode).record()
    print(f"1. recorded run {summary.run_id}: {summary.ticks} ticks at 20 Hz, "
          f"{summary.actor_states} actor states -> {summary.path}")
    for ep in summary.episodes:
        print(f"   {episode_line(ep)}")
    _show(demo_index_and_query(home, summary.run_id))
    checkpoint = _train(home, args)
    _evaluate(home, checkpoint, args.scenario)
    _show([f"5. {line}" if i == 0 else f"   {line}" for i, line in enumerate(demo_view(home, summary.run_id))])
    _final_sql(home, checkpoint.parent.name)  # checkpoints/<train_run>/iter-<k>.pt
    _bundled(home)
    print(f"done in {time.perf_counter() - started:.0f} s. Explore: drivelog runs --home {home.root}")
    return 0


def _show(lines: list[str]) -> None:
    for line in lines:
        print(line)


def _train(home: object, args: argparse.Namespace) -> Path:
    from drivelog.train.demo import demo_train

    checkpoint, lines = demo_train(home, args.scenario, args.seed, index=True)  # type: ignore[arg-type]
    _show([f"3. {line}" if i == 0 else line for i, line in enumerate(lines)])
    return checkpoint


def _evaluate(home: object, checkpoint: object, scenario: str) -> None:
    from drivelog.train.evaluation.evaluate import demo_eval

    lines = demo_eval(home, checkpoint, scenario)  # type: ignore[arg-type]
    _show([f"4. {line}" if i == 0 else f"   {line}" for i, line in enumerate(lines)])


def _bundled(home: object) -> None:
    """7. The shipped policy beside SUMO's driver on the same held-out episodes, both in one rerun view."""
    from drivelog.commands.view import write_rrd
    from drivelog.train.demo import demo_bundled

    runs, lines = demo_bundled(home, index=True)  # type: ignore[arg-type]
    _show([f"7. {line}" if i == 0 else line for i, line in enumerate(lines)])
    if runs:
        out, _ = write_rrd(home, runs)  # type: ignore[arg-type]
        _show([f"   side by side in rerun: rerun {out}"])


def _final_sql(home: object, train_run: str) -> None:
    from drivelog.commands.sql import render_table
    from drivelog.store.query import open_store

    query = FINAL_QUERY.format(train_run=train_run)  # a run name: letters, digits, '.', '_' and '-' only
    with open_store(home) as store:  # type: ignore[arg-type]
        table = store.sql(query)
    print(f"6. SQL over the training run: {query}")
    _show([f"   {line}" for line in render_table(table, max_rows=20)])
