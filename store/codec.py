"""The telemetry codec: drivelog records <-> protobuf bytes. The only module that imports protobuf.

The schema is built in code as a ``FileDescriptorProto`` (no protoc step) and registered in every MCAP file as a
serialized ``FileDescriptorSet``, so ``mcap`` tools, Foxglove and ``rerun mcap`` can decode the messages.
Per-tick actor data is packed columns (``repeated float``), so reading a tick into numpy needs no per-vehicle
Python work. Payloads carry ``episode``, ``step`` and ``sim_time_ns`` but not the run id: the container (MCAP
metadata, Kafka key and headers) says which run a message belongs to, and a deterministic simulation gives
byte-identical payloads. See ``docs/telemetry.md`` for the format and its version.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from drivelog.errors import FormatError
from drivelog.store.channels import Channel

FORMAT_VERSION = "1.4"
"""Telemetry format version; bump the minor for added fields, the major for anything else."""
PACKAGE = "drivelog.v1"
ENCODING = "protobuf"

_F = descriptor_pb2.FieldDescriptorProto
_SCALARS = {
    "uint32": _F.TYPE_UINT32, "int32": _F.TYPE_INT32, "uint64": _F.TYPE_UINT64, "int64": _F.TYPE_INT64,
    "double": _F.TYPE_DOUBLE, "float": _F.TYPE_FLOAT, "string": _F.TYPE_STRING, "bool": _F.TYPE_BOOL,
}
# The record dataclasses below are the schema: each field's protobuf type follows from its annotation
# (float: double, str: string, bool: bool, int: int32 unless named in _INT_KINDS, list[float] / np.ndarray:
# repeated float, list[str]: repeated string). Field numbers follow declaration order and never change.
_INT_KINDS = {"episode": "uint32", "step": "uint32", "sim_time_ns": "uint64", "policy_version": "int64"}
_KINDS = {"float": "double", "str": "string", "bool": "bool", "list[float]": "repeated float",
          "np.ndarray": "repeated float", "list[str]": "repeated string"}


def _proto_fields(cls: type) -> list[tuple[str, str]]:
    """(name, protobuf type) of a record dataclass's fields, in declaration order."""
    return [(f.name, _INT_KINDS.get(f.name, "int32") if f.type == "int" else _KINDS[str(f.type)])
            for f in dataclasses.fields(cls)]


# ---------------------------------------------------------------------------------------------- records
@dataclass(slots=True)
class Ego:
    """One tick of ego state. Units in names; +inf means "none" for gaps, TTC and distances.

    ``reward``/``terminated``/``truncated`` describe arriving at this state; ``action``, ``behaviour_logprob``,
    ``value`` and ``policy_version`` describe what the driver chose here (``action`` -1: none, SUMO drove or
    the episode ended).
    """

    episode: int
    step: int
    sim_time_ns: int
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    heading_deg: float = 0.0
    speed_mps: float = 0.0
    accel_mps2: float = 0.0
    jerk_mps3: float = 0.0
    lane_id: str = ""
    lane_index: int = 0
    route_progress: float = 0.0
    distance_m: float = 0.0
    route_remaining_m: float = 0.0
    leader_id: str = ""
    leader_gap_m: float = math.inf
    leader_speed_mps: float = 0.0
    ttc_s: float = math.inf
    tls_state: str = ""
    tls_distance_m: float = math.inf
    speed_limit_mps: float = 0.0
    obs: list[float] = field(default_factory=list)
    action: int = -1
    reward: float = 0.0
    terminated: bool = False
    truncated: bool = False
    behaviour_logprob: float = math.nan
    value: float = math.nan
    policy_version: int = -1
    collision: bool = False
    emergency_brake: bool = False
    red_light: bool = False
    action_held: bool = False
    """True on ticks where a controlling driver made no decision and its last action was held (format 1.1);
    ``behaviour_logprob`` and ``value`` are NaN there. False on decision ticks and wherever SUMO drove."""


