"""The joint trajectory format ``pbd-trajectory/1`` (../shared/spec/formats.md): writer and reader.

CSV: ``t`` [s] in uniform steps of 1 / rate_hz from 0, one position column per joint in
``joints`` order [rad or m], then one ``<joint>.v`` velocity column per joint. Sidecar JSON with
the same stem: format, rate_hz, joints, robot, limits, task_frame, grasp, gripper, source_plan
(and ``samples``, the number of data lines, as for demonstrations). Files are written to
temporary names and renamed, so a failed run never leaves a half-written trajectory.

The reader takes UTF-8 (a byte-order mark is allowed) and counts lines as editors do (at "\n";
the header is line 1, so without blank lines sample i is line i + 2; each sample's line is kept
in ``JointTrajectory.lines``). Whatever the bytes, a bad file is a TrajectoryFormatError naming
the file, the line, the column and why; never another exception.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pbd.errors import TrajectoryFormatError
from pbd.io.atomic import replacing
from pbd.io.jsonio import read_json

FORMAT = "pbd-trajectory/1"


@dataclass
class JointTrajectory:
    """t (n,) [s]; positions, velocities (n, n_joints) [rad or m, per s]; meta: the sidecar fields;
    source: the CSV it was read from ("" in memory); lines: each sample's 1-based line in it."""

    joints: list
    rate_hz: float
    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    meta: dict = field(default_factory=dict)
    source: str = ""
    lines: tuple[int, ...] = ()

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0


def stem_paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    base = p.with_suffix("") if p.suffix.lower() in (".csv", ".json") else p
    return base.with_suffix(".csv"), base.with_suffix(".json")


def write_trajectory(traj: JointTrajectory, path: str | Path) -> tuple[Path, Path]:
    """Write CSV + sidecar; returns their paths. Refuses non-finite values (nothing is written)."""
    csv_path, json_path = stem_paths(path)
    data = np.column_stack([traj.t, traj.positions, traj.velocities])
    if not np.all(np.isfinite(data)):
        raise ValueError("trajectory holds a non-finite value; not written")
    header = ",".join(["t", *traj.joints, *(f"{j}.v" for j in traj.joints)])
    meta = {"format": FORMAT, "rate_hz": float(traj.rate_hz), "joints": list(traj.joints), **traj.meta,
            "samples": int(len(traj.t))}
    with replacing(csv_path, json_path) as (fh, side):
        np.savetxt(fh, data, delimiter=",", header=header, comments="", fmt="%.12g")
        side.write(json.dumps(meta, indent=1, allow_nan=False))
    return csv_path, json_path


def read_trajectory(path: str | Path) -> JointTrajectory:
    """Read and check a trajectory; a bad file raises TrajectoryFormatError naming file, line,
    column and reason."""
    csv_path, json_path = stem_paths(path)
    meta = read_json(json_path, lambda reason, line=None: TrajectoryFormatError(json_path, reason, line),
                     "sidecar JSON")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise TrajectoryFormatError(json_path, f"format is {_shown(meta.get('format') if isinstance(meta, dict) else None)}"
                                               f", expected {json.dumps(FORMAT)}")
    joints = meta.get("joints")
    if not isinstance(joints, list) or not joints or not all(isinstance(j, str) and j for j in joints):
        raise TrajectoryFormatError(json_path, "'joints' must be a non-empty list of joint names")
    if len(set(joints)) != len(joints):
        raise TrajectoryFormatError(json_path, "'joints' names a joint twice")
    rate = meta.get("rate_hz")  # a JSON number: not true (1.0 to float()), not a string
    rate = float(rate) if isinstance(rate, (int, float)) and not isinstance(rate, bool) else math.nan
    if not (math.isfinite(rate) and rate > 0):
        raise TrajectoryFormatError(json_path, f"'rate_hz' must be a positive number, got {_shown(meta.get('rate_hz'))}")
    lines = [line.removesuffix("\r") for line in _text(csv_path, "trajectory CSV").split("\n")]
    if lines[-1] == "":
        lines.pop()  # the newline that ends the last line
    expected = ["t", *joints, *(f"{j}.v" for j in joints)]
    if not lines:
        raise TrajectoryFormatError(csv_path, "empty file: no header", 1)
    header = [h.strip() for h in lines[0].split(",")]
    if header != expected:
        missing = [h for h in expected if h not in header]
        extra = [h for h in header if h not in expected]
        why = (f"missing {missing}" if missing else "") + ("; " if missing and extra else "") + \
              (f"unexpected {extra}" if extra else "")
        raise TrajectoryFormatError(csv_path, f"header must be t, the joints, then <joint>.v in the sidecar's order "
                                              f"({why or 'wrong order'})", 1)
    rows, numbers = [], []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        numbers.append(n)
        cells = line.split(",")
        if len(cells) != len(expected):
            raise TrajectoryFormatError(csv_path, f"{len(cells)} fields, expected {len(expected)}", n)
        row = []
        for col, cell in zip(expected, cells):
            try:
                value = float(cell)
            except ValueError:
                raise TrajectoryFormatError(csv_path, f"not a number: {cell.strip()!r}", n, col) from None
            if not math.isfinite(value):
                raise TrajectoryFormatError(csv_path, f"non-finite value {cell.strip()!r}", n, col)
            row.append(value)
        rows.append(row)
    if not rows:
        raise TrajectoryFormatError(csv_path, "no samples", 2)
    samples = meta.get("samples")
    if samples is not None and (isinstance(samples, bool) or not isinstance(samples, int)):
        raise TrajectoryFormatError(json_path, f"'samples' must be the number of data lines, got {_shown(samples)}")
    if samples is not None and samples != len(rows):
        raise TrajectoryFormatError(csv_path, f"{len(rows)} samples but the sidecar records {samples} "
                                              f"(truncated or padded copy?)")
    data = np.array(rows)
    t = data[:, 0]
    k = np.arange(len(t))
    bad = np.flatnonzero(np.abs(t - k / rate) > 1e-6 + 1e-9 * k)
    if len(bad):
        i = int(bad[0])
        raise TrajectoryFormatError(csv_path, f"t = {float(t[i]):.9g} but samples must be 1/rate_hz = {1 / rate:g} s "
                                              f"apart from 0 (expected {i / rate:g})", numbers[i], "t")
    n = len(joints)
    extra = {k_: v for k_, v in meta.items() if k_ not in ("format", "rate_hz", "joints", "samples")}
    return JointTrajectory(list(joints), rate, t, data[:, 1:1 + n], data[:, 1 + n:], extra, str(csv_path),
                           tuple(numbers))


def _shown(value, most: int = 40) -> str:
    """A sidecar value as JSON writes it, cut to `most` characters."""
    text = json.dumps(value)
    return text if len(text) <= most else text[:most] + "..."


def _text(path: Path, what: str) -> str:
    """The file's text (UTF-8, a byte-order mark dropped); TrajectoryFormatError if it cannot be read."""
    try:
        return path.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise TrajectoryFormatError(path, f"{what} not found (no such file)") from None
    except UnicodeDecodeError as exc:
        line = path.read_bytes()[:exc.start].count(b"\n") + 1
        raise TrajectoryFormatError(path, f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start})",
                                    line) from None
    except OSError as exc:
        raise TrajectoryFormatError(path, f"cannot read the {what} ({exc.strerror or exc})") from None
