"""MCAP files of runs: writing (durable, chunked, compressed, indexed), reading, checking and recovering.

The only module that imports ``mcap``. One file per run, a protobuf schema per channel; ``log_time`` is the
record's ``sim_time_ns`` and ``publish_time`` the wall clock, both integer nanoseconds (docs/telemetry.md).
"""

from __future__ import annotations

import enum
import io
import json
import os
import struct
import time
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Message, Metadata, Schema
from mcap.records import Channel as McapChannel
from mcap.stream_reader import StreamReader

from drivelog.closing import Closing
from drivelog.errors import FormatError, NotFoundError, TruncatedError, UsageError
from drivelog.store import codec
from drivelog.store.channels import ALL_CHANNELS, Channel
from drivelog.store.mcap_writer import FastWriter

MAGIC = b"\x89MCAP0\r\n"
PROFILE = "drivelog"
RUN_METADATA = "drivelog.run"
"""Metadata record holding the run id and provenance (JSON values as strings)."""
RECOVERED_METADATA = "drivelog.recovered"


class Compression(enum.StrEnum):
    """MCAP chunk compression (``none``: chunks stored as they are)."""

    ZSTD = "zstd"
    LZ4 = "lz4"
    NONE = "none"


_UNREADABLE = (McapError, ValueError, EOFError, OSError, struct.error, zstandard.ZstdError, OverflowError, KeyError,
               MemoryError)
"""What the ``mcap`` reader raises for a damaged or torn file (seeks past the start, short records, bad
chunks, and, for a damaged length field, sizes it cannot allocate); translated to :class:`FormatError` /
:class:`TruncatedError` here."""


class _DurableFile:
    """Unbuffered file for the MCAP writer: every record the writer emits reaches the OS at once, so a killed
    recorder leaves every finished chunk on disk (the writer keeps the unfinished chunk in memory)."""

    def __init__(self, path: Path, *, overwrite: bool = False) -> None:
        self._raw = io.FileIO(path, "wb" if overwrite else "xb")  # "xb": O_EXCL, never over another run
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            written = self._raw.write(view) or 0
            view = view[written:]
            self._pos += written
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._raw.fileno())

    def close(self) -> None:
        self._raw.close()


@dataclass(frozen=True, kw_only=True)
class WriterConfig:
    """How run files are written."""

    chunk_size: int = 1 << 20
    """Uncompressed chunk size in bytes; a crash loses at most the chunk being filled."""
    compression: Compression = Compression.ZSTD
    """Chunk compression: zstd, lz4 or none (a plain string of one of them is taken)."""

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "compression", Compression(self.compression))
        except ValueError:
            raise UsageError(f"unknown compression {self.compression!r}; use "
                             f"{', '.join(Compression)}", flag="--compression") from None
        if self.chunk_size < 1024:
            raise UsageError("MCAP chunk size must be at least 1024 bytes")  # a WriterConfig field, no flag


class RunWriter:
    """Writes one run's MCAP file. Use as a context manager; :meth:`close` writes the summary and indexes.

    A file that exists at ``path`` is never replaced unless ``overwrite`` (:class:`UsageError` naming
    ``--run-id``): the check and the creation are one ``O_EXCL`` open, so two writers cannot both win."""

    def __init__(self, path: Path, config: WriterConfig = WriterConfig(), *, overwrite: bool = False) -> None:
        self.path = Path(path)
        self._config = config
        self._overwrite = overwrite
        self._file: _DurableFile | None = None
        self._writer: FastWriter | None = None
        self._channel_ids: dict[Channel, int] = {}
        self._sequence = 0
        self.message_count = 0

    def __enter__(self) -> RunWriter:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def open(self) -> None:
        from drivelog.version import __version__

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = _DurableFile(self.path, overwrite=self._overwrite)
        except FileExistsError:
            raise UsageError(f"run {self.path.stem} is already recorded at {self.path}; a recording is never "
                             "replaced: choose another --run-id", flag="--run-id") from None
        except OSError as exc:
            raise UsageError(f"cannot write {self.path}: {exc.strerror}", flag="--home") from exc
        self._writer = FastWriter(self._file, chunk_size=self._config.chunk_size,
                                  compression=self._config.compression)
        self._writer.start(profile=PROFILE, library=f"drivelog {__version__}")
        data = codec.schema_data()
        for channel in ALL_CHANNELS:
            schema_id = self._writer.register_schema(codec.schema_name(channel), codec.ENCODING, data)
            self._channel_ids[channel] = self._writer.register_channel(
                channel.topic, codec.ENCODING, schema_id, {"drivelog.format": codec.FORMAT_VERSION})

    def write(self, channel: Channel, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        """Append one payload. ``log_time_ns`` is the record's ``sim_time_ns``."""
        assert self._writer is not None, "RunWriter used outside its context"
        self._sequence += 1
        self._writer.add_message(self._channel_ids[channel], log_time_ns, data,
                                 publish_time_ns if publish_time_ns is not None else time.time_ns(),
                                 self._sequence)
        self.message_count += 1

    def write_record(self, record: codec.Record, publish_time_ns: int | None = None) -> bytes:
        """Encode and append a record; returns the payload so other sinks can send the same bytes."""
        payload = codec.encode(record)
        self.write(codec.channel_of(record), record.sim_time_ns, payload, publish_time_ns)
        return payload

    def add_metadata(self, name: str, values: dict[str, Any]) -> None:
        """A metadata record; non-string values are stored as JSON and their keys listed under ``_json``,
        so a reader decodes exactly those (a string such as "1.10" stays a string)."""
        assert self._writer is not None
        self._writer.add_metadata(name, encode_metadata(values))

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time_ns: int = 0, create_time_ns: int | None = None) -> None:
        """An attachment; ``create_time_ns`` defaults to now (a recovered one keeps its own)."""
        assert self._writer is not None
        created = create_time_ns if create_time_ns is not None else time.time_ns()
        self._writer.add_attachment(created, log_time_ns, name, media_type, data)

    def add_raw_metadata(self, name: str, values: dict[str, str]) -> None:
        """A metadata record as it was read from another file (string values, stored as they are)."""
        assert self._writer is not None
        self._writer.add_metadata(name, values)

    def copy_message(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int, sequence: int) -> None:
        """Append a message read from another drivelog file on its channel's topic, keeping its publish time and
        sequence number (recovery copies a torn file's messages this way)."""
        assert self._writer is not None, "RunWriter used outside its context"
        self._writer.add_message(self._channel_ids[Channel(topic)], log_time_ns, data, publish_time_ns, sequence)
        self.message_count += 1

    def flush(self) -> None:
        """Finish the chunk in progress and hand it to the OS (call at episode ends)."""
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._writer = None
        if self._file is not None:
            self._file.fsync()
            self._file.close()
            self._file = None


