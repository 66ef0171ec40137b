"""``drivelog eval``: drive a checkpoint on held-out seeds (or through a recorded run's episodes) and report."""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path
from typing import Any

from drivelog.commands._flags import add_fields, add_session_fields, build, build_session
from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._ranges import episode_list
from drivelog.errors import UsageError
from drivelog.train.evaluation.evaluate import BUILTIN_DRIVERS, EvalConfig

_SESSION_FIELDS = ("max_steps", "actor_radius_m", "lane_changes")
"""Evaluation's session flags; what actions and rewards mean comes from the checkpoint or driver (a checkpoint's
lane changes too: ``--lane-changes`` is for ``action:NAME`` and ``random``)."""
_SESSION_OVERRIDES = {"lane_changes": {"help": "which lane changes SUMO makes for an action:NAME or random "
                                               "driver's ego: route (to stay on its route) or sumo (every change "
                                               "SUMO's own driver makes); a checkpoint changes lanes as it was "
                                               "trained to"}}
_OVERRIDES: dict[str, dict[str, Any]] = {
    "checkpoint": {"type": Path, "metavar": "CKPT"},
    "driver": {"metavar": "|".join((*BUILTIN_DRIVERS, "action:NAME"))},
    "scenario": {"metavar": "NAME"},
    "eval_id": {"metavar": "ID"},
    "group": {"metavar": "LABEL"},
    "sample": {"action": "store_true"},
    "overwrite": {"action": "store_true"},
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("eval", help="evaluate a checkpoint on held-out seeds, or against a recorded run",
                       description=inspect.cleandoc(run.__doc__ or ""),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    group = p.add_argument_group("evaluation")
    add_fields(group, EvalConfig, overrides=_OVERRIDES, skip=("session",))
    add_session_fields(group, EvalConfig.session, _SESSION_FIELDS, overrides=_SESSION_OVERRIDES)
    replay = p.add_argument_group("re-simulate a recorded run (--replay)")
    replay.add_argument("--replay", metavar="RUN", default=None,
                        help="re-simulate this run's episodes (run id or .mcap) with the checkpoint, side by side")
    replay.add_argument("--episodes-of-run", dest="replay_episodes", default=None, metavar="K,K|A-B",
                        type=episode_list,
                        help="with --replay: which recorded episodes (default the first)")
    replay.add_argument("--out", type=Path, default=None, metavar="FILE.rrd",
                        help="with --replay: the side-by-side rerun view (default <home>/rerun/<run>+<resim>.rrd); "
                             "an existing file only with --overwrite")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate a policy: success, collisions, TTC classes, |jerk|, emergency brakes, reward, with 95% intervals.

    Held-out episodes come from one of two splits that training never reaches: --split val (the default; run
    seeds from 1,000,000 + --seed-base) for every design and tuning choice, --split test (from 1,600,000) for a
    release's figures, looked at once per release (the command says how often this home has done so for the
    checkpoint). The runs are recorded, indexed, and their per-episode results (with their split) land in the
    store's evaluations view.

    examples:
      drivelog eval --checkpoint drivelog-data/checkpoints/<run>/iter-0050.pt --scenario urban --episodes 100
      drivelog eval --checkpoint urban-ppo --split test --episodes 1000   # a release's figure
      drivelog eval --driver sumo --split test --episodes 1000            # the expert on the same episodes
      drivelog eval --checkpoint ckpt.pt --episodes 20 --seed-base 500 --sample
      drivelog eval --driver idm --scenario urban --episodes 100     # SUMO's driver (IDM) on the same seeds
      drivelog eval --driver sumo --scenario urban --episodes 100    # SUMO's default model, Krauss
      drivelog eval --checkpoint urban-ppo --episodes 20            # the policy shipped with drivelog
      drivelog eval --checkpoint ckpt.pt --replay urban-idm-s7-20261213T003000-ab12     # side by side
      drivelog eval --checkpoint ckpt.pt --replay run.mcap --episodes-of-run 0-2 --out /tmp/vs.rrd
      drivelog sql "SELECT algo, avg(success::INT) FROM evaluations GROUP BY algo"
    """
    from drivelog.commands._wiring import progress
    from drivelog.store.home import Home, check_name

    if args.eval_id is not None:  # it names files: tables/evaluations/<id>.parquet, runs/<id>-r<j>.mcap
        check_name(args.eval_id, flag="--eval-id", what="eval id")
    session = build_session(args, EvalConfig.session, _SESSION_FIELDS)  # checks --max-steps before the home
    home = Home(resolve_home(args.home)).ensure_writable()
    if args.replay is not None:
        if args.checkpoint is None:
            raise UsageError("--replay needs --checkpoint", flag="--checkpoint")
        return _replay(home, args)
    if args.replay_episodes is not None or args.out is not None:
        raise UsageError("--episodes-of-run and --out go with --replay", flag="--replay")
    config = build(EvalConfig, args, session=session)
    from drivelog.train.evaluation.evaluate import evaluate, summary_lines

    what = config.checkpoint.name if config.checkpoint is not None else config.driver
    with progress(config.episodes, f"eval {what}", args.quiet) as bar:
        result = evaluate(home, config, index=True, on_episode=bar.on_episode)
    mode = f"{config.mode} policy" if config.driver is None else f"driver {config.driver}"
    print(f"evaluation {result.eval_id}: {mode} on {config.episodes} held-out {config.split} episodes "
          f"(run seeds {', '.join(str(s) for s in config.run_seeds)}), {result.wall_s:.0f} s")
    if config.split == "test":
        _count_test_looks(home, result.rows)
    for line in summary_lines(result.summary):
        print(line)
    print(f"runs: {', '.join(str(p) for p in result.run_paths)}")
    print(f"rows: {result.table} (view evaluations, eval_id = '{result.eval_id}')")
    return 0


def _count_test_looks(home: Any, rows: list[dict[str, Any]]) -> None:
    """On stderr: how often this home has evaluated these weights on the test split (a release looks once)."""
    import sys

    from drivelog.train.evaluation.evaluate import split_evaluations

    if not rows:
        return
    who = rows[0]["checkpoint_hash"] or rows[0]["algo"]
    looks = split_evaluations(home, who, "test")
    print(f"test split: evaluation {len(looks)} of these weights on the test split in this home "
          f"({', '.join(looks)}); a release's figures come from one look", file=sys.stderr)


def _replay(home: object, args: argparse.Namespace) -> int:
    from drivelog.replay import parse_episodes
    from drivelog.store.home import Home
    from drivelog.store.output import out_file
    from drivelog.train.evaluation.resim import resimulate, side_by_side, write_side_by_side_view

    assert isinstance(home, Home)
    out = None if args.out is None else out_file(args.out, home=home, overwrite=args.overwrite)
    episodes = parse_episodes(args.replay_episodes)
    resim = resimulate(home, args.checkpoint, args.replay, episodes=episodes, sample=args.sample,
                       index=True, overwrite=args.overwrite)
    print(f"re-simulated {resim.original.run_id} episode(s) {', '.join(map(str, resim.episodes))} "
          f"as run {resim.new_run_id}")
    print("same seeds, routes and background traffic: " + ("yes (route files and network identical)"
                                                           if resim.same_traffic else "NO (files differ)"))
    for line in side_by_side(resim):
        print(line)
    written, prefixes = write_side_by_side_view(home, resim, out)
    print(f"wrote {written} (runs under {', '.join('/' + p for p in prefixes)})")
    print(f"open it with: rerun {written}")
    return 0
