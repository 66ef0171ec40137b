"""``drivelog demo``: the whole loop on embedded defaults, no Kafka needed."""

from __future__ import annotations

import argparse

from drivelog.cli import add_home, resolve_home


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("demo", help="record -> index -> train -> eval -> view -> sql on embedded defaults",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="urban", help="scenario (default urban)")
    p.add_argument("--episodes", type=int, default=2, help="episodes to record (default 2)")
    p.add_argument("--seed", type=int, default=7, help="seed (default 7)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run drivelog's main job end to end on embedded defaults (no Kafka).

    examples:
      drivelog demo
      drivelog demo --home /tmp/dl-demo --scenario suburban
    """
    from drivelog.ingest.drivers import make_driver
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.store.home import Home

    from drivelog.commands._wiring import episode_line, progress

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
    print(f"   check it:  drivelog doctor {summary.path}")
    return 0