@dataclass(slots=True)
class Actors:
    """One tick of the other vehicles, as columns of equal length (float32 arrays, ids as a list)."""

    episode: int
    step: int
    sim_time_ns: int
    id: list[str]
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    angle_deg: np.ndarray
    distance_m: np.ndarray

    def __len__(self) -> int:
        return len(self.id)


@dataclass(slots=True)
class Tls:
    """One tick of traffic lights: SUMO state strings (one char per controlled link) and positions."""

    episode: int
    step: int
    sim_time_ns: int
    id: list[str]
    state: list[str]
    x_m: np.ndarray
    y_m: np.ndarray


@dataclass(slots=True)
class Event:
    """A run or episode event. ``detail_json`` holds kind-specific data (config, metrics) as sorted JSON."""

    episode: int
    step: int
    sim_time_ns: int
    kind: str
    outcome: str = ""
    other_id: str = ""
    detail_json: str = ""


Record = Ego | Actors | Tls | Event
RECORD_TYPES: dict[Channel, type] = {Channel.EGO: Ego, Channel.ACTORS: Actors, Channel.TLS: Tls, Channel.EVENTS: Event}
_FIELDS: dict[Channel, list[tuple[str, str]]] = {ch: _proto_fields(cls) for ch, cls in RECORD_TYPES.items()}
_HEADER = _FIELDS[Channel.EVENTS][:3]  # episode, step, sim_time_ns: every record starts with them
_MESSAGE_NAMES = {Channel.EGO: "Ego", Channel.ACTORS: "Actors", Channel.TLS: "Tls", Channel.EVENTS: "Event"}


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name="drivelog/v1/telemetry.proto", package=PACKAGE, syntax="proto3")
    for channel, fields in _FIELDS.items():
        msg = fdp.message_type.add(name=_MESSAGE_NAMES[channel])
        for number, (name, kind) in enumerate(fields, start=1):
            repeated = kind.startswith("repeated ")
            msg.field.add(
                name=name, number=number, type=_SCALARS[kind.removeprefix("repeated ")],
                label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL,
            )
    return fdp


_FDP = _file_descriptor()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_FDP)
_CLASSES = {
    ch: message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))
    for ch, name in _MESSAGE_NAMES.items()
}


def message_class(channel: Channel) -> type:
    """The protobuf message class of a channel (for decoders that read many messages in bulk)."""
    return _CLASSES[channel]  # type: ignore[no-any-return]


def schema_name(channel: Channel) -> str:
    """Fully qualified protobuf message name of a channel, e.g. ``drivelog.v1.Ego``."""
    return f"{PACKAGE}.{_MESSAGE_NAMES[channel]}"


def schema_data() -> bytes:
    """Serialized ``FileDescriptorSet`` for MCAP schema records (same for every channel)."""
    return descriptor_pb2.FileDescriptorSet(file=[_FDP]).SerializeToString(deterministic=True)


def proto_text() -> str:
    """The schema as ``.proto`` source, for docs."""
    lines = ['syntax = "proto3";', f"package {PACKAGE};", ""]
    for channel, fields in _FIELDS.items():
        lines.append(f"message {_MESSAGE_NAMES[channel]} {{")
        lines += [f"  {kind} {name} = {n};" for n, (name, kind) in enumerate(fields, start=1)]
        lines += ["}", ""]
    return "\n".join(lines)


_COLUMN_FIELDS = {
    ch: [n for n, k in fields if k == "repeated float" and ch is not Channel.EGO]
    for ch, fields in _FIELDS.items()
}
_NAMES = {ch: [n for n, _ in fields] for ch, fields in _FIELDS.items()}
_STRING_COLUMNS = {ch: [n for n, k in fields if k == "repeated string"] for ch, fields in _FIELDS.items()}


def channel_of(record: Record) -> Channel:
    """The channel a record belongs on."""
    return _CHANNEL_OF[type(record)]


_CHANNEL_OF = {v: k for k, v in RECORD_TYPES.items()}


