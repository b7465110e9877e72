"""Demonstration files: ``NAME.csv`` + ``NAME.json`` (``pbd-demo/1``), writer and validating reader.

The contract is ../shared/spec/formats.md, section "Demonstration". One CSV line per sample:

==========================================  ========  =============================================
column                                      unit      meaning
==========================================  ========  =============================================
``t``                                       s         sample time, strictly increasing
``y``, ``z``                                m         body-frame origin in the task plane
``theta``                                   rad       body orientation
``delta``                                   m         head compression
``f_<support>_y``, ``f_<support>_z``        N         reaction force under a support (optional)
``m_<support>_x``                           N*m       reaction moment under a support (optional)
``label``                                   -         annotated contact formation, '' where unknown
``true_y``, ``true_z``, ``true_theta``,     m, rad    noise-free configuration (synthetic only)
``true_delta``
``true_state``                              -         ground-truth formation (synthetic only)
``true_noise``                              0/1       1 on injected suboptimal motion (synthetic only)
==========================================  ========  =============================================

plus a JSON sidecar with the same stem (``format``, ``rate_hz`` [Hz], ``samples``, ``units``, ...).

Physical ranges (the spec fixes units, not ranges; a value beyond these is a unit or file error,
not a measurement): a support force ``|f| <= FORCE_LIMIT`` = 1000 N -- more than a hand pushes a
spindle into its holder with (a few hundred N at the very most) and beyond the rated range of the
small force/torque sensors that fit under such supports (a few hundred N); a support moment
``|m| <= MOMENT_LIMIT`` = 500 N*m, that force half a metre from the sensor origin (the supports
are under half a metre wide). The sample rate lies in ``RATE_RANGE`` = 20-2000 Hz: optical and
electromagnetic trackers record 25-1000 Hz (2 kHz at reduced resolution), drives are read for
teaching at 100-1000 Hz; a rate outside it is a time unit declared wrongly (ms read as s gives
0.12 Hz, s read as ms 120 kHz), which :func:`rate_problem` names.

:func:`read_demo` never returns a shortened, padded or unit-confused demonstration: anything that
breaks the contract raises :class:`pbd.errors.DemoFormatError` naming the file, the 1-based line
(the CSV header is line 1, the first sample line 2), the column and the reason.

Columns named ``true_*`` are read for evaluation only; the pipeline must never decide on them.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pbd.errors import ConfigError, DemoFormatError, LabelError
from pbd.io.atomic import WriteError, replacing, uninterrupted
from pbd.io.jsonio import read_json
from pbd.task.contacts import formation_label, parse_formation
from pbd.task.geometry import TaskGeometry

logger = logging.getLogger(__name__)

FORMAT = "pbd-demo/1"
SOURCES = ("simulator", "tracker", "robot")
Q_COLUMNS = ("y", "z", "theta", "delta")
REQUIRED_COLUMNS = ("t",) + Q_COLUMNS
TRUE_Q_COLUMNS = ("true_y", "true_z", "true_theta", "true_delta")
LABEL_COLUMN = "label"
TRUE_STATE_COLUMN = "true_state"
TRUE_NOISE_COLUMN = "true_noise"
STRING_COLUMNS = (LABEL_COLUMN, TRUE_STATE_COLUMN)
KNOWN_COLUMNS = frozenset(REQUIRED_COLUMNS + TRUE_Q_COLUMNS + STRING_COLUMNS + (TRUE_NOISE_COLUMN,))
UNITS = {"length": "m", "angle": "rad", "force": "N"}
# Sidecar keys with a field of their own in Demonstration (everything else goes to ``meta``).
_SIDECAR_KEYS = frozenset({"format", "rate_hz", "samples", "units", "source", "seed", "truth"})
_WRENCH = re.compile(r"^(?:f_(?P<fs>.+)_[yz]|m_(?P<ms>.+)_x)$")

#: Allowed margin [m] outside [0, delta_max] for the head compression (a measured delta is noisy).
DELTA_MARGIN = 0.005
#: Largest accepted relative mismatch between the median time step and 1 / rate_hz.
RATE_TOLERANCE = 0.20
#: Largest magnitude of a support force [N] and moment [N*m] (see the module docstring).
FORCE_LIMIT = 1000.0
MOMENT_LIMIT = 500.0
#: Sample rates [Hz] that trackers and drives produce (see the module docstring).
RATE_RANGE = (20.0, 2000.0)
#: Time units [s] a recording's times may be in, and their names.
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
_TIME_NAMES = {"s": "seconds", "ms": "milliseconds", "us": "microseconds"}


def rate_problem(rate_hz: float, declared: str = "s") -> str | None:
    """Why a sample rate [Hz] (times read in the declared unit) is not one that trackers and drives
    produce, naming the time unit the times look like; None if it is in RATE_RANGE."""
    lo, hi = RATE_RANGE
    if lo <= rate_hz <= hi:
        return None
    reason = f"{rate_hz:.6g} Hz is outside the rates trackers and drives produce ({lo:g}-{hi:g} Hz)"
    for unit, scale in TIME_UNITS.items():
        rate = rate_hz * TIME_UNITS[declared] / scale
        if unit != declared and lo <= rate <= hi:
            return reason + f": declared {declared}; times look like {_TIME_NAMES[unit]} ({rate:.6g} Hz)"
    return reason


def wrench_problem(col: str, values: np.ndarray) -> tuple[int, str] | None:
    """The first sample of a support wrench column (``f_*`` [N], ``m_*_x`` [N*m]) beyond its
    physical range (FORCE_LIMIT, MOMENT_LIMIT) and why, or None."""
    moment = col.startswith("m_")
    limit, unit = (MOMENT_LIMIT, "N*m") if moment else (FORCE_LIMIT, "N")
    bad = np.flatnonzero(~(np.abs(values) <= limit))
    if not bad.size:
        return None
    i = int(bad[0])
    what = "moment" if moment else "force"
    return i, (f"{col} = {float(values[i]):.6g} {unit} is outside [-{limit:g}, {limit:g}] {unit}, beyond any "
               f"{what} a hand-held spindle puts on a support sensor (a unit or file error?)")


@dataclass(eq=False)
class Demonstration:
    """One demonstration of one task, in SI units.

    name: file stem; t: (N,) sample times [s]; q: (N, 4) configurations
    (y [m], z [m], theta [rad], delta [m]); wrench: optional reaction-wrench columns
    (``f_<support>_y``/``f_<support>_z`` [N], ``m_<support>_x`` [N*m]) -> (N,);
    label: (N,) operator annotation ('' where unknown), None without a label column;
    true_q: (N, 4) noise-free configurations, true_state: (N,) ground-truth formations,
    true_noise: (N,) int 0/1 -- synthetic data only, None when absent, for evaluation only;
    rate_hz: nominal sample rate [Hz]; source: "simulator" | "tracker" | "robot" ('' if unknown);
    seed: the simulator's seed; truth_geometry: the sidecar's ``truth.geometry``;
    extra_columns: any other numeric CSV column (N,), kept on round trip;
    meta: any other sidecar key (e.g. ``task``), kept on round trip.
    """

    name: str
    t: np.ndarray
    q: np.ndarray
    wrench: dict[str, np.ndarray]
    label: list[str] | None
    true_q: np.ndarray | None
    true_state: list[str] | None
    true_noise: np.ndarray | None
    rate_hz: float
    source: str
    seed: int | None = None
    truth_geometry: dict | None = None
    extra_columns: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)


# --- truth geometry -------------------------------------------------------------------------


def truth_geometry(task: TaskGeometry) -> dict:
    """The sidecar's ``truth.geometry`` for a task (formats.md): plain lists and floats [m]."""
    return {
        "supports": [{"name": s.name, "polygon": s.polygon.vertices.tolist()} for s in task.supports],
        "body": {"polygon": task.body.polygon.vertices.tolist()},
        "head": {
            "polygon": task.head.polygon.vertices.tolist(),
            "origin": [float(x) for x in task.head.origin],
            "axis": [float(x) for x in task.head.axis],
            "delta_max": float(task.head.delta_max),
        },
    }


