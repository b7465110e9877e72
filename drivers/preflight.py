"""Pre-flight: the whole trajectory is checked before a single frame is sent, and the bus load
the configuration needs is computed. Also the slow approach move offered when the trajectory
does not start where the arm is.

Method. Two checks, both against the drives config's limits [joint units, /s, /s^2, /s^3]:

1. The file as written (check_trajectory), every sample: finite values, time increasing, the
   positions within [lower, upper], the velocity columns within the velocity limits, and
   velocity, acceleration and jerk by divided differences over the file's own time stamps. The
   n-th divided difference over samples k..k+n (times n!) is a weighted mean of the n-th
   derivative over (t_k, t_k+n), so a time law within a limit gives differences within it at
   any rate; what else can push a difference past it is the rounding of the written values
   (12 significant digits, pbd.io.trajectory: at most ROUNDING |q|), which the n-th difference
   turns into at most 2^n ROUNDING max|q| / h^n (the jerk of a 1 kHz file with |q| near 3 rad:
   up to 0.04 rad/s^3 in fact, five times TOL of Panda joint 1's 7500; at 500 Hz 0.005). A
   value passes when it is within the limit times (1 + TOL) plus that rounding bound;
   positions get the rounding bound alone.
2. When the drives run at another rate than the file, the stream they get (check_stream): the
   file's time law, the cubic Hermite spline through its positions and velocities (C1, equal to
   the file at every sample), evaluated at every cycle (resample); never a choice of every n-th
   sample. Between samples the spline can overshoot (where the velocity columns disagree with
   the positions, or a limit is reached between samples), so every cycle's setpoint is checked
   again: position limits, and velocity, acceleration, jerk by finite differences at the cycle
   rate (what the drives follow), with twice the file's rounding bound. At the file's own rate
   the stream is its samples, one a cycle, checked the same way at the times they are sent
   (k / rate); and a trajectory's times must be its rate's cycles k / rate_hz (check_times: a
   file is read only so, one built in memory is held to it here).

Every rejection is a TrajectoryCheckError (a PreflightError) naming the file's line and time
("trajectory.csv line 101 (t = 0.198 s): panda_joint1 position 3.0 rad above its upper limit
2.8973"), or for the stream its rate, time, cycle and the file lines either side. Units: m for
the sidecar's gripper joint (and its mimics), rad for the other joints. Also: the first point
farther than ``start_tolerance`` from the measured position (PreflightError); the bus load
(BusLoadError).
"""

from __future__ import annotations

import math

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory
from scipy.interpolate import CubicHermiteSpline

from drivers.bus import cycle_load
from drivers.config import DrivesConfig
from drivers.errors import BusLoadError, ConfigMismatch, PreflightError
from drivers.protocol import protocol_class

TOL = 1e-6  # relative slack on the velocity, acceleration and jerk limits
ROUNDING = 5e-12  # relative rounding of a value written with 12 significant digits (half a unit in the last)
ORDERS = ((1, "velocity", "/s"), (2, "acceleration", "/s^2"), (3, "jerk", "/s^3"))


class TrajectoryCheckError(PreflightError):
    """A sample of the trajectory, as written or as the drives would get it, breaks a check.

    where: the sample(s) in words; source: the CSV ("" in memory); lines: the file lines
    concerned (1-based); t: the time [s] of the first sample concerned; cycle: the stream's
    cycle (None for the file); quantity: "position", "velocity", ...; joint, value, limit."""

    def __init__(self, where: str, what: str, *, source: str = "", lines: tuple[int, ...] = (),
                 t: float = math.nan, cycle: int | None = None, first: int = 0, quantity: str = "",
                 joint: str = "", value: float | None = None, limit: float | None = None):
        super().__init__(what, joint, first, value, limit)
        self.where, self.source, self.lines, self.t, self.cycle, self.quantity = where, source, tuple(lines), t, cycle, quantity
        self.args = (f"{where}: {what}",)


def _num(x: float) -> str:
    """x to 6 significant digits as Python writes a float (3.0, 2.8973, nan): never a numpy repr."""
    x = float(x)
    return repr(float(f"{x:.6g}")) if math.isfinite(x) else repr(x)


