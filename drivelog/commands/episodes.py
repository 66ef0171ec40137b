"""``drivelog episodes``: one line per indexed episode, filtered by run or by any SQL condition."""

from __future__ import annotations

import argparse

from drivelog.commands._home import add_home, resolve_home

COLUMNS = ("run_id, episode, seed, outcome, steps, round(distance_m, 1) AS distance_m, "
           "round(route_completion, 3) AS route_completion, round(mean_speed_mps, 2) AS mean_speed_mps, "
           "round(min_ttc_s, 2) AS min_ttc_s, ttc_class, round(mean_abs_jerk_mps3, 2) AS mean_abs_jerk_mps3, "
           "round(p95_abs_jerk_mps3, 2) AS p95_abs_jerk_mps3, emergency_brakes, "
           "red_light_violations AS red_lights, round(reward_sum, 2) AS reward_sum")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("episodes", help="list indexed episodes (outcome, TTC, jerk, brakes, reward)",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", default=None, help="only this run (its id, or a unique start of it)")
    p.add_argument("--where", default=None,
                   help="an SQL condition on the episodes view, e.g. \"outcome = 'collision'\"")
    from drivelog.commands.sql import add_output

    add_output(p)
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """List episodes with their outcome and safety and comfort metrics (see docs/metrics.md).

    examples:
      drivelog episodes
      drivelog episodes --run urban-idm-s7
      drivelog episodes --where "outcome = 'collision' OR emergency_brakes > 0"
      drivelog episodes --where "ttc_class = 'near_miss'" --format csv --out near_misses.csv
    """
    from drivelog.commands.sql import emit, out_target, output_format
    from drivelog.errors import NotFoundError
    from drivelog.store.home import Home
    from drivelog.store.query import open_store

    fmt = output_format(args)
    conditions, params = [], []
    if args.run:
        conditions.append("(run_id = ? OR starts_with(run_id, ?))")
        params += [args.run, args.run]
    if args.where:
        conditions.append(f"({args.where})")
    where = f"WHERE {' AND '.join(conditions)}" if conditions else ""
    home = Home(resolve_home(args.home))
    out = out_target(args, home)
    with open_store(home) as store:
        known = "SELECT count(*) AS n FROM runs WHERE run_id = ? OR starts_with(run_id, ?)"
        if args.run and not store.sql(known, [args.run, args.run]).column(0)[0].as_py():
            raise NotFoundError(f"no indexed run {args.run!r} (see drivelog runs)", flag="--run")
        table = store.sql(f"SELECT {COLUMNS} FROM episodes {where} ORDER BY run_id, episode", params or None)
    emit(table, fmt, out, args.max_rows)
    return 0