# ------------------------------------------------------------------------------------------------ reading
@dataclass(slots=True)
class RawMessage:
    """One stored message: channel, times in integer nanoseconds, payload bytes."""

    channel: Channel
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


MIN_FILE_BYTES = 2 * len(MAGIC) + 29
"""The smallest file a reader can look into: the leading magic, a footer record (29 bytes) and the trailing
magic. Shorter files that start with the magic are cut off before anything readable."""


def _check_magic(path: Path) -> None:
    """Raise our error for a missing, unreadable, short or foreign file, before the ``mcap`` reader sees it
    (it seeks from the end and fails with a bare ``OSError`` on files under :data:`MIN_FILE_BYTES`)."""
    if not path.exists():
        raise NotFoundError(f"no such file: {path}")
    if path.is_dir():
        raise UsageError(f"{path} is a directory, not an MCAP file")
    try:
        with open(path, "rb") as f:
            head = f.read(MIN_FILE_BYTES)
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror or exc}") from exc
    if head[:len(MAGIC)] != MAGIC:
        raise FormatError(f"{path} is not an MCAP file" + ("" if head else " (it is empty)"))
    if len(head) < MIN_FILE_BYTES:
        raise FormatError(f"{path} is a truncated MCAP file: {len(head)} bytes, too short to hold a header "
                          f"and footer (at least {MIN_FILE_BYTES}); nothing to read or recover")