def encode(record: Record) -> bytes:
    """Serialize a record to its protobuf payload (deterministic bytes): with the compiled encoder
    (store/_encode.cpp) when it is built and takes the record's values, else :func:`encode_python`; both give
    the same bytes."""
    if _ENCODER is not None:
        try:
            return _ENCODER.encode(record, _SPECS[_CHANNEL_OF[type(record)]])
        except (TypeError, ValueError, OverflowError):
            pass  # a value it does not take (a numpy integer, say): protobuf's and numpy's conversions decide
    return encode_python(record)


def encode_python(record: Record) -> bytes:
    """:func:`encode` without the compiled encoder: protobuf for ego and event records, numpy for the columnar
    ones."""
    channel = _CHANNEL_OF[type(record)]
    if _COLUMN_FIELDS[channel]:
        return _encode_columnar(channel, record)
    kwargs = {name: getattr(record, name) for name in _NAMES[channel]}
    return _CLASSES[channel](**kwargs).SerializeToString(deterministic=True)


try:
    from drivelog.store import _encode as _ENCODER
except ImportError:  # not built (no C++ compiler at install)
    _ENCODER = None  # type: ignore[assignment]  # typed as the module (store/_encode.pyi), so its call is checked
_WIRE_KINDS = {"uint32": 0, "uint64": 1, "int32": 2, "int64": 3, "double": 4, "bool": 5, "string": 6,
               "repeated float": 7, "repeated string": 8}  # store/_encode.cpp's Kind


def _spec(channel: Channel) -> tuple[tuple[str, int, int], ...]:
    """(attribute, field number, kind) in the order the payload carries them: field-number order for ego and
    events (protobuf's), header, float columns, then string columns for the columnar records
    (:func:`_encode_columnar`'s)."""
    fields = _FIELDS[channel]
    order = [n for n, _ in fields]
    if _COLUMN_FIELDS[channel]:
        order = [n for n, _ in _HEADER] + _COLUMN_FIELDS[channel] + _STRING_COLUMNS[channel]
    kinds, numbers = dict(fields), {name: n for n, (name, _) in enumerate(fields, start=1)}
    return tuple((name, numbers[name], _WIRE_KINDS[kinds[name]]) for name in order)


def decode(channel: Channel, data: bytes) -> Record:
    """Parse a payload of ``channel`` into a record; raises :class:`FormatError` on bad bytes."""
    try:
        msg = _CLASSES[channel].FromString(data)
        columns = _scan_float_columns(channel, data) if _COLUMN_FIELDS[channel] else {}
    except (DecodeError, IndexError, ValueError) as exc:
        raise FormatError(f"{channel.value}: payload is not a valid {schema_name(channel)} message") from exc
    kwargs: dict[str, Any] = {}
    for name in _NAMES[channel]:
        if name in columns:
            kwargs[name] = columns[name]
            continue
        value = getattr(msg, name)
        kwargs[name] = value if isinstance(value, (int, float, str, bool)) else list(value)
    return RECORD_TYPES[channel](**kwargs)


# ------------------------------------------------------------------------ columnar wire-format fast path
# Packed ``repeated float`` on the wire is a tag, a length and the little-endian float32 bytes, so numpy can
# write and read the columns directly. The encoder writes scalars, then float columns, then strings; the
# decoder reads any valid field order but stops as soon as every float column is found, so for our own
# payloads it never walks the per-vehicle strings (those come from the C protobuf parser).
_WIRE_VARINT, _WIRE_I64, _WIRE_LEN, _WIRE_I32 = 0, 1, 2, 5
_NUMBERS = {ch: {name: n for n, (name, _) in enumerate(fields, start=1)} for ch, fields in _FIELDS.items()}
_BY_NUMBER = {ch: {n: name for name, n in nums.items()} for ch, nums in _NUMBERS.items()}
_STRING_CACHE: dict[int, dict[str, bytes]] = {}


def encode_varint(value: int) -> bytes:
    """A non-negative integer as protobuf varint bytes."""
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


_VARINTS = [bytes([v]) if v < 0x80 else bytes([(v & 0x7F) | 0x80, v >> 7]) for v in range(1 << 14)]
_LAST_STRINGS: dict[tuple[Channel, int], tuple[list[str], bytes]] = {}


