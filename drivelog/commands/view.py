"""``drivelog view``: a rerun recording of one or more runs (map, ego, actors, lights, plots, events);
what the viewer shows is described in ``docs/view.md``."""

from __future__ import annotations

import argparse
from pathlib import Path

from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._ranges import episode_list
from drivelog.store.home import Home


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("view", help="write a rerun .rrd of runs (or open the viewer)",
                       description=run.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN", help="run ids (see drivelog runs) or .mcap paths")
    p.add_argument("--episodes", default=None, type=episode_list, help="episodes to show, e.g. 0,3 or 0-2 (default all)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--out", type=Path, default=None, metavar="FILE.rrd",
                       help="where to write the recording (default <home>/rerun/<run>[+<run2>...].rrd)")
    where.add_argument("--spawn", action="store_true", help="stream to a new rerun viewer instead of a file")
    p.add_argument("--overwrite", action="store_true", help="replace the --out file when it exists (default: refuse)")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Write a rerun recording of runs: the road network, ego and actors over sim time, traffic lights,
    speed/acceleration/jerk/TTC plots and episode events. Several runs share one timeline, side by side.

    examples:
      drivelog view urban-idm-s7-20261213T003000-ab12
      drivelog view urban-ppo-s7-20261213T010000-cd34 urban-lfppo-s7-20261213T020000-ef56 --episodes 0
      drivelog view drivelog-data/runs/urban-idm-s7-20261213T003000-ab12.mcap --out /tmp/run.rrd
      rerun drivelog-data/rerun/urban-idm-s7-20261213T003000-ab12.rrd
    """
    home = Home(resolve_home(args.home))
    out, prefixes = write_rrd(home, args.runs, episodes=args.episodes, out=args.out, spawn=args.spawn,
                              overwrite=args.overwrite)
    print(f"runs under {', '.join('/' + p for p in prefixes)}")
    if out is not None:
        print(f"wrote {out}")
        print(f"open it with: rerun {out}")
    else:
        print("streamed to a new rerun viewer")
    return 0


MAX_NAME_CHARS = 200
"""Longest default file name (most file systems allow 255 bytes): longer joins end in a hash instead."""


def default_out(home: Home, run_ids: list[str]) -> Path:
    """``<home>/rerun/<run>.rrd``, or ``<run1>+<run2>...rrd`` for several runs. Each part is a file's stem
    (a run id, or the name of a given .mcap without its folders), so the file lands in ``<home>/rerun/``
    whatever the arguments were."""
    import hashlib

    stems = [Path(r).stem if r.endswith(".mcap") else Path(r).name for r in run_ids]
    name = "+".join(s.lstrip(".") or "run" for s in stems)
    if len(name) > MAX_NAME_CHARS:
        name = name[:MAX_NAME_CHARS - 17] + "-" + hashlib.sha256(name.encode()).hexdigest()[:16]
    return home.rerun / f"{name}.rrd"


def write_rrd(home: Home, runs: list[str], *, episodes: str | None = None, out: Path | None = None,
              spawn: bool = False, overwrite: bool = False) -> tuple[Path | None, list[str]]:
    """Collect each run (all channels, unpaced) and write the view; returns the file (None when spawned) and
    the entity prefixes. ``out`` follows ``drivelog.store.output`` (an existing file only with ``overwrite``);
    the default file in ``<home>/rerun/`` is replaced."""
    from drivelog.replay import RunSource, Selection, parse_episodes, resolve_run
    from drivelog.replay.rerun_view import write_view
    from drivelog.replay.view_data import collect
    from drivelog.store.output import out_file

    selection = Selection(episodes=parse_episodes(episodes))
    paths = [resolve_run(r, home) for r in runs]  # every input is checked before any work
    target = None if spawn else out_file(out or default_out(home, runs), home=home,
                                         overwrite=overwrite or out is None)
    series = []
    for path in paths:
        with RunSource(path, selection) as source:
            series.append(collect(source.run_id, source, source.attachments()))
    return None if target is None else target.given, write_view(series, out=target, spawn=spawn)


def demo_view(home: Home, run_id: str) -> list[str]:
    """For ``drivelog demo``: write ``<home>/rerun/<run>.rrd`` and return lines saying how to open it."""
    out, _ = write_rrd(home, [run_id])
    return [f"wrote rerun recording {out}", f"open it with: rerun {out}"]
