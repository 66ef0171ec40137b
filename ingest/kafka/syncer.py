"""The archiver's fsync thread: spooled batches made durable in order, their offsets committable after.

The archiver (:mod:`drivelog.ingest.kafka.archiver`) writes each batch to its spool part files and hands the
descriptors here; the consumer polls on while the disk flushes (an fsync under another writer's load can take
seconds: ``bench/fsync_latency.py``), and a batch's offsets are committed only once its fsync has returned.
"""

from __future__ import annotations

import os
import threading

from drivelog.ingest.kafka.client import TopicOffsets


class Syncer:
    """Makes spooled batches durable in order on its own thread; a batch's offsets become committable once
    the part files it wrote are fsynced.

    :meth:`submit` hands over a batch's descriptors (already written, see ``PartWriter.write_out``) and its
    offsets; :meth:`durable` returns the offsets of every batch fsynced since the last call; :meth:`drain`
    waits for every submitted batch (before a part file is closed, a run assembled or the final commit). An
    fsync error stops the syncer: its batch and later ones never become committable (a restart re-reads
    them), and the error is raised by the next call.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._jobs: list[tuple[list[int], TopicOffsets]] = []
        self._done: TopicOffsets = {}
        self._busy = False
        self._error: BaseException | None = None
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="drivelog-archiver-fsync", daemon=True)
        self._thread.start()

    def submit(self, fds: list[int], offsets: TopicOffsets) -> None:
        with self._cond:
            self._raise()
            self._jobs.append((fds, dict(offsets)))
            self._cond.notify_all()

    def durable(self) -> TopicOffsets:
        with self._cond:
            self._raise()
            done, self._done = self._done, {}
            return done

    def drain(self) -> None:
        with self._cond:
            while (self._jobs or self._busy) and self._error is None:
                self._cond.wait()
            self._raise()

    def close(self) -> None:
        """Finish the submitted batches, then stop the thread (errors are left to :meth:`drain`)."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        self._thread.join()

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._jobs and not self._stopped:
                    self._cond.wait()
                if not self._jobs or self._error is not None:
                    return
                fds, offsets = self._jobs.pop(0)
                self._busy = True
            try:
                for fd in fds:
                    os.fsync(fd)
            except BaseException as exc:  # noqa: BLE001 - raised on the consumer's thread by the next call
                with self._cond:
                    self._error, self._busy = exc, False
                    self._jobs.clear()
                    self._cond.notify_all()
                return
            with self._cond:
                self._done.update(offsets)
                self._busy = False
                self._cond.notify_all()
