"""The archiver's durable staging: per run, append-only part files of consumed messages, then one MCAP file.

Layout under ``<home>/archive/`` (shared by every archiver that writes into the same data home)::

    spool/<run_id>/part-<instance>.spool   what one archiver process consumed of the run (append-only)
    spool/<run_id>/end                      a hint: some archiver spooled the run's end record
    spool/<run_id>/info                     a hint: some archiver spooled the run's metadata record
    locks/<run_id>.lock                     flock held while the run's file is assembled
    done/<run_id>.json                      the run's MCAP file is in place (written after the rename)

A part file is a sequence of records ``header | meta JSON | data | crc32`` (little-endian; crc over all before
it). Each archiver instance appends only to its own part files and fsyncs them before it commits offsets, so a
killed archiver loses nothing it committed; a torn last record (killed mid-append) is ignored. Re-consumed
messages are appended again and dropped at assembly. An incomplete run can be removed (expired, or dropped to
keep the spool under its size bound) by any archiver: one still spooling it starts a new part file.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from drivelog.store.channels import ALL_CHANNELS, Channel
from drivelog.store.mcap_io import RUN_METADATA, RunWriter, WriterConfig

MESSAGE, INFO, ATTACHMENT, END = 0, 1, 2, 3
"""Entry kinds: a channel message, the run's metadata, one attachment part, the run's end record."""
ARCHIVE_METADATA = "drivelog.archive"
"""Metadata record the archiver adds to the files it writes (source, group, duplicates dropped)."""
_MAGIC = b"DLS1"
_HEAD = struct.Struct("<4sBBxxQQQIIII")  # magic kind channel seq log_time publish_time episode step meta data
_CRC = struct.Struct("<I")
_NO_CHANNEL = 255
_CHANNEL_CODE = {channel: i for i, channel in enumerate(ALL_CHANNELS)}


@dataclass(frozen=True, slots=True)
class Entry:
    """One spooled item. Times in integer nanoseconds; ``seq`` is the run's MCAP write order (messages)."""

    kind: int
    channel: Channel | None = None
    seq: int = 0
    log_time_ns: int = 0
    publish_time_ns: int = 0
    episode: int = 0
    step: int = 0
    meta: dict[str, Any] = field(default_factory=dict)
    data: bytes = b""

    def encode(self) -> bytes:
        meta = json.dumps(self.meta, sort_keys=True).encode() if self.meta else b""
        code = _CHANNEL_CODE[self.channel] if self.channel is not None else _NO_CHANNEL
        head = _HEAD.pack(_MAGIC, self.kind, code, self.seq, self.log_time_ns, self.publish_time_ns,
                          self.episode, self.step, len(meta), len(self.data))
        body = head + meta + self.data
        return body + _CRC.pack(zlib.crc32(body))


