"""Reading the product's JSON files (sidecars, models, plans) into plain data, with one typed
error for anything that is not JSON as formats.md means it.

Method: the bytes are decoded as UTF-8, a byte-order mark allowed (``utf-8-sig``); the text is
parsed by the standard library's ``json`` with two limits the spec implies: ``NaN`` and
``Infinity`` (which Python's parser accepts, JSON does not) are refused, and so are numbers that
do not fit a double (``1e400``, an integer of hundreds of digits); nesting too deep for the
parser is refused too. Every refusal is ``error(reason, line)``: the 1-based line where the
parser stopped (None where there is none) and why, the column in the reason.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

# An integer bigger than this is no double (1.8e308) either: refused as a number out of range.
_MAX_INT_DIGITS = 309


class _OutOfRange(ValueError):
    pass


def _constant(name: str):
    raise _OutOfRange(f"{name} is not a JSON number (formats.md: finite numbers only)")


def _float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _OutOfRange(f"{text} does not fit a double (at most about 1.8e308)")
    return value


def _int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > _MAX_INT_DIGITS or not math.isfinite(float(text)):
        raise _OutOfRange(f"an integer of {digits} digits does not fit a double (at most about 1.8e308)")
    return int(text)


def read_json(path: str | Path, error: Callable[..., Exception], what: str) -> object:
    """The parsed content of the JSON file at path. error(reason, line=None) builds the
    exception raised for a missing or unreadable file, text that is not UTF-8, or anything not
    JSON (see the module docstring); what names the file in the reason (e.g. "sidecar")."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise error(f"{what} not found (no such file)") from None
    except IsADirectoryError:
        raise error(f"{what} is a directory, not a file") from None
    except OSError as exc:  # no permission, an I/O error
        raise error(f"{what} cannot be read ({type(exc).__name__}: {exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise error(f"{what} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        return json.loads(text, parse_constant=_constant, parse_float=_float, parse_int=_int)
    except json.JSONDecodeError as exc:
        raise error(f"{what} is not valid JSON: {exc.msg} (column {exc.colno})", exc.lineno) from None
    except _OutOfRange as exc:
        raise error(f"{what} is not valid JSON: {exc}") from None
    except RecursionError:
        raise error(f"{what} is not valid JSON: nested too deeply to read") from None
