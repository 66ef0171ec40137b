"""``drivelog scenarios``: list the built-in scenarios."""

from __future__ import annotations

import argparse

from drivelog.commands._home import add_home


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("scenarios", help="list the built-in SUMO scenarios",
                       description="List the built-in scenarios.\n\n  drivelog scenarios",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_home(p)  # every command takes --home; the scenarios are built in, so it changes nothing here
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """drivelog scenarios"""
    from drivelog.ingest.sim.scenarios import SCENARIOS

    for s in SCENARIOS.values():
        lo, hi = s.ego_route_m
        print(f"{s.name:<10} {s.description}; ego routes {lo:.0f}-{hi:.0f} m, "
              f"{s.initial_vehicles} vehicles at start + {s.inflow_per_s:g}/s")
    return 0
