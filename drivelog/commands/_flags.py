"""Command-line flags generated from config dataclasses: one flag per field, its docstring as ``--help``.

CleanRL-style: the dataclass is the single place a hyper-parameter, its default and its meaning are written.
A field ``foo_bar`` becomes ``--foo-bar`` (or what ``flag_of`` says), typed from its annotation; a numeric
field is checked against its range (``_ranges.FIELD_RANGES``) as the command line is parsed; defaults and
ranges show in ``--help``; :func:`build` reads the parsed values back into the dataclass, whose validation names the
flag to change.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import math
import textwrap
import types
import typing
from collections.abc import Callable, Collection, Mapping
from typing import Any, TypeVar

from drivelog.commands._ranges import Range, field_range

T = TypeVar("T")
FlagOf = Callable[[str], str]


def default_flag(name: str) -> str:
    """``foo_bar`` -> ``--foo-bar``."""
    return "--" + name.replace("_", "-")


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (the string literal right after its annotation)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = next(n for n in tree.body if isinstance(n, ast.ClassDef)).body
    docs: dict[str, str] = {}
    for node, after in itertools.pairwise(body):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _argument(hint: Any, default: Any, numbers: Callable[[], Range]) -> dict[str, Any]:
    """argparse keyword arguments for a field of type ``hint``; ``numbers()`` is a numeric field's range."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        inner = next(a for a in args if a is not type(None))
        return {**_argument(inner, default, numbers), "default": default}
    if typing.get_origin(hint) is typing.Literal:
        return {"choices": list(args), "default": default}
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction, "default": default}
    if hint is float:
        return {"type": numbers(), "default": default, "metavar": "X"}
    if hint is int:
        return {"type": numbers(), "default": default, "metavar": "N"}
    return {"type": str, "default": default, "metavar": "TEXT"}


def _show(value: Any) -> str:
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    return repr(value) if isinstance(value, str) else str(value)


def add_fields(group: argparse._ActionsContainer, cls: type, *, prefix: str = "",
               flag_of: FlagOf = default_flag, skip: Collection[str] = (),
               overrides: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    """Add one flag per field of ``cls`` (dest ``prefix + name``); ``overrides`` patches argparse kwargs."""
    docs, hints = field_docs(cls), typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        kwargs = _argument(hints[f.name], default, functools.partial(field_range, cls, f.name))
        kwargs.update((overrides or {}).get(f.name, {}))
        if "choices" in kwargs:
            kwargs.pop("metavar", None)
        flags = kwargs.pop("flags", (flag_of(f.name),))
        shown = "" if kwargs.get("default") is None else f" (default: {_show(kwargs['default'])})"
        text = f"{kwargs.pop('help', None) or docs.get(f.name, '')}{shown}".strip()
        kwargs["help"] = text.replace("%", "%%")  # argparse formats help with %
        group.add_argument(*flags, dest=prefix + f.name, **kwargs)


def build(cls: type[T], args: argparse.Namespace, *, prefix: str = "", skip: Collection[str] = (),
          **extra: Any) -> T:
    """An instance of ``cls`` from the flags :func:`add_fields` added, plus ``extra`` fields."""
    values = {f.name: getattr(args, prefix + f.name) for f in dataclasses.fields(cls)  # type: ignore[arg-type]
              if f.name not in skip and f.name not in extra}
    return cls(**values, **extra)


SESSION_PREFIX = "session."
"""Dest prefix of the session flags (``args.session.max_steps``)."""
_SESSION_FLAG_NAMES = {"actor_radius_m": "--actor-radius"}


_REWARD_HELP = ("Reward preset: signal (route progress dominates, infractions end the episode, a warning from a "
                "yellow light the ego would reach under red), smooth (signal with ten times its jerk cost), "
                "progress (signal without that warning) or legacy "
                "(the weights of every run before decision intervals); docs/training.md lists the terms.")


def session_flag(name: str) -> str:
    """The flag of a ``SessionConfig`` field, the same in every verb (``actor_radius_m`` -> ``--actor-radius``)."""
    return _SESSION_FLAG_NAMES.get(name, default_flag(name))


def add_session_fields(group: argparse._ActionsContainer, base: Any, names: Collection[str],
                       overrides: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    """Flags for the ``names`` fields of :class:`~drivelog.ingest.sim.session.SessionConfig`, generated from it
    (its docstrings, types and validation) with ``base``'s values as defaults: every verb that runs sessions
    declares its session flags here, once. ``reward`` is a preset name (``REWARD_PRESETS``)."""
    from drivelog.ingest.sim.session import SessionConfig
    from drivelog.ingest.sim.session_types import LANE_CHANGES
    from drivelog.ingest.sim.shaping import ACTION_SETS, GUARDS, REWARD_PRESETS, preset_name

    patched: dict[str, dict[str, Any]] = {}
    for name in names:
        value = getattr(base, name)
        patched[name] = {"default": value}
        if name == "reward":
            patched[name] = {"default": preset_name(value), "choices": list(REWARD_PRESETS), "help": _REWARD_HELP}
        if name == "action_set":
            patched[name]["choices"] = list(ACTION_SETS)
        if name == "guard":
            patched[name]["choices"] = list(GUARDS)
        if name == "lane_changes":
            patched[name]["choices"] = list(LANE_CHANGES)
        if name == "actor_radius_m":
            patched[name]["metavar"] = "M"
        patched[name].update((overrides or {}).get(name, {}))
    skip = [f.name for f in dataclasses.fields(SessionConfig) if f.name not in names]
    add_fields(group, SessionConfig, prefix=SESSION_PREFIX, flag_of=session_flag, skip=skip, overrides=patched)


def build_session(args: argparse.Namespace, base: Any, names: Collection[str]) -> Any:
    """``base`` with the ``names`` session flags' values (a None value keeps ``base``'s: "not given")."""
    from drivelog.ingest.sim.shaping import reward_preset

    values: dict[str, Any] = {}
    for name in names:
        value = getattr(args, SESSION_PREFIX + name)
        if value is None:
            continue
        values[name] = reward_preset(value) if name == "reward" else value
    return dataclasses.replace(base, **values)