def joint_units(traj, names: list[str]) -> list[str]:
    """Each joint's unit: m for the sidecar's gripper joint and its mimics, rad for the others;
    "" for all when the trajectory names no gripper (in memory)."""
    gripper = traj.meta.get("gripper") if isinstance(getattr(traj, "meta", None), dict) else None
    if not isinstance(gripper, dict):
        return [""] * len(names)
    metric = {gripper.get("joint"), *(gripper.get("mimic") or [])}
    return ["m" if n in metric else "rad" for n in names]


class _FileSamples:
    """Names samples of the file: its line(s) and time(s)."""

    def __init__(self, t: np.ndarray, source: str = "", lines=()):
        self.t, self.source = t, source
        self.lines = tuple(lines) if len(lines) == len(t) else tuple(range(2, len(t) + 2))

    hint = ""

    def where(self, first: int, last: int | None = None) -> dict:
        last = first if last is None else last
        t0, t1 = _num(self.t[first]), _num(self.t[last])
        a, b = self.lines[first], self.lines[last]
        if self.source:
            text = f"{self.source} line {a} (t = {t0} s)" if a == b else f"{self.source} lines {a}-{b} (t = {t0}-{t1} s)"
        else:
            text = f"sample {first} (t = {t0} s)" if first == last else f"samples {first}-{last} (t = {t0}-{t1} s)"
        return {"where": text, "source": self.source, "lines": (a, b), "t": float(self.t[first]), "first": first,
                "hint": self.hint}


class _StreamSamples:
    """Names cycles of the resampled stream: rate, time, cycle and the file lines around it."""

    def __init__(self, rate_hz: float, file: _FileSamples, hint: str = ""):
        self.rate, self.file, self.hint = rate_hz, file, hint

    def _around(self, t: float) -> tuple[int, int]:
        ft = self.file.t
        i = int(np.clip(np.searchsorted(ft, t - 1e-9, side="left"), 0, len(ft) - 1))
        before = i if abs(ft[i] - t) < 1e-9 else max(i - 1, 0)
        return self.file.lines[before], self.file.lines[i]

    def where(self, first: int, last: int | None = None) -> dict:
        last = first if last is None else last
        t0, t1 = first / self.rate, last / self.rate
        a, b = self._around(t0)[0], self._around(t1)[1]
        name = self.file.source or "the file"
        near = f"{name} line {a}" if a == b else f"{name} lines {a}-{b}"
        cycles = f"cycle {first}" if first == last else f"cycles {first}-{last}"
        span = f"t = {_num(t0)} s" if first == last else f"t = {_num(t0)}-{_num(t1)} s"
        return {"where": f"the {self.rate:g} Hz stream at {span} ({cycles}; {near})", "source": self.file.source,
                "lines": (a, b), "t": t0, "cycle": first, "first": first, "hint": self.hint}


def check_bus_load(config: DrivesConfig) -> float:
    """The worst-case share of the bus one cycle at the configured rate needs; BusLoadError
    above bus.max_load."""
    frames = protocol_class(config.protocol.family).cycle_frames(config)
    load = cycle_load(frames, config.protocol.rate_hz, config.bus)
    if load > config.bus.max_load:
        kind = "CAN FD" if config.bus.fd else "classic CAN"
        raise BusLoadError(load, config.bus.max_load,
                           f"{len(frames)} frames a cycle at {config.protocol.rate_hz:g} Hz on {kind} at "
                           f"{config.bus.bitrate / 1e6:g} Mbit/s; lower the rate, use CAN FD or split the bus")
    return load


def joint_columns(joints: list[str], positions: np.ndarray, velocities: np.ndarray, config: DrivesConfig):
    """The trajectory's columns in the drives config's joint order."""
    missing = [n for n in config.names if n not in joints]
    extra = [n for n in joints if n not in config.names]
    if missing or extra:
        raise ConfigMismatch(f"trajectory joints and drives config differ: missing {missing}, not driven {extra}")
    idx = [joints.index(n) for n in config.names]
    return positions[:, idx], velocities[:, idx]


def stream_times(t_end: float, rate_hz: float) -> np.ndarray:
    """The cycle instants k / rate_hz [s] up to t_end, the last one at t_end (a shorter last cycle)."""
    tt = np.arange(int(np.floor(t_end * rate_hz + 1e-9)) + 1) / rate_hz
    if tt[-1] < t_end - 1e-12:
        tt = np.append(tt, tt[-1] + 1.0 / rate_hz)
    return np.minimum(tt, t_end)


