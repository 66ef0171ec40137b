"""``drivelog compare``: train every arm over the same seeds, evaluate on the same held-out seeds, write a report."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import sys
from collections.abc import Callable
from typing import Any

from drivelog.commands._flags import add_fields, build
from drivelog.commands._home import add_home, resolve_home
from drivelog.errors import ConfigError, UsageError
from drivelog.store.metrics import MAX_EPISODE_TICKS
from drivelog.train.research.compare_config import CompareConfig
from drivelog.train.research.protocol_config import PAPER_SCENARIOS, PROTOCOLS, ProtocolConfig


def _algos(text: str) -> tuple[str, ...]:
    return tuple(a.strip() for a in text.split(",") if a.strip())


def _lrs(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"not a comma-separated list of numbers: {text!r}", flag="--sweep-lr") from None


_OVERRIDES: dict[str, dict[str, Any]] = {
    "algos": {"type": str, "default": "ppo,lfppo,ppo_gauss", "metavar": "A,B,..."},
    "sweep_lr": {"type": str, "default": "", "metavar": "LR,LR,..."},
    "scenario": {"metavar": "NAME", "default": None},
    "eval_max_steps": {"default": None},
    "name": {"metavar": "NAME"},
    "dataset": {"metavar": "NAME"},
    "sample": {"action": "store_true"},
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("compare", help="train and evaluate PPO / LFPPO / the Gaussian ablation; write a report",
                       description=inspect.cleandoc(run.__doc__ or ""),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_fields(p.add_argument_group("comparison"), CompareConfig, overrides=_OVERRIDES)
    proto = p.add_argument_group("protocol (--protocol paper: the paper's budget; these override it)")
    proto.add_argument("--protocol", choices=PROTOCOLS, default=None,
                       help="paper: 10 runs x 100 training episodes of <= 2,000 ticks per arm, each run's final "
                            "policy and SUMO's driver on the same 20 held-out episodes, urban and suburban "
                            "(--scenario picks one)")
    add_fields(proto, ProtocolConfig, skip=("max_steps", "scenarios", "algos", "name", "sweep_lr", "seed_base",
                                            "envs", "threads"),
               overrides={f: {"default": None} for f in ("runs", "episodes_per_run", "eval_episodes")})
    p.add_argument("--report-only", action="store_true",
                   help="write the report from what the store holds (no training or evaluation)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_home(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Compare learners on one scenario; the report goes to <home>/reports/<name>/report.md (+ PNG figures).

    examples:
      drivelog compare --algos ppo,lfppo --scenario urban --seeds 10 --iterations 50
      drivelog compare --seeds 3 --iterations 8 --episodes 10 --episodes-per-iteration 4 --max-steps 500 \\
          --sweep-lr 3e-5,3e-4 --name urban-small        # Table 1 and one lr sweep over every arm
      drivelog compare --seeds 2 --iterations 2 --episodes 2 --episodes-per-iteration 2 --max-steps 60 \\
          --eval-max-steps 60 --name ci                  # CI-sized
      drivelog compare --name urban-small --seeds 3 --iterations 8 --report-only   # rebuild the report
      drivelog compare --algos bc,bc+ppo,ppo,lfppo --dataset idm-urban --bc-epochs 50 --seeds 3 --iterations 20
      drivelog compare --protocol paper --envs 2     # the paper's: 10 runs x 100 episodes, urban and suburban
      drivelog compare --protocol paper --runs 2 --episodes-per-run 2 --eval-episodes 2 --max-steps 100 \\
          --scenario urban                             # CI-sized; reports/paper-urban-e2-t100/
    """
    from drivelog.store.home import Home, check_name

    if args.name is not None:  # it names reports/<name>/ and every run of the comparison
        check_name(args.name, flag="--name", what="comparison name")
    if args.protocol is not None:
        return _run_protocol(args, _protocol(args))
    for flag in ("runs", "episodes_per_run", "eval_episodes"):
        if getattr(args, flag) is not None:
            raise UsageError(f"--{flag.replace('_', '-')} belongs to a protocol: add --protocol paper",
                             flag="--protocol")
    config = build(CompareConfig, args, algos=_algos(args.algos), sweep_lr=_lrs(args.sweep_lr),
                   scenario=args.scenario or "urban",
                   eval_max_steps=MAX_EPISODE_TICKS if args.eval_max_steps is None else args.eval_max_steps)
    from drivelog.train.research.compare import run_compare

    home = Home(resolve_home(args.home)).ensure_writable()
    if args.report_only:
        from drivelog.train.research.report import write_report
        from drivelog.train.research.sweep import choose_lr

        out = write_report(home, config, tuned_lr=choose_lr(home, config))
        print(f"report {out}")
        return 0

    result = run_compare(home, config, index=True, progress=_progress(args.quiet))
    print(f"compare {config.label}: {len(result.trained)} runs trained, {len(result.skipped)} already done, "
          f"tuned lr {result.tuned_lr:g}, {result.wall_s:.0f} s")
    print(f"report {result.report}")
    return 0


