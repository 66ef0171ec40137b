"""What leaves the archiver's spool without completing: incomplete runs that expired, and runs dropped to
keep the spool under its size bound.

A drivelog recorder that dies mid-run leaves a run that never completes; a foreign producer can write
messages that look like drivelog's for run ids that never end. Both would stay in ``<home>/archive/spool``
forever. :func:`expire_incomplete` takes runs idle for a given age out (finalising into a file what is worth
keeping), :func:`enforce_spool_bound` caps the spool's size (junk first). Both work on the spool alone, so
``drivelog archive --list-incomplete`` uses them without a cluster.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from typing import Any

from drivelog.ingest.kafka.spool import RunIndex, Spool, SpooledRun, assemble
from drivelog.store.home import Home
from drivelog.store.mcap_io import WriterConfig

DEFAULT_SPOOL_MAX_BYTES = 4 << 30
"""The spool's default size bound: 4 GiB (``--spool-max``)."""


@dataclass(frozen=True)
class ExpiredRun:
    """An incomplete run taken out of the spool: ``finalised`` (written to ``path``, marked incomplete) or
    ``dropped``; ``reason`` says why (idle too long, spool over its bound), ``missing`` what it lacked."""

    run_id: str
    action: str
    reason: str
    size_bytes: int
    missing: str
    path: str = ""
    messages: int = 0



def format_size(n_bytes: float) -> str:
    """``512 B``, ``3.2 MiB``, ``4.0 GiB``."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n_bytes < 1024 or unit == "GiB":
            return f"{n_bytes:.0f} {unit}" if unit == "B" else f"{n_bytes:.1f} {unit}"
        n_bytes /= 1024
    raise AssertionError("unreachable")


def format_age(seconds: float) -> str:
    """``45 s``, ``12 min``, ``3.5 h``, ``2.0 d``."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h" if seconds < 172800 else f"{seconds / 86400:.1f} d"


def expire_incomplete(home: Home, spool: Spool, *, older_than_s: float, writer: WriterConfig,
                      archive_meta: dict[str, Any], now_s: float | None = None) -> list[ExpiredRun]:
    """Take the incomplete runs nothing was spooled for in ``older_than_s`` seconds out of the spool.

    A run with its metadata and at least one message is **finalised**: what arrived is written to
    ``runs/<run_id>.mcap`` like a complete run (seq order, deduplicated), its ``drivelog.archive`` metadata
    saying what is missing (``incomplete``), and marked done, so later pieces count as already archived.
    Any other run (junk, or one whose file is already in ``runs/``) is **dropped**. Runs that are complete
    are left to the archiver's assembly; runs another archiver is assembling are skipped.
    """
    now = time.time() if now_s is None else now_s
    out = []
    for run in spool.runs():
        idle_s = run.idle_s(now)
        if idle_s >= older_than_s:
            done = _expire(home, spool, run, f"nothing spooled for {format_age(idle_s)}", writer, archive_meta)
            if done is not None:
                out.append(done)
    return out


def _expire(home: Home, spool: Spool, run: SpooledRun, reason: str, writer: WriterConfig,
            archive_meta: dict[str, Any]) -> ExpiredRun | None:
    with spool.locked(run.run_id) as mine:
        if not mine or spool.is_done(run.run_id):
            return None
        index = RunIndex(spool.run_dir(run.run_id))
        index.update()
        missing = index.missing()
        if not missing:
            return None
        out = home.run_file(run.run_id)
        if not (index.has_info and index.seqs) or out.exists():
            shutil.rmtree(spool.run_dir(run.run_id), ignore_errors=True)
            return ExpiredRun(run.run_id, "dropped", reason, run.size_bytes, missing)
        done = assemble(spool.run_dir(run.run_id), out, writer, {**archive_meta, "incomplete": missing})
        spool.finish(run.run_id, {"path": str(done.path), "messages": done.messages, "incomplete": missing,
                                  "duplicates": done.duplicates, "attachments": done.attachments})
    return ExpiredRun(run.run_id, "finalised", reason, run.size_bytes, missing, str(done.path), done.messages)


def enforce_spool_bound(spool: Spool, max_bytes: int) -> tuple[int, list[ExpiredRun]]:
    """If the spool holds more than ``max_bytes``, drop incomplete runs until it holds at most 90% of it:
    runs without run metadata first, and of those the ones without telemetry (a drivelog producer sends the
    metadata first, but a consumer reads the topics in no fixed order: a real run's messages can be spooled
    before its metadata, behind a flood on the metadata topic), then the runs idle longest. Returns the
    spool's size after and the runs dropped."""
    runs = spool.runs()
    total = sum(run.size_bytes for run in runs)
    if total <= max_bytes:
        return total, []
    dropped = []
    reason = f"the spool held {format_size(total)}, over its bound of {format_size(max_bytes)}"
    for run in sorted(runs, key=lambda r: (r.has_info, r.has_data, r.last_write_s)):
        if total <= 0.9 * max_bytes:
            break
        if spool.drop(run.run_id):
            total -= run.size_bytes
            lacks = "run metadata" if not run.has_info else "messages" if run.ended else "its end record"
            dropped.append(ExpiredRun(run.run_id, "dropped", reason, run.size_bytes, lacks))
    return total, dropped


def describe_expired(runs: list[ExpiredRun], limit: int = 5) -> str:
    """One line for a batch of expired runs: counts, then up to ``limit`` of each kind by name."""
    parts = []
    for action in ("finalised", "dropped"):
        mine = [r for r in runs if r.action == action]
        if mine:
            names = ", ".join(f"{r.run_id} ({format_size(r.size_bytes)}, lacks {r.missing})"
                              + (f" -> {r.path}" if r.path else "") for r in mine[:limit])
            more = f" and {len(mine) - limit} more" if len(mine) > limit else ""
            parts.append(f"{action} {len(mine)}: {names}{more}")
    return "; ".join(parts)
