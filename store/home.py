"""The data home's layout: one place for every path under it (versioned like the formats)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from drivelog.errors import UsageError

LAYOUT_VERSION = "1"


@dataclass(frozen=True)
class Home:
    """``root/runs/*.mcap``, ``catalog.duckdb``, ``tables/<channel>/``, ``rerun/``, ``checkpoints/``,
    ``reports/``, ``networks/`` (built SUMO networks, a cache)."""

    root: Path

    @property
    def runs(self) -> Path:
        return self.root / "runs"

    @property
    def catalog(self) -> Path:
        return self.root / "catalog.duckdb"

    @property
    def tables(self) -> Path:
        return self.root / "tables"

    @property
    def rerun(self) -> Path:
        return self.root / "rerun"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def reports(self) -> Path:
        return self.root / "reports"

    @property
    def networks(self) -> Path:
        return self.root / "networks"

    def run_file(self, run_id: str) -> Path:
        return self.runs / f"{run_id}.mcap"

    def ensure_writable(self) -> Home:
        """Create the home and check it is writable; raises :class:`UsageError` naming ``--home``."""
        try:
            self.runs.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"cannot create data home {self.root}: {exc.strerror}", flag="--home") from exc
        if not os.access(self.runs, os.W_OK):
            raise UsageError(f"data home {self.root} is not writable", flag="--home")
        return self
