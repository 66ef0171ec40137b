"""``drivelog record``: drive a scenario and record every tick to an MCAP file (and Kafka, if asked)."""

from __future__ import annotations

import argparse
import sys

from drivelog.cli import add_home, resolve_home


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "record", help="record SUMO episodes to MCAP",
        description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="urban", help="scenario name (see drivelog scenarios; default urban)")
    p.add_argument("--driver", default="idm", help="idm, random or policy:<checkpoint.pt> (default idm)")
    p.add_argument("--episodes", type=int, default=1, help="episodes to record (default 1)")
    p.add_argument("--seed", type=int, default=0, help="run seed; episode k uses seed*1000+k (default 0)")
    p.add_argument("--max-steps", type=int, default=2000, help="ticks before an episode times out (default 2000)")
    p.add_argument("--actor-radius", type=float, default=None,
                   help="record only actors within this many metres of the ego (default: all)")
    p.add_argument("--run-id", default=None, help="run id (default: scenario-driver-seed-time-random)")
    p.add_argument("--compression", default="zstd", help="MCAP chunk compression: zstd, lz4, none")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Record SUMO episodes of one scenario and driver to one MCAP file per run.

    examples:
      drivelog record --scenario urban --driver idm --episodes 3 --seed 7
      drivelog record --scenario suburban --driver random --episodes 1 --home /tmp/dl
    """
    from drivelog.ingest.drivers import make_driver
    from drivelog.ingest.recorder import Recorder, RunConfig
    from drivelog.ingest.session import SessionConfig
    from drivelog.store.home import Home
    from drivelog.store.mcap_io import WriterConfig

    from drivelog.commands._wiring import episode_line, policy_loader, progress

    config = RunConfig(
        scenario=args.scenario, driver=args.driver, seed=args.seed, episodes=args.episodes,
        session=SessionConfig(max_steps=args.max_steps, actor_radius_m=args.actor_radius),
        writer=WriterConfig(compression=args.compression), run_id=args.run_id)
    home = Home(resolve_home(args.home)).ensure_writable()
    driver = make_driver(args.driver, policy_loader())
    with progress(config.episodes, f"record {config.scenario}/{driver.name}", args.quiet) as bar:
        summary = Recorder(home, config, driver, on_tick=bar.on_tick, on_episode=bar.on_episode).record()
    print(f"run {summary.run_id}")
    print(f"file {summary.path}")
    for ep in summary.episodes:
        print(episode_line(ep))
    rate = summary.ticks / summary.wall_s if summary.wall_s else 0.0
    print(f"{summary.ticks} ticks, {summary.actor_states} actor states in {summary.wall_s:.1f} s "
          f"({rate:.0f} ticks/s, {rate / 20:.1f}x real time)", file=sys.stderr)
    return 0
