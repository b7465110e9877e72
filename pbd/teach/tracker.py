"""Teaching from a motion tracker's export: timestamped poses of the spindle body and head
(and optionally the support force sensors) become a demonstration (pbd-demo/1).

The export is a CSV with one header line. Default column names (a mapping TOML renames them,
see ``TrackerMapping``):

| column | meaning | unit (declared) |
|---|---|---|
| ``time`` | sample time, increasing | ``time_unit``: s, ms or us |
| ``body_y``, ``body_z`` | body-frame origin in the task plane | ``length_unit``: m or mm |
| ``body_theta`` | body rotation about the task x axis | ``angle_unit``: rad or deg |
| ``head_y``, ``head_z`` | head-frame origin in the task plane | ``length_unit`` |
| ``label`` (optional) | the operator's annotation of the contact formation | - |
| ``f_<support>_y``, ``f_<support>_z``, ``m_<support>_x`` (optional) | support wrenches | ``force_unit`` N, ``torque_unit`` N m or N mm |

The head compression is recovered from the geometry: the head origin seen in the body frame is
``origin - delta * axis`` (task-geometry.md), so ``delta`` is its offset along the axis, and its
distance *across* the axis must be about zero. That distance is the unit check that catches an
export whose angles are declared in the wrong unit (the head then appears beside the spindle);
positions outside the task's C-space box catch millimetres read as metres, a sample rate outside
what trackers produce (``pbd.io.demo.RATE_RANGE``, 20-2000 Hz) catches a wrong time unit (and names
the one the times look like), and support wrenches beyond ``pbd.io.demo.FORCE_LIMIT`` /
``MOMENT_LIMIT`` are refused as a demonstration file's would be. Each problem is one
DemoFormatError naming the file, the line, the column and why.

The export and the mapping TOML are read as UTF-8 with or without a byte-order mark (spreadsheet
programs write one); column names in messages are quoted with repr, so that an invisible
character shows as its escape.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pbd.errors import ConfigError, DemoFormatError
from pbd.io.demo import TIME_UNITS, Demonstration, rate_problem, wrench_problem
from pbd.task.geometry import TaskGeometry, rotation
from pbd.tomlconfig import load_toml, read_text, typed_table

LENGTH = {"m": 1.0, "mm": 1e-3}
ANGLE = {"rad": 1.0, "deg": math.pi / 180.0}
TIME = TIME_UNITS
TORQUE = {"N m": 1.0, "N mm": 1e-3}


@dataclass(frozen=True)
class TrackerMapping:
    """Column names of the export and the units it is in. across_tolerance [m]: how far the head
    may appear from the spindle axis (tracker noise) before the file is rejected."""

    time: str = "time"
    body_y: str = "body_y"
    body_z: str = "body_z"
    body_theta: str = "body_theta"
    head_y: str = "head_y"
    head_z: str = "head_z"
    label: str = "label"
    time_unit: str = "s"
    length_unit: str = "m"
    angle_unit: str = "rad"
    force_unit: str = "N"
    torque_unit: str = "N m"
    across_tolerance: float = 0.003

    def check(self, where: str) -> None:
        for key, table in (("time_unit", TIME), ("length_unit", LENGTH), ("angle_unit", ANGLE),
                           ("torque_unit", TORQUE)):
            if getattr(self, key) not in table:
                raise ConfigError(f"{where}: {key} must be one of {', '.join(table)}, got {getattr(self, key)!r}")
        if self.force_unit != "N":
            raise ConfigError(f"{where}: force_unit must be N")


def load_mapping(path: str | Path | None, **overrides) -> TrackerMapping:
    """The mapping from a TOML file's [tracker] table (defaults without a file), then overrides."""
    data = load_toml(path, "tracker mapping").get("tracker", {}) if path else {}
    data.update({k: v for k, v in overrides.items() if v is not None})
    m = typed_table(TrackerMapping, data, f"{path or 'tracker mapping'}: [tracker]")
    m.check(str(path or "tracker mapping"))
    return m


def _export_text(path: Path) -> str:
    """The export's text (pbd.tomlconfig.read_text: UTF-8, a byte-order mark allowed); a file
    missing, unreadable (a directory, no permission) or not UTF-8 is a DemoFormatError."""
    try:
        return read_text(path, "tracker export")
    except ConfigError as exc:
        raise DemoFormatError(path, str(exc).removeprefix(f"{path}: ")) from None


def _number(path, line, col, cell) -> float:
    try:
        v = float(cell)
    except ValueError:
        raise DemoFormatError(path, f"not a number: {cell.strip()!r}", line, col) from None
    if not math.isfinite(v):
        raise DemoFormatError(path, f"non-finite value {cell.strip()!r}", line, col)
    return v