def resample(t: np.ndarray, positions: np.ndarray, velocities: np.ndarray, rate_hz: float):
    """Samples at rate_hz [Hz] by cubic Hermite interpolation of positions and velocities (the
    file's time law evaluated at every cycle; no sample is skipped over, see the module header)."""
    if len(t) < 2:
        return positions.copy(), velocities.copy()
    spline = CubicHermiteSpline(t, positions, velocities, axis=0)
    tt = stream_times(float(t[-1]), rate_hz)
    return spline(tt), spline(tt, 1)


def _rounding(positions: np.ndarray) -> np.ndarray:
    """Per joint, the most the written file's rounding can move a value [joint units]."""
    return ROUNDING * np.nanmax(np.abs(positions), axis=0, initial=1.0)


def _fail(at: dict, what: str, **kw):
    raise TrajectoryCheckError(at.pop("where"), what + at.pop("hint"), **at, **kw)


def _check_positions(P: np.ndarray, samples, config: DrivesConfig, units: list[str], slack: np.ndarray) -> None:
    names = config.names
    for side, bound, beyond in (("lower", config.limits("lower"), lambda v, b: v < b - slack),
                                ("upper", config.limits("upper"), lambda v, b: v > b + slack)):
        bad = np.argwhere(beyond(P, bound))
        if len(bad):
            k, j = map(int, bad[0])
            word = "below" if side == "lower" else "above"
            _fail(samples.where(k), f"{names[j]} position {_num(P[k, j])} {units[j]} {word} its {side} limit "
                                    f"{_num(bound[j])}".replace("  ", " "),
                  quantity="position", joint=names[j], value=float(P[k, j]), limit=float(bound[j]))


def _check_differences(t: np.ndarray, P: np.ndarray, samples, config: DrivesConfig, units: list[str],
                       rounding: np.ndarray, how: str) -> None:
    """Velocity, acceleration, jerk by divided differences over the times t (n! f[t_k..t_k+n])."""
    names = config.names
    d = P
    h = float(np.min(np.diff(t))) if len(t) > 1 else 1.0
    for order, key, per in ORDERS:
        if len(P) <= order:
            return
        d = order * np.diff(d, axis=0) / (t[order:] - t[:-order])[:, None]
        lim = config.limits(key)
        allowed = lim * (1 + TOL) + 2 ** order * rounding / h ** order
        with np.errstate(invalid="ignore"):
            over = np.argwhere(np.abs(d) > allowed)
        if len(over):
            k, j = map(int, over[0])
            unit = f" {units[j]}{per}" if units[j] else ""
            _fail(samples.where(k, k + order), f"{names[j]} {key} {_num(d[k, j])}{unit} ({how}) beyond its limit "
                                               f"+-{_num(lim[j])}",
                  quantity=key, joint=names[j], value=float(d[k, j]), limit=float(lim[j]))


def check_trajectory(t: np.ndarray, positions: np.ndarray, config: DrivesConfig, velocities: np.ndarray | None = None,
                     source: str = "", lines=(), units: list[str] | None = None) -> None:
    """Every sample of the trajectory as written (columns in the config's joint order): finite,
    time increasing, positions, velocity columns, and divided differences over its own time
    stamps within the drives' limits; else TrajectoryCheckError naming the file line and time."""
    names = config.names
    units = units or [""] * len(names)
    t = np.asarray(t, dtype=float)
    samples = _FileSamples(t, source, lines)
    if not np.all(np.isfinite(t)):
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        _fail(samples.where(k), f"time is {_num(t[k])}", quantity="time", value=float(t[k]))
    for what, values in (("position", positions), ("velocity", velocities)):
        if values is None:
            continue
        bad = np.argwhere(~np.isfinite(values))
        if len(bad):
            k, j = map(int, bad[0])
            _fail(samples.where(k), f"{names[j]} {what} is {_num(values[k, j])}", quantity=what, joint=names[j],
                  value=float(values[k, j]))
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0]) + 1
        _fail(samples.where(k), f"time {_num(t[k])} s is not after the previous sample's {_num(t[k - 1])} s",
              quantity="time", value=float(t[k]), limit=float(t[k - 1]))
    rounding = _rounding(positions)
    _check_positions(positions, samples, config, units, rounding + 1e-12)
    if velocities is not None:
        lim = config.limits("velocity")
        over = np.argwhere(np.abs(velocities) > lim * (1 + TOL) + ROUNDING * np.abs(velocities))
        if len(over):
            k, j = map(int, over[0])
            unit = f" {units[j]}/s" if units[j] else ""
            _fail(samples.where(k), f"{names[j]} velocity {_num(velocities[k, j])}{unit} (column {names[j]}.v) "
                                    f"beyond its limit +-{_num(lim[j])}",
                  quantity="velocity", joint=names[j], value=float(velocities[k, j]), limit=float(lim[j]))
    _check_differences(t, positions, samples, config, units, rounding, "divided differences of the file")


