"""The ``drivelog`` command line: one verb per module under ``drivelog.commands``.

This module only builds the parser and maps errors: each command module exposes ``register(subparsers)``,
which adds its parser and sets ``func`` to ``run(args) -> int`` (heavy libraries are imported inside ``run``,
so ``drivelog --help`` stays instant); what commands share lives in ``drivelog.commands._*`` (``--home`` in
``_home``), never here. Errors from drivelog become one line on stderr and an exit code (2 for bad input, 1
otherwise).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from drivelog.errors import DrivelogError
from drivelog.version import __version__

# Explicit list: a command exists because it is named here, not because a module was imported.
COMMAND_MODULES = (
    "scenarios",
    "record",
    "index",
    "sql",
    "runs",
    "episodes",
    "replay",
    "view",
    "doctor",
    "kafka",
    "archive",
    "train",
    "actor",
    "eval",
    "compare",
    "dataset",
    "demo",
)

DESCRIPTION = ("drivelog: record SUMO driving sessions at 20 Hz to MCAP and Kafka, query them with SQL, replay "
               "them, train PPO/LFPPO from the stream, and inspect them in rerun.")
EPILOG = """examples:
  drivelog demo                                    the whole loop on embedded defaults
  drivelog record --scenario urban --driver idm --episodes 3 --seed 7
  drivelog index && drivelog sql "SELECT outcome, count(*) FROM episodes GROUP BY 1"
  drivelog train --algo lfppo --scenario urban --iterations 10 --seed 1
  drivelog view RUN_ID

every command takes --home DIR (else $DRIVELOG_HOME, else ./drivelog-data); 'drivelog COMMAND -h' for more."""

class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2, like every other bad input
        self.exit(2, f"drivelog: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="drivelog", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"drivelog {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:  # a missing or misspelt module fails here, at start-up, not as a lost verb
        importlib.import_module(f"drivelog.commands.{name}").register(sub)
    from drivelog.commands._ranges import show_ranges

    show_ranges(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a refused command line (its one line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except DrivelogError as exc:
        print(f"drivelog {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"drivelog {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    except OSError as exc:  # a full disk, a vanished directory: one line, no traceback
        print(f"drivelog {args.command}: error: {exc.strerror or exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