def read_entries(f: BinaryIO) -> Iterator[tuple[Entry, int]]:
    """Entries from the file's position, each with the offset after it; stops at a torn or bad record."""
    while True:
        head = f.read(_HEAD.size)
        if len(head) < _HEAD.size:
            return
        magic, kind, code, seq, log_ns, pub_ns, episode, step, meta_len, data_len = _HEAD.unpack(head)
        rest = f.read(meta_len + data_len + _CRC.size)
        if magic != _MAGIC or len(rest) < meta_len + data_len + _CRC.size:
            return
        body = head + rest[:-_CRC.size]
        if _CRC.unpack(rest[-_CRC.size:])[0] != zlib.crc32(body):
            return
        meta = json.loads(rest[:meta_len]) if meta_len else {}
        channel = ALL_CHANNELS[code] if code != _NO_CHANNEL else None
        yield (Entry(kind, channel, seq, log_ns, pub_ns, episode, step, meta, rest[meta_len:-_CRC.size]),
               f.tell())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class PartWriter:
    """Appends entries to one part file; :meth:`sync` writes them and makes them durable (fsync), or
    :meth:`write_out` writes them and leaves the fsync to the caller (the archiver's fsync thread).

    Entries wait in memory until :meth:`sync` (one batch): if another archiver removed the run meanwhile
    (expired or dropped it), the file is created anew instead of appending to a deleted one.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._buffer: list[bytes] = []
        self._retired: list[BinaryIO] = []
        self._f = self._open()

    def _open(self) -> BinaryIO:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        return open(self.path, "ab")  # noqa: SIM115 - held open across batches, closed by close()

    def append(self, entry: Entry) -> int:
        """Queue one entry for the next :meth:`sync`; returns its size in bytes."""
        data = entry.encode()
        self._buffer.append(data)
        return len(data)

    def sync(self) -> None:
        """Write the queued entries and fsync them."""
        fd = self.write_out()
        if fd is not None:
            os.fsync(fd)

    def write_out(self) -> int | None:
        """Write the queued entries to the file (the OS has them; not yet durable) and return the descriptor
        to fsync, or None when nothing was queued. The descriptor stays valid until :meth:`close`."""
        if not self._buffer:
            return None
        if os.fstat(self._f.fileno()).st_nlink == 0:  # the run's spool was removed under us
            self._retired.append(self._f)  # open until close(): an earlier write_out's fsync may still use it
            self._f = self._open()
        for data in self._buffer:
            self._f.write(data)
        self._f.flush()
        self._buffer.clear()
        return self._f.fileno()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sync()
        self._f.close()
        for f in self._retired:
            f.close()
        self._retired.clear()


@dataclass
class RunIndex:
    """What every part file of one run holds so far, read incrementally (only new bytes on each update)."""

    run_dir: Path
    offsets: dict[str, int] = field(default_factory=dict)
    seqs: set[int] = field(default_factory=set)
    parts: dict[int, set[int]] = field(default_factory=dict)
    part_counts: dict[int, int] = field(default_factory=dict)
    has_info: bool = False
    end: dict[str, int] | None = None

    def update(self) -> None:
        """Read what was appended since the last update (a part file being appended ends at its last whole
        record; one that vanished belongs to a run another archiver has just finished). A part file shorter
        than what was read of it belongs to a run that was dropped and spooled anew: start over."""
        for path in sorted(self.run_dir.glob("part-*.spool")):
            try:
                f = open(path, "rb")  # noqa: SIM115 - closed below; the open itself may race a removal
            except FileNotFoundError:
                continue
            with f:
                if f.seek(0, os.SEEK_END) < self.offsets.get(path.name, 0):
                    self._reset()
                    self.update()
                    return
                f.seek(self.offsets.get(path.name, 0))
                for entry, offset in read_entries(f):
                    self._add(entry)
                    self.offsets[path.name] = offset

    def _reset(self) -> None:
        self.offsets, self.seqs, self.parts, self.part_counts = {}, set(), {}, {}
        self.has_info, self.end = False, None

    def _add(self, entry: Entry) -> None:
        if entry.kind == MESSAGE:
            self.seqs.add(entry.seq)
        elif entry.kind == INFO:
            self.has_info = True
        elif entry.kind == ATTACHMENT:
            index = int(entry.meta["index"])
            self.parts.setdefault(index, set()).add(int(entry.meta["part"]))
            self.part_counts[index] = int(entry.meta["parts"])
        elif entry.kind == END:
            self.end = {"messages": int(entry.meta["messages"]),
                        "attachments": int(entry.meta["attachments"])}

    def missing(self) -> str:
        """What the run still lacks, in words; "" when it is complete."""
        if not self.has_info:
            return "run metadata"
        if self.end is None:
            return f"its end record ({len(self.seqs)} messages so far)"
        n = self.end["messages"]
        have = sum(1 for s in self.seqs if 1 <= s <= n)
        if have < n:
            return f"{n - have} of {n} messages"
        for index in range(self.end["attachments"]):
            if len(self.parts.get(index, ())) < self.part_counts.get(index, 1):
                return f"attachment {index}"
        return ""


@dataclass(frozen=True)
class Assembled:
    """A run's finished file: messages written, duplicates dropped, attachments, and messages dropped for a seq
    past the count the run's end record gives (forged or stray: the recorder wrote seqs 1..N)."""

    path: Path
    messages: int
    duplicates: int
    attachments: int
    past_end: int = 0