def check_times(t: np.ndarray, rate_hz: float, source: str = "", lines=()) -> None:
    """The trajectory's times are its cycles k / rate_hz from 0 (as pbd.io.trajectory requires
    of a file, to the same 1 us), else TrajectoryCheckError naming the first sample off them. At
    the drives' rate the samples go out one a cycle, at k / rate_hz whatever their t says: a
    trajectory in memory declaring 250 Hz with samples 8 ms apart would run at twice its speed
    and four times its accelerations, which checks over its own t would not see."""
    t = np.asarray(t, dtype=float)
    k = np.arange(len(t))
    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero(~(np.abs(t - k / rate_hz) <= 1e-6 + 1e-9 * k))
    if len(bad):
        i = int(bad[0])
        samples = _FileSamples(t, source, lines)
        _fail(samples.where(i), f"time {_num(t[i])} s is not sample {i} of {rate_hz:g} Hz ({_num(i / rate_hz)} s): "
                                f"samples must be 1/rate_hz = {_num(1 / rate_hz)} s apart from 0",
              quantity="time", value=float(t[i]), limit=float(i / rate_hz))


def check_stream(positions: np.ndarray, file_t: np.ndarray, config: DrivesConfig, source: str = "", lines=(),
                 units: list[str] | None = None, file_positions: np.ndarray | None = None,
                 resampled: bool = True) -> None:
    """The stream the drives get, one setpoint a cycle at the drives' rate (resampled: the
    file's time law evaluated at every cycle; else the file's samples themselves): positions and
    finite differences at the cycle rate, k / rate_hz, within the limits; else
    TrajectoryCheckError naming its time, cycle and the file lines around it."""
    rate = config.protocol.rate_hz
    units = units or [""] * len(config.names)
    hint = (f"; the file's time law resampled for the drives: retarget at --rate {rate:g} to plan for them" if resampled
            else f"; the file's samples sent one a cycle at {rate:g} Hz")
    samples = _StreamSamples(rate, _FileSamples(np.asarray(file_t, dtype=float), source, lines), hint)
    rounding = 2 * _rounding(positions if file_positions is None else file_positions)
    _check_positions(positions, samples, config, units, rounding + 1e-12)
    t = np.arange(len(positions)) / rate
    _check_differences(t, positions, samples, config, units, rounding, f"finite differences at {rate:g} Hz")


def check_start(first: np.ndarray, measured: np.ndarray, config: DrivesConfig) -> None:
    gap = np.abs(np.asarray(first) - np.asarray(measured))
    tol = config.stream.start_tolerance
    if np.any(gap > tol):
        j = int(np.argmax(gap - tol))
        raise PreflightError("the first point is far from the measured position", config.names[j], 0,
                             float(gap[j]), tol,
                             hint=f"run with --approach to move there first at {100 * config.stream.approach_speed:g} % "
                                  f"of the limits")


def approach(measured: np.ndarray, target: np.ndarray, config: DrivesConfig) -> np.ndarray:
    """A slow Ruckig move from rest at `measured` to rest at `target`, sampled at the cycle rate
    (approach_speed times the velocity, acceleration and jerk limits)."""
    n = len(measured)
    f = config.stream.approach_speed
    inp = InputParameter(n)
    inp.current_position, inp.target_position = list(map(float, measured)), list(map(float, target))
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * n
    inp.max_velocity = list(f * config.limits("velocity"))
    inp.max_acceleration = list(f * config.limits("acceleration"))
    inp.max_jerk = list(f * config.limits("jerk"))
    traj = Trajectory(n)
    if Ruckig(n).calculate(inp, traj) not in (Result.Working, Result.Finished):
        raise PreflightError("no approach move found")
    rate = config.protocol.rate_hz
    tt = np.arange(int(np.ceil(traj.duration * rate)) + 1) / rate
    return np.array([traj.at_time(min(t, traj.duration))[0] for t in tt])
