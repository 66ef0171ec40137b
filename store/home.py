"""The data home's layout: one place for every path under it (versioned like the formats); its index lock."""

from __future__ import annotations

import fcntl
import os
import re
import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from drivelog.errors import ConfigError, NotFoundError, StoreError, UsageError

LAYOUT_VERSION = "1"
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
"""What a user-supplied name that becomes a file or folder name may be: a run id, a run name, an eval id."""
NAME_MAX_CHARS = 128
STORE_DIRS = ("runs", "tables", "checkpoints", "consumed", "datasets", "archive", "networks")
"""The home's folders of stored data (``consumed`` and ``datasets`` are named by ``drivelog.train``)."""


def check_name(value: str, *, flag: str, what: str = "name") -> str:
    """``value`` when it is a name and not a path (:data:`NAME_PATTERN`, at most :data:`NAME_MAX_CHARS`);
    raises :class:`ConfigError` naming ``flag``. Keeps ``../x`` and ``/abs/x`` from leaving the data home."""
    if len(value) > NAME_MAX_CHARS or not NAME_PATTERN.fullmatch(value):
        shown = repr(value) if len(value) <= 60 else repr(value[:57] + "...")
        raise ConfigError(f"{what} {shown} must be 1-{NAME_MAX_CHARS} letters, digits, '.', '_' or '-', "
                          "starting with a letter or digit", flag=flag)
    return value


