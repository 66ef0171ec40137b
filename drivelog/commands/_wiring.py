"""Shared CLI helpers: progress bars, summary lines and the wiring of higher layers into lower ones."""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from drivelog.ingest.sim.drivers import PolicyLoader


def policy_loader() -> PolicyLoader:
    """The ``policy:<checkpoint>`` loader from ``drivelog.train``."""
    from drivelog.train.core.policy_driver import load_policy_driver

    return load_policy_driver


def fmt_ttc(value: float | None) -> str:
    return "inf" if value is None or not math.isfinite(value) else f"{value:.2f} s"


def episode_line(ep: Any) -> str:
    m = ep.metrics
    return (f"episode {ep.episode}: {m.outcome:<9} steps {m.steps:>4}  min TTC {fmt_ttc(m.min_ttc_s):>8}  "
            f"emergency brakes {m.emergency_brakes}  reward {m.reward_sum:.1f}")


class _Bar:
    def __init__(self, bar: Any) -> None:
        self._bar = bar

    def on_tick(self, tick: Any) -> None:
        if self._bar is not None and tick.ego.step % 20 == 0:
            self._bar.set_postfix_str(f"ep {tick.ego.episode} t={tick.ego.step * 0.05:5.1f}s", refresh=False)

    def on_episode(self, ep: Any) -> None:
        if self._bar is not None:
            self._bar.update(1)
            if not self._bar.disable:
                self._bar.write(episode_line(ep), file=sys.stderr)


@contextmanager
def progress(total: int, desc: str, quiet: bool = False) -> Iterator[_Bar]:
    """A tqdm bar on stderr counting episodes (disabled when quiet or not a terminal)."""
    if quiet:
        yield _Bar(None)
        return
    from tqdm import tqdm

    with tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, dynamic_ncols=True,
              disable=None) as bar:
        yield _Bar(bar)
