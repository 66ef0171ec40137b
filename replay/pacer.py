"""The pacer: releases replayed records at absolute deadlines computed from their sim time.

Record k is due at ``t0 + (log_time_k − log_time_0) / rate`` on the monotonic clock, where ``t0`` is when the
first record was released. Deadlines are absolute, so a late record (a slow sink, a busy CPU) never delays
the ones after it and no drift accumulates. The pacer sleeps until ``spin_ns`` before a deadline and then
spins on the clock for sub-millisecond accuracy. Records sharing a log time (a tick's ego, actors, tls and
events) share one deadline; lateness is measured once per deadline, when the pacer wakes for it, so it is the
scheduling jitter and not the sink's cost.
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from drivelog.errors import ConfigError, UsageError
from drivelog.replay.source import ReplayRecord

MAX_RATE = "max"


def parse_rate(text: str | float | None) -> float | None:
    """``"1.0"`` → 1.0; ``"max"`` or None → None (unpaced). Raises :class:`ConfigError` naming ``--rate``."""
    if text is None or (isinstance(text, str) and text.strip().lower() == MAX_RATE):
        return None
    try:
        rate = float(text)
    except ValueError:
        raise UsageError(f"--rate must be a number > 0 or 'max', got {text!r}", flag="--rate") from None
    if not (math.isfinite(rate) and rate > 0):
        raise ConfigError(f"--rate must be a number > 0 or 'max', got {text}", flag="--rate")
    return rate


@dataclass(frozen=True, kw_only=True)
class PacerConfig:
    """How fast to replay."""

    rate: float | None = 1.0
    """Speed-up over real time: 1.0 = 20 Hz ticks, 2.0 = twice as fast; None = as fast as possible (max)."""
    spin_ns: int = 2_000_000
    """Stop sleeping this long before a deadline and spin on the clock (integer ns; 0 = sleep only)."""

    def __post_init__(self) -> None:
        if self.rate is not None and not (math.isfinite(self.rate) and self.rate > 0):
            raise ConfigError(f"--rate must be a number > 0 or 'max', got {self.rate}", flag="--rate")
        if self.spin_ns < 0:
            raise ConfigError("spin_ns must be non-negative")


@dataclass(frozen=True)
class PaceStats:
    """What a (possibly partial) paced replay achieved. Times in integer nanoseconds."""

    records: int
    """Records released."""
    deadlines: int
    """Distinct log times released (one per tick, events share their tick's)."""
    replayed_ns: int
    """Sim time covered: last minus first released log time."""
    wall_ns: int
    """Wall time from the first to the last release."""
    rate: float | None
    """The rate asked for (None = max)."""
    lateness_ns: np.ndarray
    """Per deadline, how late the pacer woke (int64 ns, ≥ 0); empty when unpaced."""

    @property
    def achieved_rate(self) -> float:
        """Replayed sim time over wall time (1.0 = real time); inf for a single instant."""
        return self.replayed_ns / self.wall_ns if self.wall_ns else math.inf

    def jitter_ms(self, q: float) -> float | None:
        """Lateness quantile ``q`` (0–100) in milliseconds; None when unpaced."""
        if not len(self.lateness_ns):
            return None
        return float(np.percentile(self.lateness_ns, q)) / 1e6

    @property
    def jitter_max_ms(self) -> float | None:
        return float(self.lateness_ns.max()) / 1e6 if len(self.lateness_ns) else None

    def summary(self) -> str:
        """One line for the end of a replay."""
        head = (f"{self.records} records, {self.deadlines} ticks: {self.replayed_ns / 1e9:.2f} s of sim time "
                f"in {self.wall_ns / 1e9:.2f} s, achieved rate {self.achieved_rate:.2f}x")
        if self.rate is None:
            return head + " (unpaced)"
        return (head + f" (asked {self.rate:g}x); jitter p50 {self.jitter_ms(50):.3f} ms, "
                f"p99 {self.jitter_ms(99):.3f} ms, max {self.jitter_max_ms:.3f} ms")


class Pacer:
    """Paces an iterable of :class:`ReplayRecord` (ordered by ``log_time_ns``). ``stats`` after (or during) it.

    ``clock`` (monotonic integer ns) and ``sleep`` (seconds) are swappable for tests.
    """

    def __init__(self, config: PacerConfig = PacerConfig(), *, clock: Callable[[], int] = time.perf_counter_ns,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.config = config
        self._clock, self._sleep = clock, sleep
        self._stats: PaceStats | None = None

    @property
    def stats(self) -> PaceStats:
        """Stats of the latest :meth:`pace` (updated when it finishes or is closed)."""
        if self._stats is None:
            return PaceStats(0, 0, 0, 0, self.config.rate, np.zeros(0, np.int64))
        return self._stats

    def pace(self, records: Iterable[ReplayRecord]) -> Iterator[ReplayRecord]:
        """Yield each record at its deadline (at once when the rate is max), in the order given."""
        clock, rate = self._clock, self.config.rate
        lateness = array("q")
        count = deadlines = 0
        t0 = sim0 = sim_last = released = -1
        current: int | None = None
        try:
            for rec in records:
                when = rec.log_time_ns
                if when != current:
                    current = when
                    if sim0 < 0:
                        sim0, t0 = when, clock()
                    elif rate is not None:
                        lateness.append(self._wait(t0 + round((when - sim0) / rate)))
                    deadlines += 1
                    sim_last, released = when, clock()
                count += 1
                yield rec
        finally:
            wall = released - t0 if t0 >= 0 else 0
            self._stats = PaceStats(count, deadlines, max(0, sim_last - sim0) if sim0 >= 0 else 0, wall, rate,
                                    np.frombuffer(lateness, dtype=np.int64).copy())

    def _wait(self, deadline_ns: int) -> int:
        """Sleep, then spin, until ``deadline_ns``; returns how late we woke (ns, ≥ 0)."""
        clock = self._clock
        ahead = deadline_ns - clock() - self.config.spin_ns
        if ahead > 0:
            self._sleep(ahead / 1e9)
        now = clock()
        while now < deadline_ns:
            now = clock()
        return now - deadline_ns
