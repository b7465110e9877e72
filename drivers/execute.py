"""Executing a trajectory file on the drives: pre-flight, optional approach, streaming, logs.

The log directory gets ``bus.log`` (every frame sent and received, candump -L format through
python-can's CanutilsLogWriter), ``joints.csv`` (commanded vs measured per cycle; ``t`` [s] from
the first cycle on the wall clock, from the first frame in lockstep) and ``summary.json`` (StreamResult.summary: duration, following error, stop
reason, the clock, jitter, deadline misses, latency, bus load). Which time they are on depends
on the clock:

- ``wall`` (drives on a real bus, the timing mode): bus.log has the frames' python-can
  timestamps (the system clock), the timing figures are measurements;
- ``lockstep`` (virtual drives stepped with the master, drivers.lockstep): nothing is measured,
  virtual time moves one period per cycle. bus.log and joints.csv are on one time base: virtual
  time [s] from the first frame on the bus (the set-up's first, sent before the first cycle: no
  time is negative, as can-utils' canplayer needs), a frame the master sent
  at the time it was sent, a frame it received at the time its clock gives it (the answer
  delay after the cycle), written in time order; the cycles' setpoint frames are at joints.csv's
  ``t``. joints.csv's ``lateness_us`` is empty and summary.json's timing figures are null with
  the reason (``not_measured``); the measured bus load is the wire time (worst-case stuffing,
  drivers.bus.frame_time) of the frames on virtual time between the first and the last cycle
  over that time, i.e. what the streaming cycles put on the wire, without the set-up frames
  that take no virtual time.
"""

from __future__ import annotations

import copy
import csv
import heapq
import itertools
import json
import logging
import threading
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from drivers.arm import ArmDriver
from drivers.bus import BusConfig, InstrumentedBus, frame_time, open_bus
from drivers.config import DrivesConfig
from drivers.errors import PreflightError, TimingModeRefused
from drivers.preflight import (approach, check_bus_load, check_start, check_stream, check_times, check_trajectory,
                               joint_columns, joint_units, resample)
from drivers.lockstep import SLACK
from drivers.streaming import Streamer, StreamResult, prepare_process
from pbd.io.atomic import replacing, write_text

log = logging.getLogger(__name__)

SAME_RATE = 1e-9  # [Hz] a trajectory's rate this close to the drives' is theirs: not resampled


@dataclass
class Execution:
    result: StreamResult
    planned: np.ndarray  # the positions streamed (cycles, joints), approach included
    approach_cycles: int
    log_dir: Path | None


def prepare(traj, config: DrivesConfig) -> tuple[np.ndarray, np.ndarray]:
    """The trajectory's positions in the drives' joint order at the cycle rate, checked: its
    times on its own rate (k / rate_hz, check_times), every sample as written, and the stream
    the drives get, at the times it is sent (k / the drives' rate: the resampled stream at
    another rate, the samples themselves at that rate; see drivers.preflight); and its contact
    flags (none in the file: all False)."""
    P, V = joint_columns(traj.joints, traj.positions, traj.velocities, config)
    where = {"source": getattr(traj, "source", ""), "lines": getattr(traj, "lines", ()),
             "units": joint_units(traj, config.names)}
    check_times(traj.t, traj.rate_hz, where["source"], where["lines"])
    check_trajectory(traj.t, P, config, V, **where)
    rate = config.protocol.rate_hz
    resampled = abs(traj.rate_hz - rate) > SAME_RATE
    if resampled:
        log.info("resampling the trajectory from %g Hz to the drives' %g Hz", traj.rate_hz, rate)
        stream, _ = resample(traj.t, P, V, rate)
    else:
        stream = P
    check_stream(stream, traj.t, config, file_positions=P, resampled=resampled, **where)
    return stream, np.zeros(len(stream), dtype=bool)


class LockstepFrames(can.Listener):
    """Every frame the master sends or receives in lockstep, on virtual time: the wire time
    per virtual instant (for the bus load of the streaming cycles, load()) and, given a
    writer (a CanutilsLogWriter), the log on joints.csv's time base (the module's docstring).

    clock: the master's LockstepClock; a sent frame (is_rx False) is at now(), a received one
    at monotonic() (the answer delay after the cycle). Frames are noted in the order the
    threads get to them, an answer possibly before the rest of its cycle's frames: they are
    held until virtual time has passed them, then written in time order (the order noted among
    equal times), each a copy with its timestamp [s] from the origin: virtual time when the
    first frame was noted (no frame noted is earlier: a sent one is at now(), an answer later,
    and virtual time never goes back), joints.csv's origin too. stop() writes what is held and
    closes the writer."""

    def __init__(self, clock, bus: BusConfig, writer: can.Listener | None = None):
        self.clock, self.bus, self.writer = clock, bus, writer
        self.origin: float | None = None
        self._wire: dict[int, float] = {}  # [ns] virtual time -> wire time [s] of its frames
        self._held: list = []  # heap of (time, order, message)
        self._order = itertools.count()
        self._lock = threading.Lock()  # frames come from the receiving thread and the streaming one

    def on_message_received(self, msg: can.Message) -> None:
        t = self.clock.monotonic(msg.timestamp) if msg.is_rx else self.clock.now()
        with self._lock:
            if self.origin is None:
                self.origin = self.clock.now()
            if not msg.is_error_frame:
                key = round(1e9 * t)
                self._wire[key] = self._wire.get(key, 0.0) + frame_time(len(msg.data), self.bus, msg.is_fd,
                                                                        msg.is_extended_id)
            if self.writer is not None:
                heapq.heappush(self._held, (t, next(self._order), msg))
                self._flush(self.clock.now())

    def start(self, t0: float) -> None:
        """The first cycle's time [s, virtual] (the origin if no frame came before it)."""
        with self._lock:
            if self.origin is None:
                self.origin = t0
            self._flush(self.clock.now())

    def _flush(self, until: float) -> None:
        """Write the held frames up to `until` [s, virtual]: no frame noted later is earlier."""
        if self.origin is None:
            return
        while self._held and self._held[0][0] <= until + SLACK:
            t, _, msg = heapq.heappop(self._held)
            out = copy.copy(msg)
            out.timestamp = t - self.origin
            self.writer.on_message_received(out)

    def load(self, t0: float, t1: float) -> float:
        """The wire time of the frames on virtual time in [t0, t1) [s] as a share of t1 - t0
        (nan if t1 <= t0)."""
        if not t1 > t0 + SLACK:
            return float("nan")
        lo, hi = round(1e9 * t0), round(1e9 * t1)
        with self._lock:
            wire = sum(w for k, w in self._wire.items() if lo <= k < hi)
        return wire / (t1 - t0)

    def stop(self) -> None:
        if self.writer is None:
            return
        with self._lock:
            self._flush(float("inf"))
        self.writer.stop()


