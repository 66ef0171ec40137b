"""The archiver's fsync thread: a batch's offsets become committable only after its part files are fsynced,
in order, and an fsync error keeps them (and every later batch's) uncommitted. Unit tests: ``os.fsync`` is
replaced by a gate the test opens, so nothing here depends on timing; the archiver against a real broker is
tests/test_kafka*.py."""

from __future__ import annotations

import threading

import pytest

from drivelog.ingest.kafka import syncer
from drivelog.ingest.kafka.syncer import Syncer


class Gate:
    """An ``os.fsync`` stand-in that blocks until opened and records the descriptors it synced."""

    def __init__(self, fail_on: int | None = None) -> None:
        self.open, self.entered = threading.Event(), threading.Event()
        self.synced: list[int] = []
        self.fail_on = fail_on

    def __call__(self, fd: int) -> None:
        self.entered.set()
        self.open.wait(30)
        if fd == self.fail_on:
            raise OSError(5, "Input/output error")
        self.synced.append(fd)


def test_offsets_are_committable_only_after_their_fsync(monkeypatch: pytest.MonkeyPatch) -> None:
    gate = Gate()
    monkeypatch.setattr(syncer.os, "fsync", gate)
    fsyncs = Syncer()
    try:
        fsyncs.submit([11, 12], {("t", 0): 5})
        fsyncs.submit([], {("t", 0): 9, ("t", 1): 3})  # a batch that wrote nothing waits for the one before
        assert gate.entered.wait(30)
        assert fsyncs.durable() == {}  # the first fsync has not returned: nothing may be committed
        gate.open.set()
        fsyncs.drain()
        assert gate.synced == [11, 12]
        assert fsyncs.durable() == {("t", 0): 9, ("t", 1): 3}  # both batches, the later offsets winning
        assert fsyncs.durable() == {}  # handed out once
    finally:
        gate.open.set()
        fsyncs.close()


def test_an_fsync_error_leaves_its_batch_and_later_ones_uncommitted(monkeypatch: pytest.MonkeyPatch) -> None:
    gate = Gate(fail_on=12)
    monkeypatch.setattr(syncer.os, "fsync", gate)
    fsyncs = Syncer()
    try:
        fsyncs.submit([11], {("t", 0): 5})
        fsyncs.submit([12], {("t", 0): 8})
        fsyncs.submit([13], {("t", 0): 9})
        gate.open.set()
        with pytest.raises(OSError, match="Input/output"):
            fsyncs.drain()
        assert 13 not in gate.synced
        with pytest.raises(OSError):  # every later call says so; nothing of batch 2 or 3 is handed out
            fsyncs.durable()
        with pytest.raises(OSError):
            fsyncs.submit([14], {("t", 0): 10})
    finally:
        fsyncs.close()