_NOT_WITH_PROTOCOL = {"seeds": "--runs", "iterations": "--episodes-per-run", "episodes": "--eval-episodes",
                      "episodes_per_iteration": "--episodes-per-run", "eval_max_steps": "--max-steps",
                      "sweep_seeds": None, "sample": None, "dataset": None}


def _protocol(args: argparse.Namespace) -> ProtocolConfig:
    """The protocol's config from the flags; a comparison flag that the protocol sets itself is refused."""
    defaults = {f.name: f.default for f in dataclasses.fields(CompareConfig)}
    for name, instead in _NOT_WITH_PROTOCOL.items():
        value = getattr(args, name)
        if value is not None and value != defaults[name]:
            hint = f"; use {instead}" if instead else ""
            raise UsageError(f"--{name.replace('_', '-')} does not apply with --protocol paper{hint}",
                             flag=f"--{name.replace('_', '-')}")
    given = {f: getattr(args, f) for f in ("runs", "episodes_per_run", "eval_episodes")
             if getattr(args, f) is not None}
    scenarios = (args.scenario,) if args.scenario else PAPER_SCENARIOS
    return ProtocolConfig(**given, max_steps=args.max_steps, scenarios=scenarios, algos=_algos(args.algos),
                          name=args.name or "paper", sweep_lr=_lrs(args.sweep_lr), seed_base=args.seed_base,
                          envs=args.envs, threads=args.threads)


def _run_protocol(args: argparse.Namespace, protocol: ProtocolConfig) -> int:
    from drivelog.store.home import Home
    from drivelog.train.research.protocol import run_protocol

    home = Home(resolve_home(args.home)).ensure_writable()
    if args.report_only:
        from drivelog.train.research.paper_report import write_paper_report
        from drivelog.train.research.sweep import choose_lr

        for scenario in protocol.scenarios:
            config = protocol.compare_config(scenario)
            print(f"report {write_paper_report(home, protocol, config, tuned_lr=choose_lr(home, config))}")
        from drivelog.train.research.paper_summary import write_summary

        summary = write_summary(home, protocol)
        if summary is not None:
            print(f"summary {summary}")
        return 0

    done = run_protocol(home, protocol, index=True, progress=_progress(args.quiet))
    for r in done.results:
        print(f"compare {r.compare.config.label}: {len(r.compare.trained)} runs trained, "
              f"{len(r.compare.skipped)} already done, SUMO's driver {'driven' if r.reference_driven else 'reused'}, "
              f"{r.compare.wall_s:.0f} s")
        print(f"report {r.report}")
    if done.summary is not None:
        print(f"summary {done.summary}")
    return 0


def _progress(quiet: bool) -> Callable[[str], None]:
    """Progress lines on stderr, or none with --quiet (both compare modes)."""

    def progress(line: str) -> None:
        if not quiet:
            print(line, file=sys.stderr, flush=True)

    return progress
