"""Replay sources: a recorded run (by id or MCAP file) as an iterator of :class:`ReplayRecord` in recorded order.

A :class:`Selection` picks channels, episodes, a window of sim time (seconds after the run start) and a number
of passes. Episodes are found once from the (small) ``events`` channel: episode k owns the sim-time interval
from its ``episode_start`` to the next episode's start (time never goes back in a run, so these intervals are
exact), and the selection becomes a list of disjoint time intervals read straight from the file's index —
no payload is decoded to select.

Loops: pass ``i`` (0-based) of ``loop`` is shifted forward by ``i × (span + one tick)``, where ``span`` is the
first pass's last minus first ``log_time_ns``, so replayed time never goes back. The shift is applied to
:attr:`ReplayRecord.log_time_ns`; the recorded time stays in :attr:`ReplayRecord.original_log_time_ns`, and
``payload`` and ``record`` are always the recorded bytes and values (``record.sim_time_ns`` is not shifted).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivelog.closing import Closing
from drivelog.errors import ConfigError, NotFoundError, UsageError
from drivelog.store import codec
from drivelog.store.channels import ALL_CHANNELS, TICK_NS, Channel
from drivelog.store.home import resolve_run as resolve_run  # re-exported: replay resolves runs like doctor
from drivelog.store.mcap_io import RunFile

Interval = tuple[int | None, int | None]
"""A half-open interval of log time in integer nanoseconds, ``[lo, hi)``; None is unbounded."""


@dataclass(slots=True)
class ReplayRecord:
    """One replayed message. Read-only by convention; ``record`` decodes ``payload`` on first use.

    Times are integer nanoseconds. ``log_time_ns`` is the replayed sim time (shifted on loops),
    ``original_log_time_ns`` the recorded one; ``publish_time_ns`` is the recording's wall clock and
    ``sequence`` its write order. ``payload`` is the recorded protobuf bytes, unchanged.
    """

    run_id: str
    channel: Channel
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    payload: bytes
    original_log_time_ns: int
    loop: int = 0
    """Which pass over the selection this record comes from (0-based)."""
    _record: codec.Record | None = field(default=None, repr=False, compare=False)

    @property
    def record(self) -> codec.Record:
        """The typed record (:class:`~drivelog.store.codec.Ego`, ``Actors``, ``Tls`` or ``Event``), decoded once."""
        if self._record is None:
            self._record = codec.decode(self.channel, self.payload)
        return self._record


@dataclass(frozen=True, kw_only=True)
class Selection:
    """What to replay. Records always come in recorded order, whatever order the options list things in."""

    channels: tuple[Channel, ...] = ALL_CHANNELS
    """Channels to replay (default all)."""
    episodes: tuple[int, ...] | None = None
    """Episode indices to replay (default all)."""
    start_s: float | None = None
    """Start of the window, seconds of sim time after the run start, inclusive (default: the start)."""
    end_s: float | None = None
    """End of the window, seconds of sim time after the run start, exclusive (default: the end)."""
    loop: int = 1
    """Passes over the selection (≥ 1); later passes are shifted forward in time."""

    def __post_init__(self) -> None:
        if not self.channels:
            raise ConfigError("no channels selected", flag="--channels")
        for name, value in (("--start", self.start_s), ("--end", self.end_s)):
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a non-negative number of seconds, got {value}", flag=name)
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise ConfigError(f"--end ({self.end_s} s) must be after --start ({self.start_s} s)", flag="--end")
        if self.episodes is not None and (not self.episodes or min(self.episodes) < 0):
            raise ConfigError("episodes must be non-negative indices", flag="--episodes")
        if self.loop < 1:
            raise ConfigError(f"--loop must be at least 1, got {self.loop}", flag="--loop")

    @property
    def window(self) -> Interval:
        """The sim-time window in integer nanoseconds, ``[lo, hi)``."""
        lo = None if self.start_s is None else round(self.start_s * 1e9)
        hi = None if self.end_s is None else round(self.end_s * 1e9)
        return lo, hi


def parse_channels(text: str | None) -> tuple[Channel, ...]:
    """``"ego,actors"`` → channels, in the order given; None or "all" → every channel."""
    if text is None or text.strip() in ("", "all"):
        return ALL_CHANNELS
    try:
        return tuple(dict.fromkeys(Channel.parse(part.strip()) for part in text.split(",") if part.strip()))
    except ValueError as exc:
        raise UsageError(str(exc), flag="--channels") from None


MAX_EPISODE = 998
"""Highest episode index of a run (a run has at most 999 episodes)."""


def parse_episodes(text: str | None) -> tuple[int, ...] | None:
    """``"0,3"`` or ``"0-2,5"`` → episode indices (each in [0, MAX_EPISODE]); None → all."""
    if text is None:
        return None
    found: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",") if p.strip()):
            lo, _, hi = part.partition("-")
            first, last = int(lo), int(hi or lo)
            if not (0 <= first <= MAX_EPISODE and 0 <= last <= MAX_EPISODE):
                raise ValueError(part)
            found += range(first, last + 1)
    except ValueError:
        raise UsageError(f"episodes must look like 0,3 or 0-2 (each in [0, {MAX_EPISODE}]), got {text!r}",
                         flag="--episodes") from None
    if not found:
        raise UsageError(f"no episodes in {text!r}", flag="--episodes")
    return tuple(sorted(set(found)))


def episode_spans(run: RunFile) -> dict[int, Interval]:
    """Episode index → its half-open sim-time interval ``[start, next episode's start)`` in ns."""
    starts: dict[int, int] = {}
    for msg in run.messages([Channel.EVENTS]):
        event = codec.decode(Channel.EVENTS, msg.data)
        if isinstance(event, codec.Event) and event.kind == "episode_start":
            starts.setdefault(event.episode, msg.log_time_ns)
    ordered = sorted(starts.items(), key=lambda kv: kv[1])
    spans: dict[int, Interval] = {}
    for i, (episode, start) in enumerate(ordered):
        lo = None if i == 0 else start  # episode 0 also owns the run_start event before its first tick
        spans[episode] = (lo, ordered[i + 1][1] if i + 1 < len(ordered) else None)
    return spans


def _intersect(a: Interval, b: Interval) -> Interval | None:
    lo = a[0] if b[0] is None else b[0] if a[0] is None else max(a[0], b[0])
    hi = a[1] if b[1] is None else b[1] if a[1] is None else min(a[1], b[1])
    return None if lo is not None and hi is not None and hi <= lo else (lo, hi)


def selection_intervals(selection: Selection, spans: dict[int, Interval]) -> list[Interval]:
    """Disjoint, ordered log-time intervals covering the selection's episodes within its window."""
    if selection.episodes is None:
        return [selection.window]
    missing = sorted(set(selection.episodes) - spans.keys())
    if missing:
        have = f"{min(spans)}–{max(spans)}" if spans else "none"
        raise NotFoundError(f"episode(s) {', '.join(map(str, missing))} not in this run (it has {have})",
                            flag="--episodes")
    merged: list[Interval] = []
    for lo, hi in sorted((spans[e] for e in selection.episodes), key=lambda s: -1 if s[0] is None else s[0]):
        if merged and merged[-1][1] is not None and merged[-1][1] == lo:
            merged[-1] = (merged[-1][0], hi)
        else:
            merged.append((lo, hi))
    return [iv for iv in (_intersect(m, selection.window) for m in merged) if iv is not None]


class RunSource(Closing):
    """An opened run file: yields its selected messages as :class:`ReplayRecord`, unpaced.

    Use as a context manager (it holds the file open). Iterating twice replays twice.
    """

    def __init__(self, path: Path, selection: Selection = Selection()) -> None:
        self.path = Path(path)
        self.selection = selection
        self._run = RunFile(self.path)
        try:
            self.info: dict[str, Any] = self._run.run_info()
            self.run_id: str = str(self.info.get("run_id") or self.path.stem)
            spans = episode_spans(self._run) if selection.episodes is not None else {}
            self.intervals = selection_intervals(selection, spans)
        except BaseException:
            self._run.close()
            raise
        if not self.intervals:
            self._run.close()
            raise UsageError("the selection is empty: the window holds none of the chosen episodes",
                             flag="--start/--end/--episodes")

    def close(self) -> None:
        self._run.close()

    def attachments(self) -> dict[str, bytes]:
        """The file's attachments by name (the SUMO network ``<name>.net.xml``, ``episode-NNNN.rou.xml``)."""
        return self._run.attachments()

    def message_counts(self) -> dict[Channel, int]:
        """Messages per channel in the whole file (not the selection)."""
        return self._run.message_counts()

    def span_ns(self) -> int | None:
        """Sim time the selection covers in one pass (ns), from the file's summary; None when unknown."""
        stats = getattr(self._run.summary, "statistics", None)
        if stats is None or not stats.message_count:
            return None
        first, last = int(stats.message_start_time), int(stats.message_end_time)
        total = 0
        for lo, hi in self.intervals:
            a, b = max(first, lo if lo is not None else first), min(last, (hi - 1) if hi is not None else last)
            total += max(0, b - a)
        return total

    def __iter__(self) -> Iterator[ReplayRecord]:
        return self._passes()

    def _passes(self) -> Iterator[ReplayRecord]:
        # One generator for all passes and intervals: this loop is the replay's per-message cost.
        run_id, channels, messages = self.run_id, self.selection.channels, self._run.messages
        first = last = -1
        for loop in range(self.selection.loop):
            shift = loop * (last - first + TICK_NS) if loop else 0
            rec: ReplayRecord | None = None
            for lo, hi in self.intervals:
                for m in messages(channels, lo, hi):
                    rec = ReplayRecord(run_id, m.channel, m.log_time_ns + shift, m.publish_time_ns, m.sequence,
                                       m.data, m.log_time_ns, loop)
                    if first < 0:
                        first = m.log_time_ns
                    yield rec
            if rec is None:
                names = ",".join(c.value for c in channels)
                raise UsageError(f"the selection is empty: no {names} records in it",
                                 flag="--channels/--start/--end/--episodes")
            if loop == 0:
                last = rec.original_log_time_ns


def iter_records(records: Iterable[ReplayRecord]) -> Iterator[codec.Record]:
    """Just the typed records of a replay (what a trainer consumes)."""
    for rec in records:
        yield rec.record


def selection_of(*, channels: Sequence[Channel | str] | None = None, episodes: Sequence[int] | None = None,
                 start_s: float | None = None, end_s: float | None = None, loop: int = 1) -> Selection:
    """A :class:`Selection` from loose Python values (channel names or :class:`Channel` values)."""
    try:
        chans = ALL_CHANNELS if channels is None else tuple(
            dict.fromkeys(c if isinstance(c, Channel) else Channel.parse(c) for c in channels))
    except ValueError as exc:
        raise UsageError(str(exc), flag="--channels") from None
    eps = None if episodes is None else tuple(sorted({int(e) for e in episodes}))
    return Selection(channels=chans, episodes=eps, start_s=start_s, end_s=end_s, loop=loop)
