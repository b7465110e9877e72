"""Typed TOML tables: a dataclass per table, every key checked against its default's type.

One helper for every config file (robots, drives): an unknown key, a value of the wrong type
or a non-finite number is a ConfigError naming the file, the table and the key, never ignored.
A value of the right type but outside its range is a ConfigValueError (file, table, key, value,
reason); ``load_config`` adds the line and column of the value in the file, found by reading
the file's table headers and ``key = value`` lines (a key it cannot find, e.g. a default or a
dotted key, is named without them).
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Callable, TypeVar

from pbd.errors import ConfigError

T = TypeVar("T")


def toml_value(value) -> str:
    """value as TOML writes it (true, 250.0, "cia402"), never a Python or numpy repr."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(int(value))
    if isinstance(value, float):
        return repr(float(value))
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


class ConfigValueError(ConfigError):
    """A config value outside its range.

    source: the file; table: its TOML table ("bus", "protocol.mit", "joints"); index: which
    [[table]] (0-based) for an array of tables, else None; label: what that entry is (a joint's
    name); key, value, reason: which key, its value, why it is refused; line, column: 1-based
    position of the value in the file (None where unknown)."""

    def __init__(self, source: str, table: str, key: str, value, reason: str, index: int | None = None,
                 label: str = "", line: int | None = None, column: int | None = None):
        self.source, self.table, self.key, self.value, self.reason = str(source), table, key, value, reason
        self.index, self.label, self.line, self.column = index, label, line, column
        where = self.source + (f":{line}:{column}" if line is not None else "")
        section = f"[[{table}]] #{index + 1}" if index is not None else f"[{table}]"
        if label:
            section += f" ({label})"
        super().__init__(f"{where}: {section} {key} = {toml_value(value)}: {reason}")

    def located(self, text: str) -> ConfigValueError:
        """The same error with the value's line and column in `text` (the file), where found."""
        pos = value_position(text, self.table, self.key, self.index)
        if pos is None:
            return self
        return ConfigValueError(self.source, self.table, self.key, self.value, self.reason, self.index,
                                self.label, *pos)


class RangeCheck:
    """Range checks of one table of a config file: each raises ConfigValueError when a value breaks it."""

    def __init__(self, source: str, table: str, index: int | None = None, label: str = ""):
        self.source, self.table, self.index, self.label = source, table, index, label

    def require(self, key: str, value, ok, reason: str) -> None:
        if not ok:
            raise ConfigValueError(self.source, self.table, key, value, reason, self.index, self.label)

    def positive(self, obj, *keys: str, unit: str = "") -> None:
        """Each of obj's keys > 0 (unit: named in the reason)."""
        for key in keys:
            v = getattr(obj, key)
            self.require(key, v, v > 0, f"must be > 0{' ' + unit if unit else ''}")

    def at_least(self, obj, low, *keys: str) -> None:
        for key in keys:
            v = getattr(obj, key)
            self.require(key, v, v >= low, f"must be >= {low:g}")

    def share(self, obj, *keys: str) -> None:
        """Each of obj's keys in (0, 1]."""
        for key in keys:
            v = getattr(obj, key)
            self.require(key, v, 0 < v <= 1, "a share must be in (0, 1]")


_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\- ]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-]+)\s*=\s*")


def value_position(text: str, table: str, key: str, index: int | None = None) -> tuple[int, int] | None:
    """(line, column), 1-based, of `key`'s value in `table` (its `index`-th entry for an array of
    tables) of the TOML text; None if no such line."""
    current, current_index, seen = "", None, {}
    for n, line in enumerate(text.splitlines(), start=1):
        h = _HEADER.match(line)
        if h:
            current = h.group(2).replace(" ", "")
            if h.group(1) == "[[":
                seen[current] = seen.get(current, -1) + 1
                current_index = seen[current]
            elif "." in current and current.split(".")[0] in seen:
                current_index = seen[current.split(".")[0]]  # [joints.sub] belongs to the last [[joints]]
            else:
                current_index = None
            continue
        k = _KEY.match(line)
        if k and k.group(1) == key and current == table and current_index == index:
            return n, k.end() + 1
    return None


def read_text(path: str | Path, what: str) -> str:
    """The file's text (UTF-8, a byte-order mark allowed: editors on Windows write one); ConfigError
    if it is missing, unreadable or not UTF-8."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the {what} ({type(exc).__name__}: {exc})") from None


def _parse(text: str, path: Path) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def load_toml(path: str | Path, what: str) -> dict:
    """The TOML file's data; ConfigError if it is missing or not TOML."""
    return _parse(read_text(path, what), Path(path))


def load_config(path: str | Path, what: str, build: Callable[[dict], T]) -> T:
    """build(data) over the TOML file's data; a ConfigValueError it raises gets the value's line
    and column in the file."""
    text = read_text(path, what)
    data = _parse(text, Path(path))
    try:
        return build(data)
    except ConfigValueError as exc:
        raise exc.located(text) from None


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