# --- writer ---------------------------------------------------------------------------------


def _float_cells(values: np.ndarray) -> list[str]:
    # repr of a Python float is the shortest string that reads back to the same double.
    return list(map(repr, np.asarray(values, dtype=float).tolist()))


def _check_column(name: str, values, n: int, numeric: bool = True) -> np.ndarray | list:
    if numeric:
        arr = np.asarray(values)
        if arr.shape != (n,):
            raise ValueError(f"column '{name}': expected shape ({n},), got {arr.shape}")
        bad = np.flatnonzero(~np.isfinite(arr.astype(float)))
        if bad.size:
            raise ValueError(f"column '{name}': sample {bad[0]} is {arr[bad[0]]}, every value must be finite")
        return arr
    values = list(values)
    if len(values) != n:
        raise ValueError(f"column '{name}': expected {n} values, got {len(values)}")
    return ["" if v is None else str(v) for v in values]


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _check_stem(name: str) -> str:
    """The demonstration's name as a plain file stem (no directory part), else ValueError."""
    name = str(name)
    if not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ValueError(f"demonstration name {name!r} is not a plain file stem")
    return name


def _core_arrays(demo: Demonstration) -> tuple[np.ndarray, np.ndarray, float]:
    """The sample times t (N,) [s], configurations q (N, 4) [m, rad] and rate [Hz] of demo,
    checked for shape and sign (and its source for a known one), else ValueError."""
    t = np.asarray(demo.t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t must be 1-D (N,), got shape {t.shape}")
    n = len(t)
    q = np.asarray(demo.q, dtype=float)
    if q.shape != (n, 4):
        raise ValueError(f"q must have shape ({n}, 4), got {q.shape}")
    rate = float(demo.rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate_hz must be a positive number, got {demo.rate_hz!r}")
    if demo.source and demo.source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES} (or empty), got {demo.source!r}")
    return t, q, rate


def _measured_columns(demo: Demonstration, t: np.ndarray, q: np.ndarray) -> list[tuple[str, list[str]]]:
    """(name, cells) of the measured columns in file order: t [s], the configuration [m, rad],
    the support wrenches [N, N*m] by name and the label; ValueError for a bad one."""
    n = len(t)
    out = [("t", _float_cells(_check_column("t", t, n)))]
    out += [(col, _float_cells(_check_column(col, q[:, i], n))) for i, col in enumerate(Q_COLUMNS)]
    for col in sorted(demo.wrench):
        if not _WRENCH.match(col):
            raise ValueError(f"wrench column {col!r} is not f_<support>_y, f_<support>_z or m_<support>_x")
        out.append((col, _float_cells(_check_column(col, demo.wrench[col], n))))
    if demo.label is not None:
        out.append((LABEL_COLUMN, _check_column(LABEL_COLUMN, demo.label, n, numeric=False)))
    return out


def _truth_columns(demo: Demonstration, n: int) -> list[tuple[str, list[str]]]:
    """(name, cells) of the ground-truth columns present (true configuration [m, rad], true
    formation, noise flag 0/1) in file order; ValueError for a bad one."""
    out = []
    if demo.true_q is not None:
        tq = np.asarray(demo.true_q, dtype=float)
        if tq.shape != (n, 4):
            raise ValueError(f"true_q must have shape ({n}, 4), got {tq.shape}")
        out += [(col, _float_cells(_check_column(col, tq[:, i], n))) for i, col in enumerate(TRUE_Q_COLUMNS)]
    if demo.true_state is not None:
        out.append((TRUE_STATE_COLUMN, _check_column(TRUE_STATE_COLUMN, demo.true_state, n, numeric=False)))
    if demo.true_noise is not None:
        noise = _check_column(TRUE_NOISE_COLUMN, demo.true_noise, n)
        if not np.all((noise == 0) | (noise == 1)):
            raise ValueError("true_noise must hold only 0 and 1")
        out.append((TRUE_NOISE_COLUMN, [str(int(v)) for v in noise.tolist()]))
    return out


def _extra_columns(demo: Demonstration, n: int, header: list[str]) -> list[tuple[str, list[str]]]:
    """(name, cells) of the other numeric columns (integers and booleans as integers), none
    clashing with the format's columns or those already in header; ValueError otherwise."""
    out = []
    for col, values in demo.extra_columns.items():
        if col in KNOWN_COLUMNS or _WRENCH.match(col) or col in header or not col or col != col.strip():
            raise ValueError(f"extra column {col!r} clashes with a column of the format (or is not a clean name)")
        arr = _check_column(col, values, n)
        if np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool:
            out.append((col, [str(int(v)) for v in arr.tolist()]))
        else:
            out.append((col, _float_cells(arr)))
    return out


def _sidecar(demo: Demonstration, rate: float, n: int) -> dict:
    """The JSON sidecar of demo (format, task, rate_hz [Hz], source, units, seed, samples,
    truth, then any other meta key), in that order."""
    sidecar: dict = {"format": FORMAT}
    if "task" in demo.meta:
        sidecar["task"] = demo.meta["task"]
    sidecar["rate_hz"] = rate
    if demo.source:
        sidecar["source"] = demo.source
    sidecar["units"] = dict(UNITS)
    sidecar["seed"] = None if demo.seed is None else int(demo.seed)
    sidecar["samples"] = n
    truth = dict(demo.meta.get("truth") or {})
    if demo.truth_geometry is not None:
        truth["geometry"] = demo.truth_geometry
    if truth:
        sidecar["truth"] = truth
    for key, value in demo.meta.items():
        if key in _SIDECAR_KEYS or key == "task":
            continue
        sidecar[key] = value
    return sidecar


def write_demo(demo: Demonstration, directory: str | Path, exclusive: bool = False) -> tuple[Path, Path]:
    """Write ``directory/NAME.csv`` and ``directory/NAME.json`` (``pbd-demo/1``), atomically
    (:mod:`pbd.io.atomic`: a write that fails or is killed midway leaves the previous pair).

    Floats are written with ``repr`` (shortest exact round trip). ``samples`` is always recorded.
    Raises ValueError for an inconsistent Demonstration (shapes, non-finite values, bad names):
    the writer never produces a file the reader would reject for its structure.
    exclusive: never replace an existing file of that name (FileExistsError instead).
    Returns (csv_path, json_path).
    """
    name = _check_stem(demo.name)
    t, q, rate = _core_arrays(demo)
    n = len(t)
    columns = _measured_columns(demo, t, q) + _truth_columns(demo, n)
    columns += _extra_columns(demo, n, [col for col, _ in columns])
    header, cells = [col for col, _ in columns], [strings for _, strings in columns]
    sidecar = _sidecar(demo, rate, n)

    directory = Path(directory)
    csv_path, json_path = directory / f"{name}.csv", directory / f"{name}.json"
    with replacing(csv_path, json_path, exclusive=exclusive) as (fh, side):
        writer = csv.writer(fh, lineterminator="\n", quoting=csv.QUOTE_MINIMAL)
        writer.writerow(header)
        writer.writerows(zip(*cells))
        json.dump(sidecar, side, indent=2, allow_nan=False, default=_json_default)
        side.write("\n")
    logger.debug("wrote %s (%d samples, %d columns) and %s", csv_path, n, len(header), json_path)
    return csv_path, json_path


def _taken(directory: Path, name: str) -> bool:
    """Whether NAME.csv or NAME.json is in directory (a dangling symbolic link takes the name too)."""
    return os.path.lexists(directory / f"{name}.csv") or os.path.lexists(directory / f"{name}.json")


NEW_NAME_TRIES = 100  # write_new_demo: names taken meanwhile by other writers before it gives up


def next_free_name(directory: str | Path, name: str) -> str:
    """name if no recording in directory has it (neither NAME.csv nor NAME.json), else the next
    free one: a trailing number counts up (demo1 -> demo2 -> demo3 ...), a name without one gets
    2, 3, ... appended (taught -> taught2)."""
    directory = Path(directory)
    if not _taken(directory, name):
        return name
    m = re.fullmatch(r"(.*?)(\d+)", name)
    stem, k = (m.group(1), int(m.group(2))) if m else (name, 1)
    while _taken(directory, f"{stem}{k + 1}"):
        k += 1
    return f"{stem}{k + 1}"


def write_new_demo(demo: Demonstration, directory: str | Path) -> tuple[Path, Path]:
    """Write demo into directory without ever replacing a recording there: under its own name
    when that is free, else under :func:`next_free_name` (also when another writer takes a name
    at the same moment: the write is exclusive). Returns (csv_path, json_path); their stem is
    the name used. A Ctrl-C or SIGTERM while it writes takes effect once the recording is
    written: it may be the only copy."""
    from dataclasses import replace

    with uninterrupted():
        for _ in range(NEW_NAME_TRIES):
            name = next_free_name(directory, demo.name)
            try:
                return write_demo(replace(demo, name=name), directory, exclusive=True)
            except FileExistsError:
                logger.debug("%s was taken meanwhile; trying the next free name", name)
        # never lose the recording: it goes to a directory of its own beside, named in the error
        Path(directory).mkdir(parents=True, exist_ok=True)
        aside = Path(tempfile.mkdtemp(dir=directory, prefix=".unsaved-"))
        kept = write_demo(demo, aside)
        exc = FileExistsError(f"the {NEW_NAME_TRIES} free names tried were taken as they were written")
        raise WriteError([Path(directory) / f"{name}.csv"], [str(k) for k in kept], exc)


# --- reader ---------------------------------------------------------------------------------


def _paths(path: str | Path) -> tuple[Path, Path]:
    """(csv, json) for a path given as the .csv, the .json or the stem."""
    path = Path(path)
    base = path.with_suffix("") if path.suffix.lower() in (".csv", ".json") else path
    return base.with_name(base.name + ".csv"), base.with_name(base.name + ".json")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _read_sidecar(json_path: Path, csv_path: Path) -> dict:
    if not json_path.is_file():
        if csv_path.is_file():
            raise DemoFormatError(json_path, f"sidecar JSON not found (every demonstration {csv_path.name} "
                                             f"needs {json_path.name} with format, rate_hz, samples and units)")
        raise DemoFormatError(json_path, f"no demonstration here: neither {csv_path.name} nor {json_path.name} exists")
    side = read_json(json_path, lambda reason, line=None: DemoFormatError(json_path, reason, line), "sidecar")
    if not isinstance(side, dict):
        raise DemoFormatError(json_path, f"sidecar must be a JSON object, got {type(side).__name__}")
    if "format" not in side:
        raise DemoFormatError(json_path, f"sidecar has no 'format' key (expected \"{FORMAT}\")")
    if side["format"] != FORMAT:
        raise DemoFormatError(json_path, f"format is {side['format']!r}, expected \"{FORMAT}\"")
    for key in ("rate_hz", "samples", "units"):
        if key not in side:
            raise DemoFormatError(json_path, f"sidecar has no '{key}' key (required by {FORMAT})")
    rate = side["rate_hz"]
    if not (_is_number(rate) and math.isfinite(rate) and rate > 0):
        raise DemoFormatError(json_path, f"rate_hz must be a positive number [Hz], got {rate!r}")
    if rate_problem(rate):
        raise DemoFormatError(json_path, f"rate_hz = {rate:.6g} Hz is outside the rates trackers and drives "
                                         f"produce ({RATE_RANGE[0]:g}-{RATE_RANGE[1]:g} Hz)")
    samples = side["samples"]
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 0):
        raise DemoFormatError(json_path, f"samples must be a non-negative integer (the number of data lines), "
                                         f"got {samples!r}")
    units = side["units"]
    if not isinstance(units, dict):
        raise DemoFormatError(json_path, f"units must be an object like {json.dumps(UNITS)}, got {units!r}")
    for key in ("length", "angle"):
        if units.get(key) != UNITS[key]:
            raise DemoFormatError(json_path, f"units.{key} is {units.get(key)!r}, expected {UNITS[key]!r}: "
                                             f"the format is SI, convert the data")
    source = side.get("source")
    if source is not None and source not in SOURCES:
        raise DemoFormatError(json_path, f"source is {source!r}, expected one of {', '.join(SOURCES)}")
    seed = side.get("seed")
    if seed is not None and not (isinstance(seed, int) and not isinstance(seed, bool)):
        raise DemoFormatError(json_path, f"seed must be an integer or null, got {seed!r}")
    truth = side.get("truth")
    if truth is not None:
        if not isinstance(truth, dict):
            raise DemoFormatError(json_path, f"truth must be an object, got {type(truth).__name__}")
        if truth.get("geometry") is not None:
            _check_truth_geometry(truth["geometry"], json_path)
    return side