def _vi(value: int) -> bytes:
    return _VARINTS[value] if value < 16384 else encode_varint(value)


def _strings_blob(channel: Channel, number: int, texts: list[str]) -> bytes:
    """Wire bytes of a repeated string field; reuses the channel's last blob when the list did not change."""
    key = (channel, number)
    last = _LAST_STRINGS.get(key)
    if last is not None and last[0] == texts:
        return last[1]
    cache = _STRING_CACHE.get(number, {})
    blob = b"".join([cache.get(text) or _encoded_string(number, text) for text in texts])
    _LAST_STRINGS[key] = (list(texts), blob)
    return blob


def _encoded_string(number: int, text: str) -> bytes:
    """Wire bytes of one string field; cached, since vehicle and light ids repeat every tick."""
    cache = _STRING_CACHE.setdefault(number, {})
    if len(cache) > 100_000:
        cache.clear()
    raw = text.encode()
    hit = cache[text] = encode_varint(number << 3 | _WIRE_LEN) + encode_varint(len(raw)) + raw
    return hit


_TAGS = {ch: {name: encode_varint(n << 3 | (_WIRE_LEN if kind.startswith("repeated") else _WIRE_VARINT))
              for n, (name, kind) in enumerate(fields, start=1)} for ch, fields in _FIELDS.items()}


_SPECS = {ch: _spec(ch) for ch in RECORD_TYPES}


def _encode_columnar(channel: Channel, record: Record) -> bytes:
    tags = _TAGS[channel]
    parts: list[bytes] = []
    for name, _ in _HEADER:
        value = int(getattr(record, name))
        if value:
            parts += (tags[name], _vi(value) if value < 16384 else encode_varint(value))
    for name in _COLUMN_FIELDS[channel]:
        raw = np.ascontiguousarray(getattr(record, name), dtype="<f4").tobytes()
        if raw:
            parts += (tags[name], _vi(len(raw)), raw)
    for name in _STRING_COLUMNS[channel]:
        parts.append(_strings_blob(channel, _NUMBERS[channel][name], getattr(record, name)))
    return b"".join(parts)


def read_varint(data: bytes, pos: int) -> tuple[int, int]:
    """The varint at ``pos`` of ``data`` and the position after it."""
    result = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7


def _scan_float_columns(channel: Channel, data: bytes) -> dict[str, np.ndarray]:
    wanted = set(_COLUMN_FIELDS[channel])
    by_number = _BY_NUMBER[channel]
    found: dict[str, list[np.ndarray]] = {}
    view = memoryview(data)
    pos, end = 0, len(data)
    while pos < end and len(found) < len(wanted):
        key, pos = read_varint(data, pos)
        wire, name = key & 7, by_number.get(key >> 3)
        if wire == _WIRE_LEN:
            length, pos = read_varint(data, pos)
            if name in wanted:
                found.setdefault(name, []).append(np.frombuffer(view[pos:pos + length], dtype="<f4"))
            pos += length
        elif wire == _WIRE_VARINT:
            _, pos = read_varint(data, pos)
        elif wire in (_WIRE_I64, _WIRE_I32):
            pos += 8 if wire == _WIRE_I64 else 4
        else:
            raise ValueError(f"unsupported wire type {wire}")
    empty = np.zeros(0, dtype=np.float32)
    return {n: (np.concatenate(found[n]) if len(found[n]) > 1 else found[n][0]) if n in found else empty
            for n in wanted}


def field_names(channel: Channel) -> list[str]:
    """Field names of a channel's message, in field-number order."""
    return list(_NAMES[channel])


def field_kinds(channel: Channel) -> list[tuple[str, str]]:
    """(name, protobuf kind) of a channel's message fields, in field-number order (``"double"``, ``"uint32"``,
    ``"repeated float"``, ...)."""
    return list(_FIELDS[channel])


def column_fields(channel: Channel) -> list[str]:
    """Names of a channel's packed numeric column fields."""
    return list(_COLUMN_FIELDS[channel])