def _dedup_key(entry: Entry) -> tuple[object, ...]:
    # A tick channel has one message per (episode, step); events can share a step, so their seq joins the key.
    if entry.channel is Channel.EVENTS:
        return (entry.channel, entry.episode, entry.step, entry.seq)
    return (entry.channel, entry.episode, entry.step)


def assemble(run_dir: Path, out: Path, writer: WriterConfig, archive_meta: dict[str, Any]) -> Assembled:
    """Write the run's MCAP file from every part file of ``run_dir``: metadata, attachments in place,
    messages in seq order, deduplicated on (channel, episode, step), none past the end record's count.
    Atomic: tmp file, fsync, rename."""
    info: dict[str, Any] | None = None
    end: int | None = None
    attachments: dict[int, list[Entry]] = {}
    messages: list[Entry] = []
    for path in sorted(run_dir.glob("part-*.spool")):
        with open(path, "rb") as f:
            for entry, _offset in read_entries(f):
                if entry.kind == MESSAGE:
                    messages.append(entry)
                elif entry.kind == INFO and info is None:
                    info = json.loads(entry.data)
                elif entry.kind == ATTACHMENT:
                    attachments.setdefault(int(entry.meta["index"]), []).append(entry)
                elif entry.kind == END:
                    end = int(entry.meta["messages"])
    messages.sort(key=lambda e: e.seq)
    past_end = 0 if end is None else sum(e.seq > end for e in messages)
    if past_end:
        messages = messages[:len(messages) - past_end]  # sorted by seq: the ones past the end are last
    by_after: dict[int, list[tuple[int, bytes, Entry]]] = {}
    kept = 0
    for index, chunks in sorted(attachments.items()):
        unique = {int(c.meta["part"]): c for c in chunks}
        if sorted(unique) != list(range(int(chunks[0].meta["parts"]))):
            continue  # a part is missing: only in a run finalised incomplete (expired)
        first = unique[0]
        data = b"".join(unique[p].data for p in sorted(unique))
        by_after.setdefault(int(first.meta["after_seq"]), []).append((index, data, first))
        kept += 1
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    seen_keys: set[tuple[object, ...]] = set()
    seen_seqs: set[int] = set()
    written = 0
    with RunWriter(tmp, writer, overwrite=True) as w:  # our own temporary name (a stale one is replaced)
        w.add_metadata(RUN_METADATA, info or {})
        _attach(w, by_after.pop(0, []))
        for entry in messages:
            key = _dedup_key(entry)
            if entry.seq in seen_seqs or key in seen_keys:
                continue
            seen_seqs.add(entry.seq)
            seen_keys.add(key)
            assert entry.channel is not None
            w.write(entry.channel, entry.log_time_ns, entry.data, entry.publish_time_ns)
            written += 1
            _attach(w, by_after.pop(entry.seq, []))
        for rest in by_after.values():
            _attach(w, rest)
        w.add_metadata(ARCHIVE_METADATA, {**archive_meta, "duplicates_dropped": len(messages) - written,
                                          **({"past_end_dropped": past_end} if past_end else {})})
    os.replace(tmp, out)
    _fsync_dir(out.parent)
    return Assembled(out, written, len(messages) - written, kept, past_end)


def _attach(w: RunWriter, items: list[tuple[int, bytes, Entry]]) -> None:
    for _index, data, first in sorted(items, key=lambda item: item[0]):
        w.add_attachment(str(first.meta["name"]), data, str(first.meta["media_type"]),
                         int(first.meta["log_time_ns"]))


