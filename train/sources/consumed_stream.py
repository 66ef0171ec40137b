"""The consumed stream: what a Kafka learner consumed, in the order it consumed it, as one MCAP file.

Format ``drivelog.consumed`` version 1, at ``<home>/consumed/<train_run>.mcap`` (``-i<k>`` for a learner
resumed at iteration k), kept out of ``runs/`` because it interleaves many runs: the ``ego`` payloads exactly
as consumed on a 50 ms consumption clock, plus ``source_run`` and ``batch`` events. The records in full:
docs/training.md ("The consumed stream"). :func:`read_stream` turns such a file (or any ordinary run file) back
into ``(run id, ego)`` items and batch markers, in file order."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivelog.closing import Closing
from drivelog.replay.source import ReplayRecord
from drivelog.store import codec
from drivelog.store.channels import TICK_NS, Channel
from drivelog.store.home import Home
from drivelog.store.mcap_io import RUN_METADATA, RunWriter
from drivelog.train.base.checkpoints import CONSUMED_DIR

CONSUMED_METADATA = "drivelog.consumed"
FORMAT = "drivelog.consumed"
FORMAT_VERSION = 1
SOURCE_RUN = "source_run"
BATCH = "batch"


def consumed_path(home: Home, train_run: str, start_iteration: int = 0) -> Path:
    """``<home>/consumed/<train_run>.mcap``, or ``<train_run>-i<k>.mcap`` for a session resumed at k > 0."""
    suffix = f"-i{start_iteration:04d}" if start_iteration else ""
    return home.root / CONSUMED_DIR / f"{train_run}{suffix}.mcap"


@dataclass(frozen=True, slots=True)
class BatchMark:
    """Where a batch ended in the stream: its iteration (0-based), transitions and (run, episode) list."""

    iteration: int
    env_steps: int
    episodes: list[tuple[str, int]]

    def to_json(self) -> str:
        return json.dumps({"iteration": self.iteration, "env_steps": self.env_steps,
                           "episodes": [list(e) for e in self.episodes]}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> BatchMark:
        data = json.loads(text)
        return cls(int(data["iteration"]), int(data["env_steps"]), [(str(r), int(e)) for r, e in data["episodes"]])


class ConsumedWriter(Closing):
    """Writes a consumed stream (module docstring). A context manager; :meth:`batch` flushes to disk."""

    def __init__(self, path: Path, *, train_run: str, info: dict[str, Any]) -> None:
        self.path = path
        self._writer = RunWriter(path, overwrite=True)  # a new run's is refused by the trainer first
        self._writer.open()
        try:
            header = {"format": FORMAT, "format_version": FORMAT_VERSION, "train_run": train_run, **info}
            self._writer.add_metadata(RUN_METADATA, {
                "run_id": f"{train_run}-consumed", "kind": "consumed", "created_at_ns": time.time_ns(),
                "host": socket.gethostname(), **header})
            self._writer.add_metadata(CONSUMED_METADATA, header)
        except BaseException:
            self._writer.close()
            raise
        self._ticks = 0
        self._run = ""

    @property
    def ticks(self) -> int:
        """Ego ticks written."""
        return self._ticks

    def ego(self, run_id: str, ego: codec.Ego, payload: bytes, receipt_ns: int) -> None:
        """Append one consumed tick (``payload`` as received), preceded by a ``source_run`` mark on a switch."""
        self._ticks += 1
        log_time = self._ticks * TICK_NS
        if run_id != self._run:
            self._run = run_id
            mark = codec.Event(ego.episode, ego.step, ego.sim_time_ns, SOURCE_RUN, other_id=run_id)
            self._writer.write(Channel.EVENTS, log_time - 1, codec.encode(mark), receipt_ns)
        self._writer.write(Channel.EGO, log_time, payload, receipt_ns)

    def batch(self, mark: BatchMark) -> None:
        """Mark the end of a batch after the tick that completed it, and hand everything to the OS."""
        event = codec.Event(0, 0, 0, BATCH, detail_json=mark.to_json())
        self._writer.write(Channel.EVENTS, self._ticks * TICK_NS + 1, codec.encode(event))
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


@dataclass(frozen=True, slots=True)
class StreamTick:
    """One ego record of a stream and the run it belongs to."""

    run_id: str
    ego: codec.Ego


def read_stream(records: Iterable[ReplayRecord], default_run: str) -> Iterator[StreamTick | BatchMark]:
    """``(run id, ego)`` ticks and batch marks from a replay of a consumed stream or of an ordinary run
    (``ego`` and ``events`` channels, in file order); ticks before any ``source_run`` mark belong to
    ``default_run`` (an ordinary run's own id). Other events are skipped."""
    run = default_run
    for rec in records:
        if rec.channel is Channel.EGO:
            ego = rec.record
            assert isinstance(ego, codec.Ego)
            yield StreamTick(run, ego)
        elif rec.channel is Channel.EVENTS:
            event = rec.record
            assert isinstance(event, codec.Event)
            if event.kind == SOURCE_RUN:
                run = event.other_id
            elif event.kind == BATCH:
                yield BatchMark.from_json(event.detail_json)


def is_consumed(info: dict[str, Any]) -> bool:
    """True when a file's ``drivelog.run`` metadata says it is a consumed stream."""
    return info.get("format") == FORMAT
