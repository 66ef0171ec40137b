"""Query results as text: every DuckDB type (through Arrow) as a table cell, a CSV field or a JSON value.

DuckDB hands results over as Arrow; Arrow's ``to_pylist`` gives ``Decimal`` (DECIMAL, HUGEINT), ``bytes``
(BLOB, BIT), ``dict`` (STRUCT, MAP), ``list``, ``datetime``/``date``/``time``, ``MonthDayNano`` (INTERVAL),
and raises for values Python's ``datetime`` cannot hold (``TIMESTAMP_NS``, ``'infinity'::TIMESTAMP``). Such
columns are cast to text by Arrow instead, so every value of every type renders in every format:

- JSON: numbers stay numbers (a DECIMAL becomes an int, or a float when that is exact, else a string);
  non-finite floats become null; blobs lowercase hex; times and intervals strings; structs and maps objects.
- CSV: scalars as text (blobs hex, intervals as DuckDB writes them), nested values as JSON.
- table: the same, floats rounded to 4 decimals, timestamps to the second.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from decimal import Decimal
from typing import Any


def _stringy(kind: Any) -> Any:
    """``kind`` with every temporal leaf replaced by string (Arrow casts those to ISO-like text)."""
    import pyarrow as pa

    if pa.types.is_struct(kind):
        return pa.struct([f.with_type(_stringy(f.type)) for f in kind])
    if pa.types.is_map(kind):
        return pa.map_(_stringy(kind.key_type), _stringy(kind.item_type))
    if pa.types.is_fixed_size_list(kind):
        return pa.list_(_stringy(kind.value_type), kind.list_size)
    if pa.types.is_list(kind) or pa.types.is_large_list(kind):
        return pa.list_(_stringy(kind.value_type))
    if pa.types.is_temporal(kind):
        return pa.string()
    return kind


def column_values(column: Any) -> list[Any]:
    """One Arrow column as Python values; maps as dicts; out-of-range temporal values as text."""
    import pyarrow as pa

    try:
        return list(column.to_pylist(maps_as_pydicts="lossy"))
    except (ValueError, OverflowError, pa.ArrowException):
        pass
    try:
        return _as_text(column)
    except (ValueError, OverflowError, pa.ArrowException):
        return [_scalar_text(s) for s in column]


def _as_text(column: Any) -> list[Any]:
    """``column`` cast to text (temporal leaves); DuckDB's ``infinity`` timestamps and dates (the storage
    type's extremes) keep their names."""
    import pyarrow as pa

    values = list(column.cast(_stringy(column.type)).to_pylist(maps_as_pydicts="lossy"))
    kind = column.type
    if pa.types.is_timestamp(kind) or pa.types.is_date32(kind):
        storage, top = (pa.int64(), 2**63 - 1) if pa.types.is_timestamp(kind) else (pa.int32(), 2**31 - 1)
        raw = column.cast(storage).to_pylist()
        values = ["infinity" if r == top else "-infinity" if r == -top else v for r, v in zip(raw, values)]
    return values


def _scalar_text(scalar: Any) -> str | None:
    """Last resort for a value neither Python nor a cast to text can hold: Arrow's own text, or its type."""
    if not scalar.is_valid:
        return None
    try:
        return str(scalar)
    except (ValueError, OverflowError):
        return f"({scalar.type})"


def rows(table: Any, max_rows: int = 0) -> list[list[Any]]:
    """The rows of an Arrow table as lists of Python values (the first ``max_rows``; 0: all)."""
    shown = table.slice(0, max_rows) if max_rows else table
    columns = [column_values(c) for c in shown.columns]
    return [list(r) for r in zip(*columns)] if columns else [[] for _ in range(shown.num_rows)]


def _is_interval(value: Any) -> bool:
    return hasattr(value, "months") and hasattr(value, "days") and hasattr(value, "nanoseconds")


def interval_text(value: Any) -> str:
    """An INTERVAL as DuckDB writes it: ``1 year 2 months 3 days 04:05:06.7``, ``-01:30:00``, ``00:00:00``."""
    years, months = int(value.months / 12), value.months - 12 * int(value.months / 12)
    parts = [f"{n} {unit}{'' if abs(n) == 1 else 's'}"
             for n, unit in ((years, "year"), (months, "month"), (value.days, "day")) if n]
    ns = value.nanoseconds
    if ns or not parts:
        hours, rest = divmod(abs(ns), 3_600_000_000_000)
        minutes, rest = divmod(rest, 60_000_000_000)
        seconds, frac = divmod(rest, 1_000_000_000)
        clock = f"{'-' if ns < 0 else ''}{hours:02d}:{minutes:02d}:{seconds:02d}"
        parts.append(clock + (f".{frac:09d}".rstrip("0") if frac else ""))
    return " ".join(parts)


def _decimal_json(value: Decimal) -> int | float | str | None:
    if not value.is_finite():
        return None
    if value == value.to_integral_value():
        return int(value)
    as_float = float(value)
    return as_float if Decimal(repr(as_float)) == value else str(value)


def json_value(value: Any) -> Any:
    """A value ``json.dumps`` takes, losslessly where JSON allows (see the module docstring)."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Decimal):
        return _decimal_json(value)
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    if isinstance(value, dict):
        return {text(k): json_value(v) for k, v in value.items()}
    if _is_interval(value):
        return interval_text(value)
    if isinstance(value, list | tuple):
        return [json_value(v) for v in value]
    return str(value)  # date, time, datetime, timedelta, UUID, anything else with a text form


def json_line(names: list[str], row: list[Any]) -> str:
    """One JSON object per row (strict JSON: no NaN)."""
    return json.dumps({n: json_value(v) for n, v in zip(names, row)}, allow_nan=False)


def text(value: Any) -> str:
    """A value as one CSV field: scalars as text, nested values as JSON; NULL is the empty string."""
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    if _is_interval(value):
        return interval_text(value)
    if isinstance(value, dict | list | tuple):
        return json.dumps(json_value(value), allow_nan=False)
    return str(value)  # bool, int, float (nan, inf), Decimal, dates and times, UUID


def cell(value: Any) -> str:
    """One value as table text: floats to 4 decimals (trailing zeros dropped), times to the second."""
    if value is None:
        return "NULL"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "inf" if value > 0 else "-inf" if value < 0 else "nan"
        if value != 0 and (abs(value) >= 1e9 or abs(value) < 1e-4):
            return f"{value:.4g}"
        out = f"{value:.4f}".rstrip("0").rstrip(".")
        return "0" if out == "-0" else out
    if isinstance(value, dt.datetime):
        return value.replace(microsecond=0).isoformat(sep=" ")
    if isinstance(value, dict):
        return "{" + ", ".join(f"{cell(k)}: {cell(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list | tuple) and not _is_interval(value):
        return "[" + ", ".join(cell(v) for v in value) + "]"
    return text(value)