def write_logs(log_dir: Path, res: StreamResult, names: list[str], planned_load: float,
               origin: float | None = None) -> None:
    """joints.csv and summary.json (bus.log is written while streaming); joints.csv's t [s] from
    origin (the clock's time; default the first cycle's); lateness_us is empty in lockstep (not
    measured)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    timed = res.clock != "lockstep"
    with replacing(log_dir / "joints.csv") as (fh,):
        w = csv.writer(fh)
        w.writerow(["t", *(f"{n}.cmd" for n in names), *(f"{n}.meas" for n in names), "lateness_us"])
        t0 = origin if origin is not None else res.t[0] if len(res.t) else 0.0
        for t, c, m, late in zip(res.t, res.commanded, res.measured, res.lateness):
            w.writerow([f"{t - t0:.6f}", *(f"{v:.9g}" for v in c), *(f"{v:.9g}" for v in m),
                        f"{1e6 * late:.1f}" if timed else ""])
    summary = res.summary()
    summary["bus_load"]["planned"] = planned_load
    summary["joints"] = names
    write_text(log_dir / "summary.json", json.dumps(summary, indent=1, default=float))


# measure_timing is for benchmarks only: python-can's virtual bus (the virtual drives) and
# python-can-remote's (tools/bench_streaming.py's bridge to them); interface name -> the module
# its bus class is in
BENCHMARK_BUSES = {"virtual": "can.interfaces.virtual", "remote": "can_remote"}


def check_benchmark_bus(config: DrivesConfig, bus: can.BusABC | None = None) -> None:
    """TimingModeRefused unless the bus (config.bus's interface and, given, the bus object
    itself) is one of BENCHMARK_BUSES: on drives that move an arm the watchdogs stop."""
    interface = config.bus.interface
    if interface not in BENCHMARK_BUSES:
        raise TimingModeRefused(f"the {interface} bus '{config.bus.channel}'", tuple(BENCHMARK_BUSES))
    if bus is not None:
        module = type(bus).__module__
        want = BENCHMARK_BUSES[interface]
        if not (module == want or module.startswith(want + ".")):
            raise TimingModeRefused(f"a {type(bus).__name__} ({module}) given as the {interface} bus",
                                    tuple(BENCHMARK_BUSES))


def execute(traj, config: DrivesConfig, bus: can.BusABC | None = None, log_dir: Path | None = None,
            allow_approach: bool = False, hook=None, signals: bool = True, contact=None,
            listeners=(), lockstep=None, measure_timing: bool = False) -> Execution:
    """Run `traj` (a JointTrajectory) on the drives of `config` over `bus` (default: open
    config.bus). Raises PreflightError / BusLoadError before any motion. listeners: extra
    receivers of every frame (e.g. a test's capture); hook, measure_timing: see Streamer
    (measure_timing only on a benchmark's bus, check_benchmark_bus, else TimingModeRefused);
    lockstep: the drivers.lockstep.Lockstep of the virtual drives on the bus (VirtualDrives(...,
    lockstep=True).lockstep), to step the master with them on virtual time."""
    if measure_timing:
        check_benchmark_bus(config, bus)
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
        writer = frames = None
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
            writer = can.CanutilsLogWriter(str(log_dir / "bus.log"), channel=config.bus.channel)
        if clock is not None:  # lockstep: the log and the bus load on virtual time
            frames = writer = LockstepFrames(clock, config.bus, writer)
        if writer is not None:
            stack.callback(writer.stop)
            listeners.append(writer)
        if frames is not None:
            hook = _starting(frames, hook)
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
        if frames is not None and len(res.t):
            # the streaming cycles (the last one's time also has the disabling frames after it)
            res.measured_load, res.load_over_cycles = frames.load(res.t[0], res.t[-1]), True
        if log_dir is not None:
            write_logs(log_dir, res, config.names, planned_load, frames.origin if frames is not None else None)
    return Execution(res, positions, n_approach, log_dir)



def _starting(frames: LockstepFrames, hook):
    """The streamer's hook that gives `frames` the first cycle's time, then calls `hook`."""

    def first(k, streamer):
        if k == 0:
            frames.start(streamer.clock.now())
        if hook is not None:
            hook(k, streamer)

    return first
