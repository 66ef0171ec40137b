"""The replay front: open a run or file as an iterator of typed records, paced or as fast as possible."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from drivelog.closing import Closing
from drivelog.replay.pacer import Pacer, PacerConfig, PaceStats
from drivelog.replay.source import ReplayRecord, RunSource, Selection, iter_records, resolve_run, selection_of
from drivelog.store import codec
from drivelog.store.channels import Channel
from drivelog.store.home import Home


class Replay(Closing):
    """A run opened for replay. Iterate it for :class:`ReplayRecord` in recorded order (released at their
    deadlines when a rate is set); :meth:`records` gives just the typed records. A context manager.

    ``stats`` (achieved rate, jitter) describes the latest iteration once it ended or was closed.
    """

    def __init__(self, source: RunSource, pacer: Pacer) -> None:
        self.source = source
        self.pacer = pacer

    @property
    def run_id(self) -> str:
        return self.source.run_id

    @property
    def info(self) -> dict[str, Any]:
        """The run's ``drivelog.run`` metadata (id and provenance)."""
        return self.source.info

    @property
    def selection(self) -> Selection:
        return self.source.selection

    @property
    def stats(self) -> PaceStats:
        return self.pacer.stats

    def __iter__(self) -> Iterator[ReplayRecord]:
        return self.pacer.pace(self.source)

    def records(self) -> Iterator[codec.Record]:
        """The typed records (``Ego``, ``Actors``, ``Tls``, ``Event``) in recorded order, paced like iteration."""
        return iter_records(self)

    def close(self) -> None:
        self.source.close()


def open_replay(run: str | Path, *, home: Home | Path | None = None,
                channels: Sequence[Channel | str] | None = None, episodes: Sequence[int] | None = None,
                start_s: float | None = None, end_s: float | None = None, loop: int = 1,
                rate: float | None = None, selection: Selection | None = None) -> Replay:
    """Open ``run`` (a run id in ``home``, or the path of an MCAP file) for replay.

    ``channels`` (default all), ``episodes`` (default all), ``start_s``/``end_s`` (seconds of sim time after
    the run start; end exclusive) and ``loop`` (passes) select what to replay, or pass a ready ``selection``.
    ``rate``: 1.0 = real time (20 Hz ticks), 2.0 = twice as fast, None = as fast as possible (default).
    Raises ``NotFoundError`` (unknown run, file or episode), ``FormatError``/``TruncatedError`` (not a finished
    drivelog MCAP file), ``ConfigError``/``UsageError`` (bad options, empty selection).

    >>> with open_replay("urban-idm-s7-...", home=Path("drivelog-data"), channels=["ego"]) as replay:
    ...     for ego in replay.records():
    ...         ...
    """
    chosen = selection or selection_of(channels=channels, episodes=episodes, start_s=start_s, end_s=end_s,
                                       loop=loop)
    pacer = Pacer(PacerConfig(rate=rate))
    root = Home(Path(home)) if isinstance(home, (str, Path)) else home
    return Replay(RunSource(resolve_run(run, root), chosen), pacer)