def _check_points(value, where: str, json_path: Path, single: bool = False) -> None:
    ok = isinstance(value, list) and (
        (len(value) == 2 and all(_is_number(x) and math.isfinite(x) for x in value)) if single else
        (len(value) >= 3 and all(isinstance(p, list) and len(p) == 2
                                 and all(_is_number(x) and math.isfinite(x) for x in p) for p in value)))
    if not ok:
        what = "[u, v]" if single else "a list of at least 3 points [y, z]"
        raise DemoFormatError(json_path, f"{where} must be {what}, got {value!r}")


def _check_truth_geometry(geo, json_path: Path) -> None:
    where = "truth.geometry"
    if not isinstance(geo, dict):
        raise DemoFormatError(json_path, f"{where} must be an object")
    supports = geo.get("supports")
    if not isinstance(supports, list) or not supports:
        raise DemoFormatError(json_path, f"{where}.supports must be a non-empty list")
    for i, s in enumerate(supports):
        if not isinstance(s, dict) or not isinstance(s.get("name"), str):
            raise DemoFormatError(json_path, f"{where}.supports[{i}] must be an object with a 'name'")
        _check_points(s.get("polygon"), f"{where}.supports[{i}].polygon", json_path)
    for part in ("body", "head"):
        if not isinstance(geo.get(part), dict):
            raise DemoFormatError(json_path, f"{where}.{part} must be an object")
        _check_points(geo[part].get("polygon"), f"{where}.{part}.polygon", json_path)
    head = geo["head"]
    for key in ("origin", "axis"):
        _check_points(head.get(key), f"{where}.head.{key}", json_path, single=True)
    dm = head.get("delta_max")
    if not (_is_number(dm) and math.isfinite(dm) and dm > 0):
        raise DemoFormatError(json_path, f"{where}.head.delta_max must be a positive number [m], got {dm!r}")


