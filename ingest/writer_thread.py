"""The recorder's writer thread: the encode-and-write half of each tick, beside the simulation thread."""

from __future__ import annotations

import os
import queue
import sys
import threading
from collections.abc import Callable
from types import TracebackType
from typing import Any


def uses_writer_thread(step_releases_gil: bool) -> bool:
    """Whether the recorder encodes and writes on a second thread: only when SUMO's step lets it run meanwhile
    and a second CPU is there to run it."""
    return writer_thread_off(step_releases_gil) is None


def writer_thread_off(step_releases_gil: bool) -> str | None:
    """Why the recorder runs without its writer thread (about 20% slower), or None when it uses it."""
    if not step_releases_gil:
        return "drivelog.ingest._sumostep is not built: install a C++ compiler (g++) and reinstall drivelog"
    if _cpus() < 2:
        return "only one CPU is available to this process"
    return None


def _cpus() -> int:
    affinity = getattr(os, "sched_getaffinity", None)  # Linux only
    return len(affinity(0)) if affinity else os.cpu_count() or 1


class WriterThread:
    """Runs submitted calls on one thread, in order: the recorder's encode-and-write half of each tick.

    The simulation thread releases the GIL while SUMO steps (``SumoSim.releases_gil``), so the writer works on
    the previous tick meanwhile instead of after it. At most ``depth`` calls wait; beyond that ``submit`` waits
    until the writer has caught up. An exception on the writer thread stops it (later calls are skipped) and is raised by the next
    ``submit``, ``drain`` or the exit of the ``with`` block. Leaving the block drains the queue first, so every
    tick submitted before an error or interrupt on the simulation thread still reaches the file.

    With ``threaded=False`` (libsumo's own step, which holds the GIL, or a single CPU) calls run inline on the
    caller's thread: a second thread would only add switching there (bench/record_overhead.py measures it).
    """

    _SWITCH_S = 0.0002
    """GIL switch interval while the writer runs (default 5 ms): a thread wanting the GIL waits at most this long
    for the other to let go, so neither the simulation nor the writer stalls for milliseconds at a time."""

    def __init__(self, *, threaded: bool, depth: int = 64) -> None:
        self.threaded = threaded
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()  # one C call a put (queue.Queue: ~20 us a tick)
        self._depth = depth
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="drivelog-writer", daemon=True)
        self._switch = sys.getswitchinterval()

    def __enter__(self) -> WriterThread:
        if not self.threaded:
            return self
        sys.setswitchinterval(min(self._switch, self._SWITCH_S))
        self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if not self.threaded:
            return
        self._queue.put(None)
        self._thread.join()
        sys.setswitchinterval(self._switch)
        if exc is None:
            self._raise()

    def submit(self, fn: Callable[..., None], *args: Any) -> None:
        if not self.threaded:
            fn(*args)
            return
        self._raise()
        if self._queue.qsize() >= self._depth:
            self.drain()
        self._queue.put((fn, args))

    def drain(self) -> None:
        """Wait until every submitted call has run; raise the writer's error if one failed."""
        if not self.threaded:
            return
        done = threading.Event()
        self._queue.put(done)
        done.wait()
        self._raise()

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if isinstance(item, threading.Event):  # drain()'s marker: everything before it has run
                item.set()
                continue
            if self._error is None:
                fn, args = item
                try:
                    fn(*args)
                except BaseException as exc:  # noqa: BLE001 - handed to the simulation thread
                    self._error = exc
