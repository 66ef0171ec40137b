"""A consumed Kafka message read against drivelog's contract (``docs/kafka.md``): a channel message or a
runmeta message becomes a spool :class:`~drivelog.ingest.kafka.spool.Entry` of its run, or :class:`Skip` says
which rule it breaks (the archiver counts skips by reason; the Kafka training source uses the same check).
"""

from __future__ import annotations

import json

from drivelog.errors import FormatError
from drivelog.ingest.kafka import sink as contract
from drivelog.ingest.kafka.consumer import Received
from drivelog.ingest.kafka.spool import ATTACHMENT, END, INFO, MESSAGE, Entry
from drivelog.store import codec
from drivelog.store.channels import Channel

_FORMAT_MAJOR = codec.FORMAT_VERSION.split(".")[0]


class Skip(Exception):
    """A message that breaks the contract; the argument is the reason (a count key)."""


def _int(headers: dict[str, bytes], name: str) -> int:
    try:
        return int(headers[name])
    except (KeyError, ValueError):
        raise Skip("bad headers") from None


def _text(headers: dict[str, bytes], name: str) -> str:
    try:
        return headers[name].decode()
    except (KeyError, UnicodeDecodeError):
        raise Skip("bad headers") from None


def parse_channel_message(channel: Channel, msg: Received) -> tuple[str, Entry]:
    """(run id, spool entry) of a channel message; raises :class:`Skip` naming what is wrong."""
    h = msg.headers
    missing = [name for name in contract.CHANNEL_HEADERS if name not in h]
    if missing:
        raise Skip("missing headers")
    if h[contract.H_ENCODING] != codec.ENCODING.encode():
        raise Skip("wrong encoding")
    if _text(h, contract.H_SCHEMA) != codec.schema_name(channel):
        raise Skip("wrong schema")
    if _text(h, contract.H_FORMAT).split(".")[0] != _FORMAT_MAJOR:
        raise Skip("unsupported format version")
    run_id = _text(h, contract.H_RUN)
    if not contract.RUN_ID_PATTERN.match(run_id):
        raise Skip("bad run id")
    entry = Entry(MESSAGE, channel, _int(h, contract.H_SEQ), _int(h, contract.H_SIM_TIME),
                  _int(h, contract.H_WALL_TIME), _int(h, contract.H_EPISODE), _int(h, contract.H_STEP),
                  data=msg.value)
    try:
        record = codec.decode(channel, msg.value)
    except FormatError:
        raise Skip("undecodable payload") from None
    if (record.episode, record.step, record.sim_time_ns) != (entry.episode, entry.step, entry.log_time_ns):
        raise Skip("headers disagree with payload")
    if entry.seq < 1:
        raise Skip("bad headers")
    return run_id, entry


def parse_meta_message(msg: Received) -> tuple[str, Entry]:
    """(run id, spool entry) of a runmeta message; raises :class:`Skip`."""
    h = msg.headers
    run_id = _text(h, contract.H_RUN) if contract.H_RUN in h else ""
    if not contract.RUN_ID_PATTERN.match(run_id) or contract.H_META not in h:
        raise Skip("missing headers" if not run_id else "bad run id")
    kind = _text(h, contract.H_META)
    if kind == contract.META_ATTACHMENT:
        meta = {"name": _text(h, contract.H_NAME), "media_type": _text(h, contract.H_MEDIA),
                **{k: _int(h, k) for k in (contract.H_LOG_TIME, contract.H_INDEX, contract.H_PART,
                                           contract.H_PARTS, contract.H_AFTER)}}
        return run_id, Entry(ATTACHMENT, meta=meta, data=msg.value)
    try:
        body = json.loads(msg.value)
    except ValueError:
        raise Skip("bad run metadata") from None
    if kind == contract.META_INFO and isinstance(body, dict):
        return run_id, Entry(INFO, data=msg.value)
    if kind == contract.META_END and isinstance(body, dict):
        try:
            counts = {"messages": int(body["messages"]), "attachments": int(body["attachments"])}
        except (KeyError, TypeError, ValueError):
            raise Skip("bad run metadata") from None
        return run_id, Entry(END, meta=counts)
    raise Skip("bad run metadata")
