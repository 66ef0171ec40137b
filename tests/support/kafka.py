"""Helpers for the Kafka ingest/archive tests: per-test topic prefixes, archiving in a thread, file comparison."""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest

from drivelog.ingest.kafka.archiver import Archiver, ArchiverConfig, ArchiveStats
from drivelog.ingest.kafka.client import KafkaConfig, delete_topics
from drivelog.ingest.kafka.sink import topics
from drivelog.store.channels import Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RUN_METADATA, RunFile


def unique(prefix: str) -> str:
    return f"{prefix}{uuid.uuid4().hex[:10]}"


def prefixed(bootstrap: str) -> KafkaConfig:
    """A config whose topics (``drivelog.t<random>.<channel>``) no other test uses."""
    return KafkaConfig(bootstrap=bootstrap, topic_prefix=f"{unique('drivelog.t')}.")


def ci_bootstrap() -> str:
    """The broker CI started (``$DRIVELOG_KAFKA``); skips the test when it is not set."""
    value = os.environ.get("DRIVELOG_KAFKA")
    if not value:
        pytest.skip("DRIVELOG_KAFKA is not set (start a broker with `drivelog kafka up`)")
    return value


def ci_kafka(extra_topics: Callable[[KafkaConfig], Sequence[str]] | None = None) -> Iterator[KafkaConfig]:
    """For a fixture: a :func:`prefixed` config on the CI broker; afterwards its channel topics (and
    ``extra_topics(config)``) are deleted."""
    config = prefixed(ci_bootstrap())
    yield config
    delete_topics(config, [*topics(config), *(extra_topics(config) if extra_topics else ())])


class ArchiverThread:
    """An :class:`Archiver` running in a thread until :meth:`stop` (or its ``until_idle_s``)."""

    def __init__(self, home: Path, config: ArchiverConfig) -> None:
        self.archiver = Archiver(Home(home), config)
        self._stop = threading.Event()
        self.stats: ArchiveStats | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self.stats = self.archiver.run(self._stop)
        except BaseException as exc:  # noqa: BLE001 - surfaced by stop()
            self.error = exc

    def stop(self, timeout_s: float = 30.0) -> ArchiveStats:
        self._stop.set()
        self._thread.join(timeout_s)
        if self.error is not None:
            raise self.error
        assert self.stats is not None, "archiver thread did not finish"
        return self.stats


def wait_for(predicate: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.1)


def per_channel(path: Path) -> dict[Channel, list[tuple[int, bytes]]]:
    """(log time, payload) per channel, in the file's write order."""
    out: dict[Channel, list[tuple[int, bytes]]] = defaultdict(list)
    with RunFile(path) as run_file:
        for msg in sorted(run_file.messages(), key=lambda m: m.sequence):
            out[msg.channel].append((msg.log_time_ns, msg.data))
    return dict(out)


def write_order(path: Path) -> list[tuple[int, Channel, bytes]]:
    with RunFile(path) as run_file:
        return sorted((m.sequence, m.channel, m.data) for m in run_file.messages())


def assert_same_run(recorded: Path, archived: Path, *, run_id: str | None = None) -> None:
    """The archive holds the recorder's messages byte for byte, per channel and in global write order, and
    its metadata and attachments."""
    assert per_channel(archived) == per_channel(recorded)
    assert write_order(archived) == write_order(recorded)
    with RunFile(recorded) as a, RunFile(archived) as b:
        expected = a.metadata()[RUN_METADATA]
        if run_id is not None:
            expected = {**expected, "run_id": run_id}
        assert b.metadata()[RUN_METADATA] == expected
        assert b.attachments() == a.attachments()


def archive(home: Path, kafka: KafkaConfig, run_ids: list[str], timeout_s: float = 60.0) -> ArchiveStats:
    """Archive ``kafka``'s topics into ``home`` with a fresh group until every run in ``run_ids`` is a file."""
    worker = ArchiverThread(home, ArchiverConfig(kafka=kafka, group=unique("g-")))
    try:
        wait_for(lambda: all((home / "runs" / f"{r}.mcap").exists() for r in run_ids), timeout_s,
                 f"archived runs {run_ids}")
    finally:
        stats = worker.stop()
    return stats