def _check_truth_task(side: dict, task: TaskGeometry, json_path: Path) -> None:
    """A sidecar's truth geometry makes a valid task with this one's (every support of the task
    and no other, each polygon counter-clockwise: :func:`pbd.learn.evaluation.with_polygons`),
    so that every evaluation against it reads the holder the file describes."""
    from pbd.learn.evaluation import with_polygons

    geo = (side.get("truth") or {}).get("geometry")
    if geo is None:
        return
    try:
        with_polygons(task, geo)
    except (ConfigError, ValueError) as exc:
        raise DemoFormatError(json_path, f"truth.geometry: {exc}") from None


def _read_rows(csv_path: Path) -> tuple[list[str], list[list[str]], list[int]]:
    """Header, data rows and the 1-based line of each data row."""
    if not csv_path.is_file():
        raise DemoFormatError(csv_path, "CSV file not found (the sidecar exists)")
    try:
        text = csv_path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DemoFormatError(csv_path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    if not text.strip():
        raise DemoFormatError(csv_path, "CSV file is empty (expected a header line and one line per sample)")
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        header = next(reader)
        if '"' in text or "\r" in text:
            # Quoted cells may span lines: record the physical line of every row.
            rows, lines = [], []
            for row in reader:
                rows.append(row)
                lines.append(reader.line_num)
        else:
            rows = list(reader)
            lines = list(range(2, len(rows) + 2))
    except csv.Error as exc:
        raise DemoFormatError(csv_path, f"malformed CSV: {exc}", line=reader.line_num) from None
    # A file may end with blank lines; they are not samples.
    while rows and not any(c.strip() for c in rows[-1]):
        rows.pop()
        lines.pop()
    return [h.strip() for h in header], rows, lines


def _names(header: list[str]) -> str:
    """Column names for a message, quoted with repr: an invisible character (a byte-order mark,
    a zero-width space) shows as its escape."""
    return ", ".join(map(repr, header))


def _check_header(header: list[str], csv_path: Path, json_path: Path, task: TaskGeometry,
                  units: dict) -> dict[str, str]:
    """Classify every column: 'num' (float), 'str' (formation) or 'noise'; check names."""
    seen: dict[str, int] = {}
    for i, col in enumerate(header):
        if not col:
            raise DemoFormatError(csv_path, f"header has an empty column name at position {i + 1} "
                                            f"(a trailing comma?)", line=1)
        if col in seen:
            raise DemoFormatError(csv_path, f"duplicated column name (columns {seen[col] + 1} and {i + 1})",
                                  line=1, column=col)
        seen[col] = i
    for col in REQUIRED_COLUMNS:
        if col not in seen:
            raise DemoFormatError(csv_path, f"required column is missing (header has: {_names(header)})",
                                  line=1, column=col)
    present = [c for c in TRUE_Q_COLUMNS if c in seen]
    if present and len(present) != len(TRUE_Q_COLUMNS):
        missing = [c for c in TRUE_Q_COLUMNS if c not in seen]
        raise DemoFormatError(csv_path, f"true configuration columns come as a set of four; "
                                        f"{', '.join(present)} present but {', '.join(missing)} missing",
                              line=1, column=missing[0])
    kinds: dict[str, str] = {}
    supports = task.support_names
    has_wrench = False
    for col in header:
        m = _WRENCH.match(col)
        if col in STRING_COLUMNS:
            kinds[col] = "str"
        elif col == TRUE_NOISE_COLUMN:
            kinds[col] = "noise"
        elif m and col not in KNOWN_COLUMNS:
            sup = m.group("fs") or m.group("ms")
            if sup not in supports:
                raise DemoFormatError(csv_path, f"wrench column names support '{sup}', but task "
                                                f"'{task.name}' has supports {', '.join(supports)}",
                                      line=1, column=col)
            kinds[col] = "wrench"
            has_wrench = True
        else:
            kinds[col] = "num"
    if has_wrench and units.get("force") != UNITS["force"]:
        raise DemoFormatError(json_path,
                              f"units.force is {units.get('force')!r}, expected 'N' (the CSV has wrench columns)")
    return kinds


def _raise_first(problems: list[tuple[int, int, str, str]], csv_path: Path) -> None:
    """Raise for the earliest (line, column position) problem, if any."""
    if problems:
        line, _, col, reason = min(problems)
        raise DemoFormatError(csv_path, reason, line=line, column=col)


def _parse_numbers(col: str, cells: tuple[str, ...], lines: list[int],
                   pos: int) -> tuple[np.ndarray | None, tuple | None]:
    """The column as floats, or None and the (line, position, column, reason) of its first bad cell."""
    try:
        return np.array(cells, dtype=float), None
    except ValueError:
        pass
    for i, cell in enumerate(cells):
        try:
            float(cell)
        except ValueError:
            if not cell.strip():
                reason = "empty cell: a number is required"
            elif "," in cell:
                reason = f"{cell!r} is not a number (use '.' as the decimal point)"
            else:
                reason = f"{cell!r} is not a number"
            return None, (lines[i], pos, col, reason)
    raise AssertionError("unreachable: numpy rejected a column that float() accepts")  # pragma: no cover


def _range_reason(col: str, value: float, values: np.ndarray, lo: float, hi: float, angle: bool,
                  task_name: str) -> str:
    """Why a configuration value is out of range, with a units hint when the whole column fits
    the limits once read as degrees (theta) or millimetres (lengths)."""
    unit = "rad" if angle else "m"
    reason = f"{col} = {value:.6g} is outside [{lo:.6g}, {hi:.6g}] {unit}"
    biggest = float(np.max(np.abs(values)))
    if angle:
        conv = np.deg2rad(values)
        if biggest > 2 * math.pi and np.all((conv >= lo) & (conv <= hi)):
            return reason + ": is it in degrees?"
    else:
        conv = values / 1000.0
        if biggest > 10 * max(abs(lo), abs(hi)) and np.all((conv >= lo) & (conv <= hi)):
            return reason + ": is it in millimetres?"
    return reason + f", the limits of task '{task_name}'"


def _check_ranges(numbers: dict[str, np.ndarray], order: dict[str, int], lines: list[int],
                  task: TaskGeometry, csv_path: Path) -> None:
    bounds = {
        "y": (task.limits[0, 0], task.limits[0, 1], False),
        "z": (task.limits[1, 0], task.limits[1, 1], False),
        "theta": (task.limits[2, 0], task.limits[2, 1], True),
        "delta": (-DELTA_MARGIN, task.head.delta_max + DELTA_MARGIN, False),
    }
    problems = []
    for base, (lo, hi, angle) in bounds.items():
        for col in (base, "true_" + base):
            if col not in numbers:
                continue
            values = numbers[col]
            bad = np.flatnonzero((values < lo) | (values > hi))
            if bad.size:
                i = int(bad[0])
                reason = _range_reason(col, float(values[i]), values, float(lo), float(hi), angle, task.name)
                problems.append((lines[i], order[col], col, reason))
    _raise_first(problems, csv_path)


def _check_formations(col: str, values: list[str], lines: list[int], pos: int,
                      task: TaskGeometry) -> tuple | None:
    bad: dict[str, str] = {}
    for value in set(values):
        if not value:
            continue
        try:
            parse_formation(value, task)
        except LabelError as exc:
            bad[value] = exc.reason if exc.label == value else f"{exc.label!r}: {exc.reason}"
    if not bad:
        return None
    i = next(i for i, v in enumerate(values) if v in bad)
    return (lines[i], pos, col, f"formation {values[i]!r} is not valid in task '{task.name}': {bad[values[i]]}")


def _check_line_counts(rows: list[list[str]], lines: list[int], width: int, samples: int,
                       csv_path: Path, json_path: Path) -> None:
    """As many data lines as the sidecar's ``samples`` (and at least one), each with ``width``
    fields (one per header column), else DemoFormatError at the line that breaks it."""
    n = len(rows)
    if n != samples:
        last = lines[-1] if lines else 1
        hint = "a truncated copy?" if n < samples else "lines added, or the sidecar belongs to another file?"
        raise DemoFormatError(csv_path, f"the CSV has {n} data lines but the sidecar {json_path.name} records "
                                        f"samples = {samples} ({hint})", line=last)
    if n == 0:
        raise DemoFormatError(csv_path, "no samples: the CSV has a header but no data lines", line=1)
    for row, line in zip(rows, lines):
        if len(row) != width:
            what = "blank line" if not any(c.strip() for c in row) else f"{len(row)} fields"
            raise DemoFormatError(csv_path, f"{what}, expected {width} (one per header column)", line=line)


def _read_numbers(columns: dict[str, tuple[str, ...]], kinds: dict[str, str], lines: list[int],
                  order: dict[str, int], csv_path: Path) -> dict[str, np.ndarray]:
    """Every column but the formations as floats (in their units: s, m, rad, N, N*m), each cell a
    number and finite, else DemoFormatError at the earliest bad cell."""
    numbers: dict[str, np.ndarray] = {}
    problems = []
    for col, kind in kinds.items():
        if kind == "str":
            continue
        arr, problem = _parse_numbers(col, columns[col], lines, order[col])
        if problem:
            problems.append(problem)
        else:
            numbers[col] = arr
    _raise_first(problems, csv_path)
    for col, arr in numbers.items():
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            i = int(bad[0])
            problems.append((lines[i], order[col], col,
                             f"{columns[col][i].strip()!r} is not a finite number (NaN and infinity are not allowed)"))
    _raise_first(problems, csv_path)
    return numbers


def _check_wrenches(numbers: dict[str, np.ndarray], kinds: dict[str, str], lines: list[int],
                    order: dict[str, int], csv_path: Path) -> None:
    """Every support wrench within its physical range (:func:`wrench_problem`: FORCE_LIMIT [N],
    MOMENT_LIMIT [N*m]), else DemoFormatError at the earliest sample beyond it."""
    problems = []
    for col in (c for c, k in kinds.items() if k == "wrench"):
        problem = wrench_problem(col, numbers[col])
        if problem:
            problems.append((lines[problem[0]], order[col], col, problem[1]))
    _raise_first(problems, csv_path)


def _check_noise_flags(numbers: dict[str, np.ndarray], columns: dict[str, tuple[str, ...]], lines: list[int],
                       csv_path: Path) -> None:
    """The ``true_noise`` column, if present, holds only 0 and 1, else DemoFormatError."""
    if TRUE_NOISE_COLUMN not in numbers:
        return
    noise = numbers[TRUE_NOISE_COLUMN]
    bad = np.flatnonzero((noise != 0) & (noise != 1))
    if bad.size:
        i = int(bad[0])
        raise DemoFormatError(csv_path, f"true_noise = {columns[TRUE_NOISE_COLUMN][i].strip()!r}, "
                                        f"must be 0 or 1", line=lines[i], column=TRUE_NOISE_COLUMN)


def _check_times(t: np.ndarray, lines: list[int], rate: float, csv_path: Path, json_path: Path) -> None:
    """The sample times t (N,) [s] strictly increasing, and their median step within
    RATE_TOLERANCE of 1 / rate [Hz] (naming the time unit they look like when not), else
    DemoFormatError."""
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        how = "repeats" if dt[i - 1] == 0 else "goes backwards"
        raise DemoFormatError(csv_path, f"t {how}: t = {float(t[i])!r} s after t = {float(t[i - 1])!r} s "
                                        f"on line {lines[i - 1]} (t must be strictly increasing)",
                              line=lines[i], column="t")
    if len(t) >= 2:
        step = float(np.median(dt))
        nominal = 1.0 / rate
        if abs(step - nominal) > RATE_TOLERANCE * nominal:
            hint = rate_problem(1.0 / step)
            raise DemoFormatError(csv_path, f"the median time step is {step:.6g} s ({1.0 / step:.6g} Hz) but "
                                            f"{json_path.name} says rate_hz = {rate:g} (step {nominal:.6g} s)"
                                            + (f"; t: {hint}" if hint else ""), column="t")


def _read_formations(columns: dict[str, tuple[str, ...]], lines: list[int], order: dict[str, int],
                     task: TaskGeometry, csv_path: Path) -> dict[str, list[str]]:
    """The formation columns present (label, true_state), cells stripped, each a formation of
    the task or empty, else DemoFormatError at the earliest bad one; each in the order
    task-geometry.md gives it (contacts sorted as strings, :func:`_in_spec_order`)."""
    strings: dict[str, list[str]] = {}
    problems = []
    for col in STRING_COLUMNS:
        if col in columns:
            strings[col] = [c.strip() for c in columns[col]]
            problem = _check_formations(col, strings[col], lines, order[col], task)
            if problem:
                problems.append(problem)
    _raise_first(problems, csv_path)
    return {col: _in_spec_order(col, values, lines, task, csv_path) for col, values in strings.items()}


def _in_spec_order(col: str, values: list[str], lines: list[int], task: TaskGeometry, csv_path: Path) -> list[str]:
    """Valid formation cells with their contacts in the spec's order (sorted as strings), so
    that a formation written in another order is the same state, not a new one; a warning
    names the first such cell and how many there are (the file does not follow the spec)."""
    canon = {v: formation_label(parse_formation(v, task)) if v else v for v in set(values)}
    moved = [i for i, v in enumerate(values) if canon[v] != v]
    if moved:
        i = moved[0]
        logger.warning("%s:%d: column %s: %d formation(s) not in the order task-geometry.md gives (contacts "
                       "sorted as strings), read as that: %r as %r", csv_path, lines[i], col, len(moved),
                       values[i], canon[values[i]])
    return [canon[v] for v in values]


def _demonstration(csv_path: Path, side: dict, header: list[str], kinds: dict[str, str],
                   numbers: dict[str, np.ndarray], strings: dict[str, list[str]]) -> Demonstration:
    """The Demonstration of checked columns (SI units) and sidecar: every sidecar key without a
    field of its own, and the truth's keys but its geometry, go to ``meta``."""
    truth = side.get("truth") or {}
    meta = {k: v for k, v in side.items() if k not in _SIDECAR_KEYS}
    rest = {k: v for k, v in truth.items() if k != "geometry"}
    if rest:
        meta["truth"] = rest
    has_true = TRUE_Q_COLUMNS[0] in numbers
    return Demonstration(
        name=csv_path.stem,
        t=numbers["t"],
        q=np.column_stack([numbers[c] for c in Q_COLUMNS]),
        wrench={c: numbers[c] for c in sorted(c for c, k in kinds.items() if k == "wrench")},
        label=strings.get(LABEL_COLUMN),
        true_q=np.column_stack([numbers[c] for c in TRUE_Q_COLUMNS]) if has_true else None,
        true_state=strings.get(TRUE_STATE_COLUMN),
        true_noise=numbers[TRUE_NOISE_COLUMN].astype(int) if TRUE_NOISE_COLUMN in numbers else None,
        rate_hz=float(side["rate_hz"]),
        source=side.get("source") or "",
        seed=side.get("seed"),
        truth_geometry=truth.get("geometry"),
        extra_columns={c: numbers[c] for c in header
                       if kinds[c] == "num" and c not in KNOWN_COLUMNS},
        meta=meta,
    )


def read_demo(path: str | Path, task: TaskGeometry) -> Demonstration:
    """Read and validate a demonstration; ``path`` is the .csv, the .json or their common stem.

    task: the task the demonstration was recorded for; its limits [m, rad] bound the configuration
    columns (to catch degrees and millimetres) and its features are what labels may name.
    Raises DemoFormatError (file, line, column, reason) for anything that breaks formats.md.
    The checks run in this order, the first that fails raising: sidecar, CSV text, header,
    line counts, numbers, wrench ranges, noise flags, time stamps and rate, configuration
    ranges, formations.
    """
    csv_path, json_path = _paths(path)
    side = _read_sidecar(json_path, csv_path)
    _check_truth_task(side, task, json_path)
    header, rows, lines = _read_rows(csv_path)
    kinds = _check_header(header, csv_path, json_path, task, side["units"])
    order = {col: i for i, col in enumerate(header)}
    _check_line_counts(rows, lines, len(header), side["samples"], csv_path, json_path)
    columns = dict(zip(header, zip(*rows)))
    numbers = _read_numbers(columns, kinds, lines, order, csv_path)
    _check_wrenches(numbers, kinds, lines, order, csv_path)
    _check_noise_flags(numbers, columns, lines, csv_path)
    rate = float(side["rate_hz"])
    _check_times(numbers["t"], lines, rate, csv_path, json_path)
    _check_ranges(numbers, order, lines, task, csv_path)
    strings = _read_formations(columns, lines, order, task, csv_path)
    if side.get("task") is not None and side["task"] != task.name:
        logger.warning("%s: recorded for task %r, read with task %r", json_path, side["task"], task.name)
    demo = _demonstration(csv_path, side, header, kinds, numbers, strings)
    logger.debug("read %s: %d samples at %g Hz, %d columns", csv_path, len(rows), rate, len(header))
    return demo


def find_demos(paths: Iterable[str | Path]) -> list[Path]:
    """Expand paths to demonstration CSV files.

    A directory gives its ``*.csv`` files (sorted by name); a file is taken as given; a stem whose
    ``.csv`` exists gives that file. A path that does not exist, or a directory without any
    ``*.csv``, raises DemoFormatError. Duplicates are dropped (first occurrence kept).
    """
    out: list[Path] = []
    seen: set[Path] = set()
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(f for f in p.glob("*.csv") if f.is_file())
            if not found:
                raise DemoFormatError(p, "directory holds no demonstration (*.csv)")
        elif p.is_file():
            found = [p]
        elif _paths(p)[0].is_file():
            found = [_paths(p)[0]]
        else:
            raise DemoFormatError(p, "no such file or directory")
        for f in found:
            key = f.resolve()
            if key in seen:
                logger.warning("%s given twice; read once", f)
                continue
            seen.add(key)
            out.append(f)
    return out
