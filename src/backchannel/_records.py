"""Frozen config records to and from plain tables (JSON, TOML), nested records included.

One reader for every config of the package: a table's keys are the record's field names, a nested
table is the nested record, a list is a tuple; a key the record does not have is refused with the
place it was found, so a typo in a config file is an error and not a silently ignored setting.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import tomli_w

from backchannel.errors import ParameterError

__all__ = ["from_mapping", "read_toml", "to_toml"]

T = TypeVar("T")


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str = "", table: str = "") -> T:
    """``cls`` (a dataclass) from ``data``; missing keys take their defaults, unknown keys are refused.

    ``where`` (a file) and ``table`` (the dotted place in it) start an error's line.
    """
    place = f"{where or cls.__name__}: " + (f"[{table}] " if table else "")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ParameterError(f"{place}unknown setting {unknown[0]!r}; known: {', '.join(sorted(names))}")
    values = {key: _value(hints[key], value, where, f"{table}.{key}" if table else key) for key, value in data.items()}
    try:
        return cls(**values)
    except TypeError as e:
        raise ParameterError(f"{place}{e}") from None


def _value(hint: Any, value: Any, where: str, table: str) -> Any:
    """``value`` read as ``hint`` says: a nested record from a table, a tuple from a list."""
    union = isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union
    for option in typing.get_args(hint) if union else (hint,):
        if dataclasses.is_dataclass(option) and isinstance(value, Mapping):
            return from_mapping(option, value, where, table)  # type: ignore[arg-type]
        if typing.get_origin(option) is tuple and isinstance(value, list):
            item = (typing.get_args(option) or (None,))[0]
            if dataclasses.is_dataclass(item):
                return tuple(from_mapping(item, v, where, f"{table}[{i}]") for i, v in enumerate(value))  # type: ignore[arg-type]
            return tuple(value)
    return value


def to_toml(record: Any, *, leave_out: tuple[str, ...] = ()) -> str:
    """A record as TOML text; fields that are None are left out (their default is None: read back the same)."""
    data = {k: v for k, v in dataclasses.asdict(record).items() if k not in leave_out}
    return tomli_w.dumps(_without_none(data))


def _without_none(data: dict[str, Any]) -> dict[str, Any]:
    return {k: (_without_none(v) if isinstance(v, dict) else v) for k, v in data.items() if v is not None}


def read_toml(cls: type[T], path: str | os.PathLike[str]) -> T:
    """``cls`` from a TOML file; a file that cannot be read or parsed is a one-line error naming it."""
    file = Path(path)
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ParameterError(f"{file}: not a readable TOML file ({e})") from None
    return from_mapping(cls, data, str(file))
