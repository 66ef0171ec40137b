"""A session's scratch folder (the episode route files SUMO loads), removed at close, swept when its owner died.

A folder is ``<root>/drivelog-session-<pid>-<random>/`` and holds ``.lock``, on which its owner keeps an
exclusive ``flock`` for the folder's life. The kernel drops that lock when the owner exits however it exits
(killed included), so a folder whose lock can be taken is one nobody owns: the next scratch folder made under the
same root removes it. A live folder, of this process or another, is never touched (its lock is held); nor is
anything but such folders (another user's, a name without ``.lock``).
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from pathlib import Path

PREFIX = "drivelog-session-"


class ScratchDir:
    """A fresh scratch folder under ``root`` (default: the system temp dir), made after sweeping the orphans
    there (:func:`sweep`); :meth:`close` removes it. Context manager."""

    def __init__(self, root: Path | None = None) -> None:
        root = Path(tempfile.gettempdir()) if root is None else root
        root.mkdir(parents=True, exist_ok=True)
        sweep(root)
        # Made under a hidden name and renamed once locked: a sweeper sees only folders whose lock exists.
        building = Path(tempfile.mkdtemp(prefix=f".{PREFIX}{os.getpid()}-", dir=root))
        self._lock = open(building / ".lock", "w")  # noqa: SIM115 - held open for the folder's life
        fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        self.path = root / building.name[1:]
        building.rename(self.path)

    def close(self) -> None:
        """Remove the folder and everything in it (idempotent)."""
        if not self._lock.closed:
            shutil.rmtree(self.path, ignore_errors=True)
            self._lock.close()

    def __enter__(self) -> ScratchDir:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def sweep(root: Path) -> list[Path]:
    """Remove the scratch folders under ``root`` that no live process holds; returns those removed."""
    removed: list[Path] = []
    try:
        candidates = [p for p in root.iterdir() if p.name.startswith(PREFIX)]
    except OSError:
        return removed
    for folder in candidates:
        try:
            if folder.stat().st_uid != os.getuid():
                continue
            lock = open(folder / ".lock", "r+")  # noqa: SIM115 - closed below
        except OSError:  # not a folder of ours, no lock (not ours, or gone meanwhile)
            continue
        with lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:  # held: its owner is alive
                continue
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed
