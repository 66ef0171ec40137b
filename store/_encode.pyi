"""Stub of ``drivelog.store._encode`` (store/_encode.cpp): a record's protobuf payload in one call."""

def encode(record: object, spec: tuple[tuple[str, int, int], ...], /) -> bytes:
    """The payload bytes of ``record``, its attributes read in ``spec`` order (attribute name, field number,
    wire kind); TypeError/ValueError/OverflowError for a value it does not encode."""