class RunFile(Closing):
    """A finished run file, read with CRC validation. Raises :class:`TruncatedError` for a crashed recording."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        _check_magic(self.path)
        self._f: BinaryIO = open(self.path, "rb")
        try:
            self._reader = make_reader(self._f, validate_crcs=True)
            self.summary = self._reader.get_summary()
        except _UNREADABLE as exc:
            self._f.close()
            raise TruncatedError(f"{self.path} has no valid summary (crashed recorder?); "
                                 f"run: drivelog doctor --recover {self.path}") from exc
        if self.summary is None:
            self._f.close()
            raise TruncatedError(f"{self.path} has no summary (crashed recorder?); "
                                 f"run: drivelog doctor --recover {self.path}")

    def close(self) -> None:
        self._f.close()

    def metadata(self) -> dict[str, dict[str, str]]:
        try:
            return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        except _UNREADABLE as exc:
            raise FormatError(f"{self.path} is corrupt: its metadata cannot be read ({exc})") from exc

    def run_info(self) -> dict[str, Any]:
        """The run's id and provenance from the ``drivelog.run`` metadata, JSON values decoded."""
        raw = self.metadata().get(RUN_METADATA)
        if raw is None:
            raise FormatError(f"{self.path} has no {RUN_METADATA} metadata: not a drivelog recording")
        return decode_metadata(raw)

    def attachments(self) -> dict[str, bytes]:
        """Every attachment by name, each checked against its CRC (the ``mcap`` reader skips it)."""
        try:
            found = {a.name: a.data for a in self._reader.iter_attachments()}
            for index in self.summary.attachment_indexes if self.summary else ():
                self._f.seek(index.offset)
                record = self._f.read(index.length)
                stored = int.from_bytes(record[-4:], "little")
                if stored and stored != zlib.crc32(memoryview(record)[9:-4]):
                    raise FormatError(f"{self.path} is corrupt: attachment {index.name!r} does not match its CRC; "
                                      f"run: drivelog doctor {self.path}")
        except _UNREADABLE as exc:
            raise FormatError(f"{self.path} is corrupt: its attachments cannot be read ({exc})") from exc
        return found

    def message_counts(self) -> dict[Channel, int]:
        stats = self.summary.statistics if self.summary else None
        if stats is None or self.summary is None:
            return {}
        topics = {cid: ch.topic for cid, ch in self.summary.channels.items()}
        return {Channel.parse(topics[cid]): n for cid, n in stats.channel_message_counts.items()}

    def messages(self, channels: Iterable[Channel] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[RawMessage]:
        """Messages in log-time order (ties in write order); ``start_ns`` inclusive, ``end_ns`` exclusive."""
        topics = [c.topic for c in channels] if channels is not None else None
        assert self.summary is not None
        by_id = {cid: Channel.parse(ch.topic) for cid, ch in self.summary.channels.items()}
        try:
            for _schema, channel, message in self._reader.iter_messages(
                    topics=topics, starting_at=start_ns, ending_before=end_ns, log_time_order=True):
                yield RawMessage(by_id[channel.id], message.log_time, message.publish_time, message.sequence,
                                 message.data)
        except _UNREADABLE as exc:
            raise FormatError(f"{self.path} is corrupt: {exc}") from exc

    def records(self, channels: Iterable[Channel] | None = None) -> Iterator[tuple[Channel, codec.Record]]:
        for msg in self.messages(channels):
            yield msg.channel, codec.decode(msg.channel, msg.data)


JSON_KEYS = "_json"
"""Metadata key listing (comma-separated) the keys whose values are JSON."""


def encode_metadata(values: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata (string to string) from a dict; non-strings become JSON, listed under ``_json``."""
    out = {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in values.items()
           if k != JSON_KEYS}
    encoded = sorted(k for k, v in values.items() if k != JSON_KEYS and not isinstance(v, str))
    if encoded:
        out[JSON_KEYS] = ",".join(encoded)
    return out


def decode_metadata(raw: dict[str, str]) -> dict[str, Any]:
    """Inverse of :func:`encode_metadata`. Files written before ``_json`` existed: every value that parses as
    JSON is decoded (their writer stored non-strings as JSON and strings as they were)."""
    if JSON_KEYS not in raw:
        return {k: _legacy_json(v) for k, v in raw.items()}
    encoded = set(filter(None, raw[JSON_KEYS].split(",")))
    return {k: json.loads(v) if k in encoded else v for k, v in raw.items() if k != JSON_KEYS}


def _legacy_json(value: str) -> Any:
    try:
        return json.loads(value)
    except ValueError:
        return value


# ----------------------------------------------------------------------------------------------- recovery
@dataclass
class Salvage:
    """What a sequential read of a (possibly truncated) file found."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, McapChannel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    complete: bool = False
    error: str = ""


def salvage(path: Path) -> Salvage:
    """Read every whole record from the start of ``path``, stopping at the first damaged or missing one."""
    from mcap.records import Footer

    _check_magic(path)
    found = Salvage()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    found.schemas[rec.id] = rec
                elif isinstance(rec, McapChannel):
                    found.channels[rec.id] = rec
                elif isinstance(rec, Message):
                    found.messages.append(rec)
                elif isinstance(rec, Metadata):
                    found.metadata.append(rec)
                elif isinstance(rec, Attachment):
                    found.attachments.append(rec)
                elif isinstance(rec, Footer):
                    found.complete = True
        except _UNREADABLE as exc:  # the torn tail of a crashed recording
            found.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return found


def recover(src: Path, dst: Path, config: WriterConfig = WriterConfig()) -> Salvage:
    """Write every whole message of ``src`` into a new, finished file ``dst``."""
    found = salvage(src)
    with RunWriter(dst, config) as out:
        for meta in found.metadata:
            out.add_raw_metadata(meta.name, dict(meta.metadata))
        for att in found.attachments:
            out.add_attachment(att.name, att.data, att.media_type, att.log_time, create_time_ns=att.create_time)
        for msg in found.messages:
            out.copy_message(found.channels[msg.channel_id].topic, msg.log_time, msg.data, msg.publish_time,
                             msg.sequence)
        last = max((m.log_time for m in found.messages), default=0)
        out.add_metadata(RECOVERED_METADATA, {"source": str(src), "messages": len(found.messages),
                                              "last_log_time_ns": last, "reason": found.error or "no footer"})
    return found