def fresh_name(*parts: object) -> str:
    """A new run id or run name: ``<part>-<part>-...-<UTC time>-<4 random hex>`` (what every recorder, trainer
    and dataset run is called when the user names none)."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    return "-".join([*(str(p) for p in parts), stamp, secrets.token_hex(2)])


@dataclass(frozen=True)
class Home:
    """``root/runs/*.mcap``, ``catalog.duckdb``, ``tables/<channel>/``, ``rerun/``, ``checkpoints/``,
    ``reports/``, ``networks/`` (built SUMO networks, a cache), ``.sql-tmp/`` (DuckDB's spill files),
    ``.session-tmp/`` (simulation sessions' scratch folders)."""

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
    def sql_tmp(self) -> Path:
        """DuckDB's ``temp_directory`` for queries (spills of big sorts and joins; created when needed)."""
        return self.root / ".sql-tmp"

    @property
    def session_tmp(self) -> Path:
        """Where sessions recording into this home keep their scratch folders (``drivelog.ingest.sim.scratch``:
        removed at close, those of killed processes swept by the next session)."""
        return self.root / ".session-tmp"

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

    def catalog_path(self, path: Path) -> str:
        """How the catalog (``files.path``, ``runs.path``) names a run file: relative to the home, POSIX, when it
        lies inside it (so a copied or moved home keeps its catalog), else its absolute path."""
        resolved = Path(path).resolve()
        try:
            return resolved.relative_to(self.root.resolve()).as_posix()
        except ValueError:
            return str(resolved)

    def catalog_file(self, name: str) -> Path:
        """The file a catalog path names (:meth:`catalog_path`'s inverse; an absolute one as it is)."""
        return Path(name) if Path(name).is_absolute() else self.root / name

    def run_file(self, run_id: str) -> Path:
        return self.runs / f"{run_id}.mcap"

    @property
    def locks(self) -> Path:
        """``.locks/<name>.lock``: one per training run or evaluation being written (:func:`hold_lock`)."""
        return self.root / ".locks"

    def owns(self, path: Path) -> bool:
        """Whether ``path`` is one of the store's own files: the catalog (and its WAL), a dot-file at the root
        (locks, spill files), or anything under :data:`STORE_DIRS`. ``--out`` never writes there."""
        root, target = self.root.resolve(), path.resolve()
        if not target.is_relative_to(root) or target == root:
            return False
        first = target.relative_to(root).parts[0]
        return first in STORE_DIRS or first.startswith((".", self.catalog.name))

    def ensure_writable(self) -> Home:
        """Create the home and check it is writable; raises :class:`UsageError` naming ``--home``."""
        try:
            self.runs.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"cannot create data home {self.root}: {exc.strerror}", flag="--home") from exc
        if not os.access(self.runs, os.W_OK):
            raise UsageError(f"data home {self.root} is not writable", flag="--home")
        return self


def relocated(home: Home, files: list[dict[str, Any]]) -> dict[str, str]:
    """The absolute ``files`` paths of a catalog written before store 1.2, each to the path it has relative to
    ``home``: a path under the home; and, for a copied or moved home, ``<old home>/runs/<name>`` when this home's
    ``runs/<name>`` has the row's size (its hash is checked when it is indexed). A path none of these fit, or
    one whose new path another row holds, keeps its absolute path."""
    root = home.root.resolve()
    taken = {row["path"] for row in files}
    renames: dict[str, str] = {}
    for row in files:
        old = Path(row["path"])
        if not old.is_absolute():
            continue
        if old.is_relative_to(root):
            new = old.relative_to(root).as_posix()
        elif old.parent.name == home.runs.name and _size(home.runs / old.name) == row["size_bytes"]:
            new = f"{home.runs.name}/{old.name}"
        else:
            continue
        if new not in taken:
            renames[row["path"]] = new
            taken.add(new)
    return renames


def _size(path: Path) -> int | None:
    try:
        return path.stat().st_size if path.is_file() else None
    except OSError:
        return None


def resolve_run(source: str | Path, home: Home | None = None) -> Path:
    """The MCAP file of ``source``: a path to a file, or a run id in ``home``; raises :class:`NotFoundError`."""
    path = Path(source)
    if path.suffix == ".mcap" or path.exists() or "/" in str(source):
        if not path.exists():
            raise NotFoundError(f"no such file: {path}")
        return path
    if home is None:
        raise NotFoundError(f"unknown run {str(source)!r}: give an .mcap path or a data home")
    candidate = home.run_file(str(source))
    if not candidate.exists():
        raise NotFoundError(f"unknown run {str(source)!r} in {home.runs} (list runs with: drivelog runs, "
                            f"or give the path of an .mcap file)")
    return candidate


@contextmanager
def index_lock(home: Home, timeout_s: float) -> Iterator[None]:
    """Hold ``<home>/.index.lock`` (one index per data home); :class:`StoreError` after ``timeout_s``."""
    try:
        home.root.mkdir(parents=True, exist_ok=True)
        lock = open(home.root / ".index.lock", "a+")  # closed by the with below
    except OSError as exc:
        raise unwritable(home, exc) from exc
    with lock as f:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise StoreError(f"another drivelog index is running on {home.root}") from None
                time.sleep(0.1)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


class NameLock:
    """An exclusive ``flock`` on ``<home>/.locks/<name>.lock`` held until :meth:`release` (or until the process
    ends: the kernel drops it with the file). Not blocking: a second holder is refused at once, unless ``wait``
    (then it waits for the first to let go: for work that any one of several processes may do for all)."""

    def __init__(self, home: Home, name: str, *, busy: str, flag: str, wait: bool = False) -> None:
        check_name(name, flag=flag)
        try:
            home.locks.mkdir(parents=True, exist_ok=True)
            self._file: IO[str] | None = open(home.locks / f"{name}.lock", "a+")
        except OSError as exc:
            raise unwritable(home, exc) from exc
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            self._file.close()
            self._file = None
            raise UsageError(f"{busy} is being written by another drivelog process; wait for it to end",
                             flag=flag) from None

    def release(self) -> None:
        """Give the lock up (idempotent)."""
        if self._file is not None:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_UN)  # also for forked children sharing the file
            self._file.close()
            self._file = None

    def __enter__(self) -> NameLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def unwritable(home: Home, exc: OSError) -> UsageError:
    """The one-line error of a data home that cannot be written (``--home``)."""
    return UsageError(f"cannot write the data home {home.root}: {exc.strerror or exc}", flag="--home")
