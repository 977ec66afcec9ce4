"""Config records as TOML files: the settings a command wrote beside its output, read back by ``--config``.

The reading is :func:`backchannel.config.config_from_dict` (nested tables are nested configs, a typo
is refused naming its place); this module adds the file around it.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import tomli_w

from backchannel.config import config_from_dict
from backchannel.errors import ParameterError

__all__ = ["read_toml", "to_toml"]

T = TypeVar("T")


def to_toml(record: Any, *, leave_out: tuple[str, ...] = ()) -> str:
    """A record as TOML text; fields that are None are left out (their default is None: read back the same)."""
    data = {k: v for k, v in dataclasses.asdict(record).items() if k not in leave_out}
    return tomli_w.dumps(_without_none(data))


def _without_none(data: dict[str, Any]) -> dict[str, Any]:
    return {k: (_without_none(v) if isinstance(v, dict) else v) for k, v in data.items() if v is not None}


def read_toml(cls: type[T], path: str | os.PathLike[str], build: Callable[[dict[str, Any]], T] | None = None) -> T:
    """``cls`` from a TOML file (``build``: its own reading of the dict, if it has one); a file that cannot
    be read, parsed or used is a one-line error naming it."""
    file = Path(path)
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ParameterError(f"{file}: not a readable TOML file ({e})") from None
    try:
        return config_from_dict(cls, data) if build is None else build(data)
    except ParameterError as e:
        raise ParameterError(f"{file}: {e}") from None
