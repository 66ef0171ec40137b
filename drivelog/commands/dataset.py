"""``drivelog dataset build|check|export|show``: offline datasets from the store (``drivelog.train.offline``)."""

from __future__ import annotations

import argparse
import inspect
import json
from pathlib import Path

from drivelog.commands._home import add_home, resolve_home
from drivelog.commands._ranges import FIELD_RANGES, Range, real

_ACTIONS = ("build", "check", "export", "show")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from drivelog.ingest.sim.shaping import ACTION_SETS

    parser = sub.add_parser("dataset", help="build offline RL datasets from SQL over episodes; export to Minari",
                            description=inspect.cleandoc(run.__doc__ or ""),
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    build = actions.add_parser("build", help="select episodes by SQL; write datasets/NAME/ (transitions + manifest)")
    build.add_argument("name", metavar="NAME", help="dataset name (letters, digits, '.', '_', '-')")
    build.add_argument("--where", required=True, metavar="SQL",
                       help="condition over the episodes view, e.g. \"driver = 'idm' AND success\"")
    build.add_argument("--decision-ticks", type=FIELD_RANGES["SessionConfig"]["decision_ticks"], default=10, metavar="N",
                       help="ticks per decision (default 10, the policy's 0.5 s)")
    build.add_argument("--action-set", default="skills", choices=list(ACTION_SETS),
                       help="the dataset's actions; inferred in this set for drivers that chose none "
                            "(default skills)")
    check = actions.add_parser("check", help="re-simulate each episode with the dataset's actions; label fidelity")
    check.add_argument("name", metavar="NAME")
    check.add_argument("--max-distance", type=real(0, 1e6, lo_open=True), default=5.0, metavar="M", dest="max_distance_m",
                       help="largest distance (m) between the recorded and re-simulated ego at the same tick "
                            "for an episode to count as reproduced (default 5)")
    check.add_argument("--worst", type=Range(0, 1000), default=5, metavar="N",
                       help="episodes to list, farthest from their recording first (default 5)")
    export = actions.add_parser("export", help="write a dataset as Minari (minari.load_dataset) or flat Parquet")
    export.add_argument("name", metavar="NAME")
    export.add_argument("--format", required=True, choices=["minari", "parquet"], dest="fmt")
    export.add_argument("--out", type=Path, default=None, metavar="PATH",
                        help="minari: the datasets root (default <home>/minari); parquet: the file "
                             "(default datasets/NAME/NAME.parquet)")
    show = actions.add_parser("show", help="print a dataset's manifest (JSON)")
    show.add_argument("name", metavar="NAME")
    for action in (build, check, export):
        action.add_argument("--overwrite", action="store_true", help="replace what exists (default: refuse)")
    for action in (build, check, export, show):
        add_home(action)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Offline datasets: the store's episodes, selected by SQL, as (obs, action, reward, next obs) decisions.

    examples:
      drivelog record --scenario urban --driver idm --episodes 20 --seed 11 && drivelog index
      drivelog dataset build idm-urban --where "driver = 'idm' AND success AND scenario = 'urban'"
      drivelog dataset show idm-urban                            # the manifest: query, runs, counts, rule
      drivelog dataset check idm-urban     # label fidelity: its actions re-simulated vs the recordings
      drivelog dataset export idm-urban --format minari          # -> <home>/minari/drivelog/idm-urban-v0
      MINARI_DATASETS_PATH=drivelog-data/minari python -c \\
          "import minari; print(minari.load_dataset('drivelog/idm-urban-v0').total_episodes)"
      drivelog dataset export idm-urban --format parquet         # -> datasets/idm-urban/idm-urban.parquet
      drivelog train --algo bc --dataset idm-urban --epochs 30   # behaviour cloning (a PPO checkpoint)

    Rows are decisions every --decision-ticks ticks (the learner's transitions). SUMO's driver chooses no
    action, so its episodes' actions are inferred from the recorded dynamics (docs/datasets.md); the
    manifest names the rule and its version. The same query over the same runs writes the same bytes.
    check drives each episode's actions back through SUMO from its recorded seed and settings and counts the
    episodes that end as recorded with the ego within --max-distance of its recorded path (label fidelity);
    rows in tables/dataset_checks/NAME.parquet (view dataset_checks). Exit 0: the check ran, whatever it found.
    """
    from drivelog.store.home import Home

    home = Home(resolve_home(args.home))
    if args.action == "build":
        return _build(home, args)
    if args.action == "check":
        return _check(home, args)
    if args.action == "export":
        from drivelog.train.offline.export import export

        out = export(home.ensure_writable(), args.name, args.fmt, args.out, overwrite=args.overwrite)
        print(f"dataset {args.name} exported as {args.fmt}: {out}")
        if args.fmt == "minari":
            from drivelog.train.offline.layout import minari_id

            print(f"open it with: MINARI_DATASETS_PATH={out.parent.parent} python -c \"import minari; "
                  f"minari.load_dataset('{minari_id(args.name)}')\"")
        return 0
    from drivelog.train.offline.layout import read_dataset

    print(json.dumps(read_dataset(home, args.name).manifest, indent=1, sort_keys=True))
    return 0


def _build(home: object, args: argparse.Namespace) -> int:
    from drivelog.store.home import Home
    from drivelog.train.offline import BuildConfig, build_dataset

    assert isinstance(home, Home)
    config = BuildConfig(name=args.name, where=args.where, decision_ticks=args.decision_ticks,
                         action_set=args.action_set, overwrite=args.overwrite)
    result = build_dataset(home, config)
    c = result.manifest["counts"]
    print(f"dataset {args.name}: {c['episodes']} episodes of {c['runs']} runs, {c['transitions']} transitions "
          f"({c['decided']} decided, {c['inferred']} inferred), {c['ticks']} ticks")
    print("actions " + ", ".join(f"{k} {v}" for k, v in c["actions"].items()))
    print(f"wrote {result.path}")
    return 0


def _check(home: object, args: argparse.Namespace) -> int:
    from drivelog.store.home import Home
    from drivelog.train.offline.checker import CheckConfig, check_dataset, report_lines

    assert isinstance(home, Home)
    config = CheckConfig(name=args.name, max_distance_m=args.max_distance_m, overwrite=args.overwrite)
    result = check_dataset(home, config)
    for line in report_lines(result, args.worst):
        print(line)
    print(f"wrote {result.path} (view dataset_checks)")
    return 0
