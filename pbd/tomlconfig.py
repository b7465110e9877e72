"""Typed TOML tables: a dataclass per table, every key checked against its default's type.

One helper for every config file (robots, drives): an unknown key, a value of the wrong type
or a non-finite number is a ConfigError naming the file, the table and the key, never ignored.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import MISSING, fields
from pathlib import Path

from pbd.errors import ConfigError


def load_toml(path: str | Path, what: str) -> dict:
    """The TOML file's data; ConfigError if it is missing or not TOML."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def _default(f):
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return None


def _convert(value, default):
    """value as the type of default; TypeError if it is not one."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise TypeError
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise TypeError
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise TypeError
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list):
            raise TypeError
        return tuple(value)
    return value


def typed_table(cls, data: dict, where: str, converters: dict | None = None):
    """cls(**data) with every key known and of its default's type; converters[key](value, where)
    builds the keys that need more (matrices, nested tables)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table")
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))} (known: {', '.join(known)})")
    kwargs = {}
    for key, value in data.items():
        conv = (converters or {}).get(key)
        if conv is not None:
            kwargs[key] = conv(value, f"{where}.{key}")
            continue
        try:
            kwargs[key] = _convert(value, _default(known[key]))
        except (TypeError, ValueError):
            raise ConfigError(f"{where}.{key}: wrong type or non-finite value {value!r}") from None
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None