@dataclass(frozen=True)
class SpooledRun:
    """One incomplete run in the spool: its size, when anything was last spooled for it (Unix seconds), and
    whether its metadata (``info``), end records and any channel messages (``data``) have arrived."""

    run_id: str
    size_bytes: int
    last_write_s: float
    has_info: bool
    ended: bool
    has_data: bool = False

    def idle_s(self, now_s: float | None = None) -> float:
        return max(0.0, (time.time() if now_s is None else now_s) - self.last_write_s)


class Spool:
    """The shared staging area ``<home>/archive``: part files, end hints, assembly locks, done markers."""

    def __init__(self, root: Path, instance: str) -> None:
        self.root, self.instance = root, instance
        for sub in ("spool", "locks", "done"):
            (root / sub).mkdir(parents=True, exist_ok=True)

    def run_dir(self, run_id: str) -> Path:
        return self.root / "spool" / run_id

    def part_writer(self, run_id: str) -> PartWriter:
        return PartWriter(self.run_dir(run_id) / f"part-{self.instance}.spool")

    def _mark(self, run_id: str, name: str) -> None:
        run_dir = self.run_dir(run_id)
        run_dir.mkdir(parents=True, exist_ok=True)  # gone if another archiver finished the run meanwhile
        (run_dir / name).touch()

    def mark_ended(self, run_id: str) -> None:
        self._mark(run_id, "end")

    def ended(self, run_id: str) -> bool:
        return (self.run_dir(run_id) / "end").exists()

    def mark_data(self, run_id: str) -> None:
        """The run has channel messages spooled (telemetry, not only metadata or attachments)."""
        self._mark(run_id, "data")

    def mark_info(self, run_id: str) -> None:
        self._mark(run_id, "info")

    def runs(self) -> list[SpooledRun]:
        """Every pending run with its size and last write, sorted by run id (one stat per file)."""
        out = []
        for run_id in self.pending_runs():
            size, last = 0, 0.0
            try:
                for path in [self.run_dir(run_id), *self.run_dir(run_id).iterdir()]:
                    stat = path.stat()
                    size += stat.st_size if path.is_file() else 0
                    last = max(last, stat.st_mtime)
            except FileNotFoundError:  # finished or dropped by another archiver meanwhile
                continue
            out.append(SpooledRun(run_id, size, last, (self.run_dir(run_id) / "info").exists(),
                                  self.ended(run_id), (self.run_dir(run_id) / "data").exists()))
        return out

    def drop(self, run_id: str) -> bool:
        """Remove an incomplete run's spool; False when another archiver is assembling it right now."""
        with self.locked(run_id) as mine:
            if mine:
                shutil.rmtree(self.run_dir(run_id), ignore_errors=True)
            return mine

    def done_marker(self, run_id: str) -> Path:
        return self.root / "done" / f"{run_id}.json"

    def is_done(self, run_id: str) -> bool:
        return self.done_marker(run_id).exists()

    def pending_runs(self) -> list[str]:
        """Runs with spooled data and no done marker, sorted."""
        runs = (p.name for p in (self.root / "spool").iterdir() if p.is_dir())
        return sorted(run_id for run_id in runs if not self.is_done(run_id))

    def finish(self, run_id: str, summary: dict[str, Any]) -> None:
        """Mark the run done (its file is in place) and remove its spool."""
        marker = self.done_marker(run_id)
        tmp = marker.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(summary, sort_keys=True) + "\n")
        os.replace(tmp, marker)
        shutil.rmtree(self.run_dir(run_id), ignore_errors=True)

    @contextlib.contextmanager
    def locked(self, run_id: str) -> Iterator[bool]:
        """Try to take the run's assembly lock without waiting; yields whether this process holds it."""
        with open(self.root / "locks" / f"{run_id}.lock", "a") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                yield False
                return
            try:
                yield True
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)
