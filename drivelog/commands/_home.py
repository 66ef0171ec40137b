"""The ``--home`` flag every command takes, and the data home it names (the CLI reads ``$DRIVELOG_HOME``)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

HOME_ENV = "DRIVELOG_HOME"
DEFAULT_HOME = "drivelog-data"


def resolve_home(value: str | None) -> Path:
    """``--home`` wins, then ``$DRIVELOG_HOME``, then ``./drivelog-data``."""
    return Path(value or os.environ.get(HOME_ENV) or DEFAULT_HOME)


def add_home(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--home",
        default=None,
        help=f"data home (default: ${HOME_ENV}, else ./{DEFAULT_HOME})",
    )
