"""How closely the MIT-mode DBC decodes an execution log: a run's bus.log decoded with cantools
(drivers/data/mit.dbc, or --dbc) against its joints.csv, per signal the largest difference in
the codec's quantisation steps ((max - min) / (2^bits - 1) of that field, motor units).

    pbd run --out /tmp/r
    pbd execute /tmp/r/trajectory.csv --drives config/drives/panda_mit.toml --log /tmp/r/mit
    python tools/eval_mit_dbc.py /tmp/r/mit [--drives DRIVES.toml] [--dbc MIT.dbc] [--json]

Method. The frames are read with python-can's LogReader and decoded with cantools' strict
decoder; a command frame is one whose torque field is no special frame's name (the DBC names
enable, disable, set zero and clear error there). Each joints.csv row (time t [s], on the log's
time base in lockstep, drivers.execute) pairs with:
- per joint the command frame sent at t: Position against the row's commanded position, Kp and
  Kd against the config's kp and kd (pbd execute streams no contact flags), Torque against 0
  (no feed-forward), Velocity against the commanded positions' difference to the row before
  times the rate (the master's velocity feed-forward; from the second row on);
- per joint the last reply before t: Position against the row's measured position (what the
  master had read when the cycle began).
Joint values go to motor units through the config (motor = direction * scale * joint + offset),
where the steps are. A log written on the wall clock has no such time base: use a lockstep one.
Also counted: the frames, those cantools decodes, those with an id the DBC lacks, the special
frames by name, and the rows that lack a command frame of some joint at their time.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

import can
import cantools
import numpy as np
from cantools.database.namedsignalvalue import NamedSignalValue

from drivers.config import load_drives_config
from drivers.mit import codec
from drivers.mit.dbc import SHIPPED, command_fields, reply_fields

DRIVES = Path(__file__).resolve().parent.parent / "config" / "drives" / "panda_mit.toml"
SAME_TIME = 1e-7  # [s] a frame this close to a row's t was sent at it (the log has microseconds)


def decode_log(bus_log: Path, db) -> tuple[list[tuple[float, int, dict]], Counter]:
    """Every frame of `bus_log` (candump -L) as (t [s], CAN id, cantools' decoded signals, choices
    named), and counts: frames, decoded, unknown ids (not in the DBC)."""
    known = {m.frame_id for m in db.messages}
    frames, counts = [], Counter()
    for msg in can.LogReader(str(bus_log)):
        counts["frames"] += 1
        if msg.arbitration_id not in known:
            counts["unknown_id"] += 1
            continue
        frames.append((msg.timestamp, msg.arbitration_id, db.decode_message(msg.arbitration_id, msg.data)))
        counts["decoded"] += 1
    return frames, counts


def read_rows(joints_csv: Path, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """joints.csv: t [s], commanded and measured positions (rows, joints) [joint units]."""
    with joints_csv.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["t"]) for r in rows])
    cmd = np.array([[float(r[f"{n}.cmd"]) for n in names] for r in rows])
    meas = np.array([[float(r[f"{n}.meas"]) for n in names] for r in rows])
    return t, cmd.reshape(len(t), len(names)), meas.reshape(len(t), len(names))


def _series(frames, frame_id: int, commands: bool):
    """The frames of one id in time order: times [s] and decoded signals (commands: without the
    special frames)."""
    out = [(t, d) for t, i, d in frames if i == frame_id
           and not (commands and isinstance(d["Torque"], NamedSignalValue))]
    return np.array([t for t, _ in out]), [d for _, d in out]


def _steps(r) -> dict[str, float]:
    step = {f"command.{f.name}": f.factor for f in command_fields(r)}
    step.update({f"reply.{f.name}": f.factor for f in reply_fields(r)})
    return step


def _largest(got: list[float], want: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(got, dtype=float) - want), initial=0.0))


def command_errors(frames, j, k: int, t: np.ndarray, cmd: np.ndarray, p) -> tuple[dict[str, float], np.ndarray]:
    """Joint j's (column k's) command frames at the rows' times against the rows: the largest
    |decoded - expected| per signal [motor units], and which rows have no command frame of j."""
    ts, sent = _series(frames, j.node_id, commands=True)
    at = np.searchsorted(ts, t - SAME_TIME)
    found = (at < len(ts)) & (np.abs(ts[np.minimum(at, len(ts) - 1)] - t) < SAME_TIME)
    rows, at = np.flatnonzero(found), at[found]
    motor = j.to_motor(cmd[:, k])
    want = {"Position": motor[rows], "Kp": np.full(len(at), p.kp), "Kd": np.full(len(at), p.kd),
            "Torque": np.zeros(len(at))}
    errors = {name: _largest([sent[i][name] for i in at], value) for name, value in want.items()}
    later = rows > 0  # the velocity feed-forward: the difference to the row before, times the rate
    errors["Velocity"] = _largest([sent[i]["Velocity"] for i in at[later]],
                                  (motor[rows[later]] - motor[rows[later] - 1]) * p.rate_hz)
    return errors, ~found


def reply_error(frames, j, k: int, t: np.ndarray, meas: np.ndarray) -> float:
    """Joint j's (column k's) last reply before each row's time against the row's measured
    position: the largest |decoded - measured| [motor units]."""
    rts, answered = _series(frames, codec.REPLY_BASE + j.node_id, commands=False)
    before = np.searchsorted(rts, t - SAME_TIME) - 1
    seen = before >= 0
    return _largest([answered[i]["Position"] for i in before[seen]], j.to_motor(meas[seen, k]))


def compare(exec_dir: Path, config, db) -> dict:
    """The largest |decoded - joints.csv| per signal in quantisation steps (max over joints and
    rows), the counts, and the steps [motor units]."""
    frames, counts = decode_log(exec_dir / "bus.log", db)
    t, cmd, meas = read_rows(exec_dir / "joints.csv", config.names)
    step = _steps(config.protocol.mit)
    worst: dict[str, float] = defaultdict(float)
    missing = np.zeros(len(t), dtype=bool)
    for k, j in enumerate(config.joints):
        errors, lacking = command_errors(frames, j, k, t, cmd, config.protocol)
        errors = {f"command.{name}": e for name, e in errors.items()}
        errors["reply.Position"] = reply_error(frames, j, k, t, meas)
        for name, e in errors.items():
            worst[name] = max(worst[name], e)
        missing |= lacking
    specials = Counter(str(d["Torque"]) for _, i, d in frames
                       if i < codec.REPLY_BASE and isinstance(d["Torque"], NamedSignalValue))
    return {"steps": {name: worst[name] / step[name] for name in sorted(worst)},
            "step": {name: step[name] for name in sorted(worst)},
            "counts": {**counts, "rows": len(t), "rows_without_command": int(missing.sum()),
                       "special": dict(specials)}}


def _table(result: dict) -> str:
    lines = [f"{'signal':<18} {'max |diff| [steps]':>19} {'step [motor units]':>19}"]
    for name, steps in result["steps"].items():
        lines.append(f"{name:<18} {steps:>19.4g} {result['step'][name]:>19.6g}")
    c = result["counts"]
    lines.append(f"frames {c['frames']}, decoded {c.get('decoded', 0)}, unknown ids {c.get('unknown_id', 0)}, "
                 f"rows {c['rows']} ({c['rows_without_command']} without a command frame), special frames "
                 + ", ".join(f"{k} {v}" for k, v in sorted(c["special"].items())))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log_dir", help="an execution log directory (bus.log, joints.csv) on MIT-mode drives")
    parser.add_argument("--drives", default=str(DRIVES), help="the drives config of the run")
    parser.add_argument("--dbc", default=str(SHIPPED), help="the DBC (default: the shipped drivers/data/mit.dbc)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args(argv)
    result = compare(Path(args.log_dir), load_drives_config(args.drives), cantools.database.load_file(args.dbc))
    print(json.dumps(result, indent=1) if args.json else _table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
