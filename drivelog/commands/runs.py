"""``drivelog runs``: one line per indexed run."""

from __future__ import annotations

import argparse
import sys

from drivelog.commands._home import add_home, resolve_home

RUNS_QUERY = """
SELECT r.run_id, r.scenario, r.driver_name AS driver, r.seed, r.episodes, r.complete, r.ticks, r.actor_states,
       string_agg(e.outcome || ' ' || e.n, ', ' ORDER BY e.n DESC, e.outcome) AS outcomes,
       r.created_at
FROM runs r
LEFT JOIN (SELECT run_id, outcome, count(*) AS n FROM episodes GROUP BY ALL) e USING (run_id)
GROUP BY ALL
ORDER BY r.created_at, r.run_id
"""


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("runs", help="list the indexed runs", description=run.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    from drivelog.commands.sql import add_output

    add_output(p)
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """List the indexed runs: scenario, driver, seed, episodes, completeness, ticks, actor states, outcomes.

    examples:
      drivelog runs
      drivelog runs --format json
      drivelog runs --home /tmp/dl --out runs.csv
    Shows what `drivelog index` has indexed; index new recordings first.
    """
    from drivelog.commands.sql import emit, out_target, output_format
    from drivelog.store.home import Home
    from drivelog.store.query import open_store

    fmt = output_format(args)
    home = Home(resolve_home(args.home))
    out = out_target(args, home)
    with open_store(home) as store:
        table = store.sql(RUNS_QUERY)
        indexed = store.indexed
    if not indexed:
        print(f"no runs indexed in {home.root} (run: drivelog index)", file=sys.stderr)
    emit(table, fmt, out, args.max_rows)
    return 0
