"""Pre-flight: the whole trajectory is checked before a single frame is sent, and the bus load
the configuration needs is computed. Also the slow approach move offered when the trajectory
does not start where the arm is.

Checks, each a PreflightError naming the joint, the sample and the value against its limit:
non-finite value; non-increasing time; position, velocity, acceleration and jerk limits of the
drives config (finite differences at the cycle rate); the first point farther than
``start_tolerance`` from the measured position. The bus load check raises BusLoadError.
"""

from __future__ import annotations

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory
from scipy.interpolate import CubicHermiteSpline

from drivers.bus import cycle_load
from drivers.config import DrivesConfig
from drivers.errors import BusLoadError, ConfigMismatch, PreflightError
from drivers.protocol import protocol_class

TOL = 1e-6  # relative slack on limits (rounding of the written file)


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


def resample(t: np.ndarray, positions: np.ndarray, velocities: np.ndarray, rate_hz: float):
    """Samples at rate_hz [Hz] by cubic Hermite interpolation of positions and velocities."""
    if len(t) < 2:
        return positions.copy(), velocities.copy()
    spline = CubicHermiteSpline(t, positions, velocities, axis=0)
    tt = np.arange(int(np.floor(t[-1] * rate_hz + 1e-9)) + 1) / rate_hz
    if tt[-1] < t[-1] - 1e-12:
        tt = np.append(tt, tt[-1] + 1.0 / rate_hz)
    tt = np.minimum(tt, t[-1])
    return spline(tt), spline(tt, 1)


def check_trajectory(t: np.ndarray, positions: np.ndarray, config: DrivesConfig) -> None:
    """Non-finite values, time order, and every limit of the drives config."""
    names = config.names
    bad = np.argwhere(~np.isfinite(positions))
    if len(bad):
        k, j = bad[0]
        raise PreflightError("non-finite value", names[j], int(k), float(positions[k, j]))
    if not np.all(np.isfinite(t)):
        raise PreflightError("non-finite time", sample=int(np.flatnonzero(~np.isfinite(t))[0]))
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise PreflightError("non-increasing time", sample=k, value=float(t[k]), limit=float(t[k - 1]))
    lo, hi = config.limits("lower"), config.limits("upper")
    b = np.argwhere(positions < lo - 1e-12)
    if len(b):
        k, j = b[0]
        raise PreflightError("below the lower position limit", names[j], int(k), float(positions[k, j]), float(lo[j]))
    b = np.argwhere(positions > hi + 1e-12)
    if len(b):
        k, j = b[0]
        raise PreflightError("above the upper position limit", names[j], int(k), float(positions[k, j]), float(hi[j]))
    rate = config.protocol.rate_hz
    h = 1.0 / rate
    for order, key in ((1, "velocity"), (2, "acceleration"), (3, "jerk")):
        if len(positions) <= order:
            break
        d = np.abs(np.diff(positions, order, axis=0)) / h ** order
        lim = config.limits(key)
        over = np.argwhere(d > lim * (1 + TOL))
        if len(over):
            k, j = over[0]
            raise PreflightError(f"{key} limit (finite differences at {rate:g} Hz)", names[j], int(k), float(d[k, j]),
                                 float(lim[j]))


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
