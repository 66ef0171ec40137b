"""Where a command's ``--out`` may write: the one rule of every verb that takes it (sql, runs, episodes, view,
eval --replay, dataset export, doctor --recover).

- Never into the data home's own files (:meth:`~drivelog.store.home.Home.owns`: the catalog, ``runs/``,
  ``tables/``, ``checkpoints/`` ...), not even with ``--overwrite``: a query result is not a recording.
- An existing regular file only with ``--overwrite``. The output is written whole under a temporary name in the
  target's folder, then renamed over it; without ``--overwrite`` it is published with ``link()``, which fails
  when a file appeared meanwhile, so a file is never replaced by a race either.
- A symlink is followed: its target is what is checked and replaced, and the link stays a link.
- A pipe or character device (a FIFO, ``/dev/null``) and a descriptor (``/dev/stdout``, ``/dev/fd/3``) are
  written to, never renamed over; a directory, block device or socket is refused.

Every refusal is a :class:`~drivelog.errors.UsageError` naming the flag (exit 2), raised before any work.
"""

from __future__ import annotations

import errno
import os
import shutil
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from drivelog.errors import UsageError
from drivelog.store.home import Home
from drivelog.store.tables import TMP_SUFFIX, tmp_name

__all__ = ["OutFile", "out_file", "refuse_store"]

REPLACE_HINT = "pass --overwrite to replace it"
DESCRIPTORS = ("/dev/stdout", "/dev/stderr", "/dev/fd/", "/proc/self/fd/")
"""Paths that name a descriptor of this process (``--out /dev/stdout``): whatever it is open on, a pipe or a
file the shell redirected to, is written through it, never replaced by a rename."""


@dataclass(frozen=True)
class OutFile:
    """A checked ``--out`` target (make one with :func:`out_file`); write it with :meth:`writing`."""

    given: Path
    """The path as the user gave it (what messages show)."""
    path: Path
    """Where the bytes go: ``given`` with its symlinks resolved."""
    overwrite: bool
    stream: bool
    """A pipe or character device: written to in place."""
    flag: str = "--out"
    hint: str = REPLACE_HINT

    @contextmanager
    def writing(self) -> Iterator[Path]:
        """A temporary file to write the whole output to; published at :attr:`path` when the block ends without
        an error, else removed (the target is then as it was). An ``OSError`` becomes one line naming the flag."""
        tmp = self._temporary()
        try:
            try:
                yield tmp
                self._publish(tmp)
            except OSError as exc:
                raise UsageError(f"cannot write {self.given}: {exc.strerror or exc}", flag=self.flag) from exc
        finally:
            tmp.unlink(missing_ok=True)

    def _temporary(self) -> Path:
        if self.stream:  # never a file beside a device or pipe (in /dev, say)
            fd, name = tempfile.mkstemp(prefix=".drivelog-out-", suffix=TMP_SUFFIX)
            os.close(fd)
            os.unlink(name)  # a free random name: writers that create their file exclusively (RunWriter) can
            return Path(name)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"cannot create {self.given.parent}: {exc.strerror}", flag=self.flag) from exc
        return tmp_name(self.path)

    def _publish(self, tmp: Path) -> None:
        if self.stream:
            with open(tmp, "rb") as src, open(self.path, "wb") as dst:
                shutil.copyfileobj(src, dst)
        elif self.overwrite:
            os.replace(tmp, self.path)
        else:
            try:
                os.link(tmp, self.path)  # fails if the name was taken since the check
            except FileExistsError:
                raise _exists(self.given, self.flag, self.hint) from None
            except OSError as exc:
                if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EMLINK):
                    raise
                if self.path.exists():  # a file system without hard links: check, then rename
                    raise _exists(self.given, self.flag, self.hint) from None
                os.replace(tmp, self.path)


def out_file(path: Path, *, home: Home | None, overwrite: bool, flag: str = "--out",
             hint: str = REPLACE_HINT) -> OutFile:
    """Check ``path`` as an output (module docstring) before any work; ``home``: the data home the command
    uses, whose own files are refused. ``hint`` says what to do about a file that exists."""
    given = Path(path)
    if os.path.abspath(given).startswith(DESCRIPTORS):  # this process's own stdout, an fd: written to
        return OutFile(given, given, overwrite, True, flag, hint)
    target = given.resolve()  # follows symlinks, a dangling one's too
    refuse_store(given, home, flag=flag)
    try:
        mode: int | None = os.stat(target).st_mode
    except FileNotFoundError:
        mode = None
    except OSError as exc:
        raise UsageError(f"cannot write {given}: {exc.strerror}", flag=flag) from exc
    if mode is None:
        _check_folder(given, target, flag)
    elif stat.S_ISDIR(mode):
        raise UsageError(f"{given} is a directory; give a file name", flag=flag)
    elif stat.S_ISREG(mode):
        if not overwrite:
            raise _exists(given, flag, hint)
    elif not (stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)):
        raise UsageError(f"{given} is not a regular file, a pipe or a character device", flag=flag)
    stream = mode is not None and not stat.S_ISREG(mode)
    return OutFile(given, target, overwrite, stream, flag, hint)


def refuse_store(path: Path, home: Home | None, *, flag: str = "--out") -> None:
    """Refuse ``path`` (a file or a folder to write into) when it is one of ``home``'s own files."""
    if home is not None and home.owns(Path(path)):
        raise UsageError(f"{path} is one of the data home's own files (the catalog, runs/, tables/, checkpoints/"
                         " ...); --out never writes there: choose a path outside them", flag=flag)


def _check_folder(given: Path, target: Path, flag: str) -> None:
    """The nearest existing folder above a new file must be a writable directory."""
    folder = target.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise UsageError(f"cannot create {given.parent}: {folder.name} is not a directory", flag=flag)
    if not os.access(folder, os.W_OK):
        raise UsageError(f"{given.parent} is not writable", flag=flag)


def _exists(given: Path, flag: str, hint: str) -> UsageError:
    return UsageError(f"{given} exists; {hint}", flag=flag)