def read_tracker_export(path: str | Path, task: TaskGeometry, mapping: TrackerMapping, name: str | None = None,
                        rate_hz: float | None = None) -> Demonstration:
    """A demonstration from a tracker export (see the module docstring), in SI units."""
    path = Path(path)
    text = _export_text(path)
    try:
        rows = list(csv.reader(text.splitlines(), strict=True))
    except csv.Error as exc:
        raise DemoFormatError(path, f"malformed CSV: {exc}") from None
    if not rows:
        raise DemoFormatError(path, "empty file: no header", 1)
    header = [h.strip() for h in rows[0]]
    m = mapping
    needed = {"time": m.time, "body_y": m.body_y, "body_z": m.body_z, "body_theta": m.body_theta,
              "head_y": m.head_y, "head_z": m.head_z}
    for key, col in needed.items():
        if col not in header:
            raise DemoFormatError(path, f"no column {col!r} (the mapping's {key}); header has "
                                        f"{', '.join(map(repr, header))}", 1)
    wrench_cols = [h for h in header if h.startswith(("f_", "m_"))]
    supports = set(task.support_names)
    for h in wrench_cols:
        parts = h.split("_")
        if len(parts) != 3 or parts[1] not in supports or parts[2] not in ("y", "z", "x"):
            raise DemoFormatError(path, f"column {h!r} is not f_<support>_y|z or m_<support>_x for this task", 1)
    idx = {h: i for i, h in enumerate(header)}
    L, A, T = LENGTH[m.length_unit], ANGLE[m.angle_unit], TIME[m.time_unit]
    data = {k: [] for k in needed}
    wrench = {h: [] for h in wrench_cols}
    labels = [] if m.label in idx else None
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise DemoFormatError(path, f"{len(row)} fields, expected {len(header)}", n)
        for key, col in needed.items():
            data[key].append(_number(path, n, col, row[idx[col]]))
        for h in wrench_cols:
            scale = 1.0 if h.startswith("f_") else TORQUE[m.torque_unit]
            wrench[h].append(_number(path, n, h, row[idx[h]]) * scale)
        if labels is not None:
            labels.append(row[idx[m.label]].strip())
    if len(data["time"]) < 2:
        raise DemoFormatError(path, "fewer than two samples: a demonstration needs a motion", 2)
    t = np.array(data["time"]) * T
    body = np.column_stack([data["body_y"], data["body_z"]]) * L
    theta = np.array(data["body_theta"]) * A
    head = np.column_stack([data["head_y"], data["head_z"]]) * L
    line = lambda k: int(k) + 2  # noqa: E731 - data row k is file line k + 2
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise DemoFormatError(path, f"time does not increase ({t[k]:.6g} s after {t[k - 1]:.6g} s)", line(k), m.time)
    rate = rate_hz or float(1.0 / np.median(dt))
    why = rate_problem(rate, m.time_unit)
    if why:
        raise DemoFormatError(path, f"sample rate {why}", 2, m.time)
    for h, values in wrench.items():
        problem = wrench_problem(h, np.asarray(values))
        if problem:
            raise DemoFormatError(path, problem[1], line(problem[0]), h)
    # C-space box: millimetres read as metres land far outside it.
    for col, values, (lo, hi) in ((m.body_y, body[:, 0], task.limits[0]), (m.body_z, body[:, 1], task.limits[1])):
        bad = np.flatnonzero((values < lo) | (values > hi))
        if len(bad):
            k = int(bad[0])
            raise DemoFormatError(path, f"{values[k]:.6g} m is outside the task's range [{lo}, {hi}] m "
                                        f"(declared length unit {m.length_unit}: is that right?)", line(k), col)
    lo, hi = task.limits[2]
    bad = np.flatnonzero((theta < lo) | (theta > hi))
    if len(bad):
        k = int(bad[0])
        raise DemoFormatError(path, f"{theta[k]:.6g} rad is outside the task's range [{lo}, {hi}] rad "
                                    f"(declared angle unit {m.angle_unit}: is that right?)", line(k), m.body_theta)
    # The head in the body frame: along the axis it gives delta, across it must be about zero.
    R = rotation(theta)
    rel = np.einsum("nji,nj->ni", R, head - body)
    axis = np.asarray(task.head.axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    origin = np.asarray(task.head.origin, dtype=float)
    delta = (origin - rel) @ axis
    across = np.linalg.norm((origin - rel) - delta[:, None] * axis, axis=1)
    bad = np.flatnonzero(across > m.across_tolerance)
    if len(bad):
        k = int(bad[0])
        raise DemoFormatError(path, f"the head is {1e3 * across[k]:.1f} mm off the spindle axis (at most "
                                    f"{1e3 * m.across_tolerance:g} mm): are the angles really in {m.angle_unit} and the "
                                    f"lengths in {m.length_unit}?", line(k), m.head_y)
    tol = m.across_tolerance
    bad = np.flatnonzero((delta < -tol) | (delta > task.head.delta_max + tol))
    if len(bad):
        k = int(bad[0])
        raise DemoFormatError(path, f"head compression {1e3 * delta[k]:.1f} mm outside [0, "
                                    f"{1e3 * task.head.delta_max:g}] mm (declared length unit {m.length_unit}?)",
                              line(k), m.head_y)
    q = np.column_stack([body, theta, delta])
    return Demonstration(name=name or path.stem, t=t - t[0], q=q, wrench={k: np.array(v) for k, v in wrench.items()},
                         label=labels, true_q=None, true_state=None, true_noise=None, rate_hz=float(rate),
                         source="tracker", meta={"task": task.name, "tracker_export": path.name})
