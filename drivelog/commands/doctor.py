"""``drivelog doctor``: check a recording and salvage what a crashed recorder left."""

from __future__ import annotations

import argparse
from pathlib import Path

from drivelog.cli import add_home, resolve_home


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("doctor", help="check a recording; --recover salvages a crashed one",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="RUN|FILE", help="run id (see drivelog runs) or path of an .mcap file")
    p.add_argument("--recover", action="store_true",
                   help="write every whole message into a finished file; the original is kept as FILE.crashed")
    p.add_argument("--out", type=Path, default=None, help="with --recover: write here instead of in place")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Check a recording (CRCs, schemas, 50 ms tick grid, episode starts and ends, run end).

    examples:
      drivelog doctor drivelog-data/runs/urban-idm-s7-....mcap
      drivelog doctor --recover drivelog-data/runs/urban-idm-s7-....mcap
      drivelog doctor urban-idm-s7-20261213T003000-ab12 --home /tmp/dl      # a run id, found in the home
    Exit code 0 when healthy (or recovered), 1 when problems were found, 2 for a file that is not MCAP.
    """
    from drivelog.store.checks import check_run, report_json
    from drivelog.store.home import Home, resolve_run
    from drivelog.store.mcap_io import recover

    path = resolve_run(args.file, Home(resolve_home(args.home)))
    report = check_run(path)
    if args.json:
        print(report_json(report))
    else:
        state = "ok" if report.ok else ("truncated" if not report.complete else "problems")
        counts = ", ".join(f"{k} {v}" for k, v in sorted(report.messages.items()))
        print(f"{path}: {state}; {report.ticks} ticks, episodes {report.episodes_ended}/"
              f"{report.episodes_started} ended, last sim time {report.last_sim_time_ns / 1e9:.2f} s; {counts}")
        for problem in report.problems:
            print(f"  - {problem}")
    if not args.recover or report.complete:
        if args.recover:
            print("nothing to recover: the file is complete")
        return 0 if report.ok else 1
    src = path
    if args.out is None:
        crashed = src.with_name(src.name + ".crashed")
        src.replace(crashed)
        src, dst = crashed, path
    else:
        dst = args.out
    found = recover(src, dst)
    print(f"recovered {len(found.messages)} messages into {dst}" + (f" (original kept as {src})"
                                                                     if args.out is None else ""))
    return 0
