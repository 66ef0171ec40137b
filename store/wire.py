"""The protobuf wire format, read by hand where the indexer needs speed (see ``docs/telemetry.md``).

Small helpers shared by the column decoders: varints, the message header (fields 1–3: ``episode``,
``step``, ``sim_time_ns``), a cache of the last header, and the generated message classes of
:mod:`~drivelog.store.codec` (which keeps protobuf to itself).
"""

from __future__ import annotations

import struct
from typing import Any

from drivelog.store import codec
from drivelog.store.channels import Channel

FLOAT = struct.Struct("<f").unpack_from
_HEADER_FIELDS = 3  # episode, step, sim_time_ns are field numbers 1..3 of every message
_HEADER_TAGS = frozenset((0x08, 0x10, 0x18))


varint = codec.read_varint
"""The varint at ``pos`` and the position after it (the codec's reader)."""


def header(data: bytes) -> tuple[int, int, int, int]:
    """(episode, step, sim_time_ns, position after them) from the leading varint fields 1..3.

    Our encoder writes them first, in order, each omitted when 0; episode and step take one or two bytes.
    That layout is read inline; any other order of leading header fields goes through the general loop.
    """
    pos, end = 0, len(data)
    episode = step = 0
    if end > 2 and data[0] == 0x08:
        episode, pos = (data[1], 2) if data[1] < 0x80 else varint(data, 1)
    if pos + 2 < end and data[pos] == 0x10:
        step, pos = (data[pos + 1], pos + 2) if data[pos + 1] < 0x80 else varint(data, pos + 1)
    time_ns = 0
    if pos < end and data[pos] == 0x18:
        time_ns, pos = varint(data, pos + 1)
    if pos < end and data[pos] in _HEADER_TAGS:  # another order or a repeated field
        return _header_loop(data)
    return episode, step, time_ns, pos


def _header_loop(data: bytes) -> tuple[int, int, int, int]:
    values = [0, 0, 0]
    pos, end = 0, len(data)
    while pos < end:
        key = data[pos]
        if key & 7 or not 1 <= key >> 3 <= _HEADER_FIELDS:
            break
        values[(key >> 3) - 1], pos = varint(data, pos + 1)
    return values[0], values[1], values[2], pos


class HeaderCache:
    """The last header parsed, by its bytes: the actors and tls messages of a tick share the same header.

    A payload that starts with exactly the cached header bytes, followed by a field that is not a header
    field, has the cached values; anything else is parsed (and cached).
    """

    def __init__(self) -> None:
        self._prefix = b"\xff"  # never a payload's start
        self._values = (0, 0, 0, 0)

    def parse(self, data: bytes) -> tuple[int, int, int, int]:
        """(episode, step, sim_time_ns, position after the header) of ``data``."""
        n = self._values[3]
        if data.startswith(self._prefix) and (len(data) == n or data[n] not in _HEADER_TAGS):
            return self._values
        values = header(data)
        self._prefix, self._values = data[:values[3]], values
        return values


def message_class(channel: Channel) -> Any:
    """The protobuf class :mod:`codec` generated for ``channel``.

    codec keeps protobuf to itself and offers one record per call; a batch decoder needs the C parser without
    the per-field Python wrapping, so we borrow its class here (the one place outside codec that touches it).
    """
    return codec.message_class(channel)


varint_bytes = codec.encode_varint
"""``value`` as a varint (the codec's writer)."""
