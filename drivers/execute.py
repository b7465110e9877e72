"""Executing a trajectory file on the drives: pre-flight, optional approach, streaming, logs.

The log directory gets ``bus.log`` (every frame sent and received, candump -L format through
python-can's CanutilsLogWriter), ``joints.csv`` (commanded vs measured per cycle) and
``summary.json`` (duration, max following error, jitter percentiles, deadline misses, latency,
bus load, stop reason, and the clock: ``lockstep`` for virtual drives stepped with the master,
drivers.lockstep, where jitter is 0 by construction; ``wall`` otherwise).
"""

from __future__ import annotations

import csv
import json
import logging
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from drivers.arm import ArmDriver
from drivers.bus import InstrumentedBus, open_bus
from drivers.config import DrivesConfig
from drivers.errors import PreflightError
from drivers.preflight import (approach, check_bus_load, check_start, check_stream, check_trajectory, joint_columns,
                               joint_units, resample)
from drivers.streaming import Streamer, StreamResult, prepare_process
from pbd.io.atomic import replacing, write_text

log = logging.getLogger(__name__)


@dataclass
class Execution:
    result: StreamResult
    planned: np.ndarray  # the positions streamed (cycles, joints), approach included
    approach_cycles: int
    log_dir: Path | None


def prepare(traj, config: DrivesConfig) -> tuple[np.ndarray, np.ndarray]:
    """The trajectory's positions in the drives' joint order at the cycle rate, checked (every
    sample as written; at another rate, every cycle of the resampled stream too: see
    drivers.preflight); and its contact flags (none in the file: all False)."""
    P, V = joint_columns(traj.joints, traj.positions, traj.velocities, config)
    where = {"source": getattr(traj, "source", ""), "lines": getattr(traj, "lines", ()),
             "units": joint_units(traj, config.names)}
    check_trajectory(traj.t, P, config, V, **where)
    rate = config.protocol.rate_hz
    if abs(traj.rate_hz - rate) > 1e-9:
        log.info("resampling the trajectory from %g Hz to the drives' %g Hz", traj.rate_hz, rate)
        stream, _ = resample(traj.t, P, V, rate)
        check_stream(stream, traj.t, config, file_positions=P, **where)
        P = stream
    return P, np.zeros(len(P), dtype=bool)


def write_logs(log_dir: Path, res: StreamResult, names: list[str], planned_load: float) -> None:
    log_dir.mkdir(parents=True, exist_ok=True)
    with replacing(log_dir / "joints.csv") as (fh,):
        w = csv.writer(fh)
        w.writerow(["t", *(f"{n}.cmd" for n in names), *(f"{n}.meas" for n in names), "lateness_us"])
        t0 = res.t[0] if len(res.t) else 0.0
        for t, c, m, late in zip(res.t, res.commanded, res.measured, res.lateness):
            w.writerow([f"{t - t0:.6f}", *(f"{v:.9g}" for v in c), *(f"{v:.9g}" for v in m), f"{1e6 * late:.1f}"])
    summary = res.summary()
    summary["bus_load"]["planned"] = planned_load
    summary["joints"] = names
    write_text(log_dir / "summary.json", json.dumps(summary, indent=1, default=float))


def execute(traj, config: DrivesConfig, bus: can.BusABC | None = None, log_dir: Path | None = None,
            allow_approach: bool = False, hook=None, signals: bool = True, contact=None,
            listeners=(), lockstep=None, measure_timing: bool = False) -> Execution:
    """Run `traj` (a JointTrajectory) on the drives of `config` over `bus` (default: open
    config.bus). Raises PreflightError / BusLoadError before any motion. listeners: extra
    receivers of every frame (e.g. a test's capture); hook, measure_timing: see Streamer;
    lockstep: the drivers.lockstep.Lockstep of the virtual drives on the bus (VirtualDrives(...,
    lockstep=True).lockstep), to step the master with them on virtual time."""
    planned_load = check_bus_load(config)
    positions, flags = prepare(traj, config)
    if contact is not None:
        flags = np.asarray(contact, dtype=bool)
    with ExitStack() as stack:
        if bus is None:
            raw = open_bus(config.bus)
            stack.callback(raw.shutdown)
        else:
            raw = bus
        clock = None
        if lockstep is not None:
            raw = lockstep.wrap(raw, "master")
            stack.callback(raw.shutdown)  # the wrapper only: it leaves the lockstep
            clock = lockstep.master_clock()
        listeners = list(listeners)
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
            writer = can.CanutilsLogWriter(str(log_dir / "bus.log"), channel=config.bus.channel)
            stack.callback(writer.stop)
            listeners.append(writer)
        ibus = InstrumentedBus(raw, config.bus, listeners, clock)
        stack.callback(ibus.shutdown)
        policy = prepare_process(config)  # before any drive is connected: it can stall the process
        arm = stack.enter_context(ArmDriver(config, ibus, clock))
        state = arm.read_state()
        n_approach = 0
        try:
            check_start(positions[0], state.positions, config)
        except PreflightError:
            if not allow_approach:
                raise
            move = approach(state.positions, positions[0], config)
            n_approach = len(move)
            positions = np.vstack([move, positions])
            flags = np.concatenate([np.zeros(n_approach, dtype=bool), flags])
        streamer = Streamer(arm, config, hook=hook, policy=policy, measure_timing=measure_timing)
        arm.enable()
        if signals:
            with streamer.signal_handlers():
                res = streamer.run(positions, flags)
        else:
            res = streamer.run(positions, flags)
        res.planned_load = planned_load
        if log_dir is not None:
            write_logs(log_dir, res, config.names, planned_load)
    return Execution(res, positions, n_approach, log_dir)

