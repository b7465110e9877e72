"""The fixed-rate streaming loop with its safety behaviours.

Each cycle (deadline k / rate on the arm's clock; drivers.frame_clock): wait for the deadline
(wall clock: sleep until ``spin`` before it, then spin; lockstep: virtual time moves on by one
period, drivers.lockstep), read the latest feedback, run the watchdogs, send this cycle's
setpoints (lockstep: and wait until the drives have answered them), record. Behaviours, each
with its stop reason (StopReason; Stop carries it with its joint and detail):

- ``completed``: the last sample was sent; the arm holds it until at rest, then is disabled;
- ``drive fault``: a drive reports a fault or an EMCY -> controlled stop of all joints;
- ``heartbeat lost``: a drive's heartbeat is older than the timeout -> controlled stop;
- ``feedback lost``: no feedback from a drive for feedback_timeout_cycles cycles (and as many
  periods) -> controlled stop;
- ``path tolerance``: a setpoint vs the feedback that answers it (the pairing of the following
  error, StreamResult.answered) beyond path_tolerance -> controlled stop; feedback that does
  not answer its setpoint is the feedback watchdog's, not this one's;
- ``bus-off`` / ``bus errors`` / ``send failure``: the controller left the bus, error frames
  were received, or a send raised CanOperationError -> controlled stop while frames still go
  out; a setpoint that failed is never sent again (the next cycle sends the next ramp value);
- ``interrupt``: request_stop() (Ctrl-C, SIGTERM) -> controlled stop; a second request is a
  ``quick stop`` (the drives' own fastest stop);
- ``protective stop``: deadline_miss_limit cycles in a row started late.

The watchdogs about the host's timing (TIMING_WATCHDOGS: feedback lost, protective stop) stop
the motion in the product; a benchmark (Streamer(measure_timing=True)) counts the cycles they
would have stopped instead (StreamResult.counted), to measure a machine's timing.

A controlled stop is IEC 60204-1 category 1: Ruckig decelerates every joint from its last
commanded state to rest, the loop waits until the measured joints are at rest, then disables the
drives. After any stop the arm refuses commands until enable() is called again.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import sys
from collections import Counter
from dataclasses import dataclass, field, replace
from enum import Enum

import can
import numpy as np

from drivers.arm import ArmDriver, ArmState
from drivers.config import DrivesConfig
from drivers.errors import HeartbeatLoss
from drivers.stopping import StopRamp
from pbd.exits import signals_to

log = logging.getLogger(__name__)

HOLD_LIMIT = 1.0  # [s] after the last setpoint or the ramp, how long the loop waits for rest
SEND_FAILURE_LIMIT = 3  # failed sends in a row while finishing: the loop gives up
HISTORY = 4  # setpoints kept, newest last: the ramp's start state and the lagged pairing need them
SWITCH_INTERVAL = 2e-4  # [s] the interpreter lock's slice while streaming (the default is 5 ms)


class StopReason(Enum):
    COMPLETED = "completed"
    DRIVE_FAULT = "drive fault"
    HEARTBEAT_LOST = "heartbeat lost"
    FEEDBACK_LOST = "feedback lost"
    PATH_TOLERANCE = "path tolerance"
    BUS_OFF = "bus-off"
    BUS_ERRORS = "bus errors"
    SEND_FAILURE = "send failure"
    INTERRUPT = "interrupt"
    PROTECTIVE_STOP = "protective stop"


# The watchdogs about the host's timing rather than the drives: counted in a benchmark.
TIMING_WATCHDOGS = frozenset({StopReason.FEEDBACK_LOST, StopReason.PROTECTIVE_STOP})

# In lockstep (virtual time) the host's timing is not measured: these summary figures are null.
NOT_MEASURED = "lockstep (virtual time): no timing measured"
TIMING_FIGURES = ("jitter_us", "deadline_misses", "latency_ms")


@dataclass(frozen=True)
class Stop:
    """Why the motion ended: reason; joint: the joint concerned (None: no one joint); detail:
    the figures in words; quick: a second stop request made it a quick stop; signal: the signal
    (signal.SIGINT, signal.SIGTERM) whose request stopped it, None for a request by call."""

    reason: StopReason
    detail: str = ""
    joint: str | None = None
    quick: bool = False
    signal: int | None = None

    def __str__(self) -> str:
        text = f"{self.reason.value}: {self.detail}" if self.detail else self.reason.value
        return text + ("; quick stop (second request)" if self.quick else "")

    def record(self) -> dict:
        """The stop for summary.json: reason (the StopReason's value), joint, detail, quick and
        signal (its name, e.g. "SIGTERM", or None)."""
        return {"reason": self.reason.value, "joint": self.joint, "detail": self.detail, "quick": self.quick,
                "signal": signal.Signals(self.signal).name if self.signal is not None else None}


COMPLETED = Stop(StopReason.COMPLETED)


def answers_after(start, end_before, window: float):
    """From when [s] feedback answers a request whose frames began to go out at `start` [s],
    the frames before it having gone out at `end_before` [s] (nan: none went out; -inf: there
    were none): after both `start` and `end_before` + window, since a drive answers within
    `window` [s] (ProtocolConfig.reply_window) and an answer to the older frames is on the bus
    before that. nan where `start` is nan (no frames, no answer). Scalars or arrays."""
    return np.maximum(start, np.fmax(np.asarray(end_before) + window, start))


@dataclass
class StreamResult:
    """stop: completed, or the behaviour that stopped the motion (Stop; stop_reason in words);
    fault_cycle: the cycle the stop began (None when completed); t [s], commanded and measured
    (cycles, joints) per cycle; lateness [s] of every cycle start after its deadline;
    deadline_misses; latency [s]: from when a cycle's frames began to go out to the first
    feedback on the bus after that, per cycle (nan where none came);
    at_rest: whether rest was confirmed before disabling; planned_load: the worst-case share of
    the bus the configuration needs; measured_load: the worst-case wire time of the frames that
    actually went over the bus, as a share of the run; sent: whether each cycle's setpoint went
    out (a failed send is never repeated); fresh: (cycles, joints) whether each cycle's feedback
    from each drive was on the bus after the previous cycle's setpoints began to go out (bus
    timestamps, drivers.frame_clock); send_start, send_end [s]: when each cycle's frames began
    and finished going out (nan if not sent); reply_window [s]: how soon a drive answers
    (ProtocolConfig.reply_window); clock: "lockstep" (virtual time: no lateness, every answer
    in its cycle) or "wall"; counted: the cycles each timing watchdog would have stopped, when
    it only measured (Streamer(measure_timing=True))."""

    stop: Stop
    fault_cycle: int | None
    t: np.ndarray
    commanded: np.ndarray
    measured: np.ndarray
    lateness: np.ndarray
    deadline_misses: int
    latency: np.ndarray
    at_rest: bool
    events: list = field(default_factory=list)
    planned_load: float = float("nan")
    measured_load: float = float("nan")
    sent: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    lag: int = 1
    fresh: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    stamps: np.ndarray | None = None
    send_start: np.ndarray | None = None
    send_end: np.ndarray | None = None
    reply_window: float = 0.0
    clock: str = "wall"
    counted: dict = field(default_factory=dict)
    load_over_cycles: bool = False  # measured_load is over the streaming cycles (drivers.execute)

    @property
    def stop_reason(self) -> str:
        return str(self.stop)

    def answered(self) -> np.ndarray:
        """(cycles, joints): whether the feedback read at the start of each cycle is known to
        answer the previous cycle's frames. It must have been on the bus after those began to
        go out, and later than reply_window after the frames before them had gone out: a drive
        answers within reply_window (ProtocolConfig.reply_window), so an answer to older frames
        is on the bus before that. An answer that comes later than that after older frames,
        which the cycle after a late one (it keeps the schedule) can follow closely, cannot be
        told from one to the newer frames by its time. Results without the times (stamps, send
        times) fall back on fresh."""
        if self.stamps is None or self.send_start is None or self.stamps.shape != self.measured.shape:
            if self.fresh.shape == self.measured.shape:
                return self.fresh.copy()
            return np.ones(self.measured.shape, dtype=bool)
        after = np.full(len(self.stamps), np.nan)
        # read at cycle k: the answer to cycle k - 1, whose frames followed cycle k - 2's
        # (nothing went out before cycle 0's frames)
        after[1:] = answers_after(self.send_start[:-1], np.r_[-np.inf, self.send_end[:-2]], self.reply_window)
        with np.errstate(invalid="ignore"):
            return self.stamps > after[:, None]

    def late_replies(self) -> int:
        """Reads (cycle, drive) after the first cycle whose feedback did not answer the cycle
        before: the answer was late, or did not come."""
        return int((~self.answered()[1:]).sum())

    def following_error(self) -> np.ndarray:
        """|setpoint - the feedback that answers it| [joint units] per cycle and joint (see
        feedback_lag_cycles); nan where the feedback is not known to answer that setpoint
        (answered()): feedback not renewed since, or that may be an answer to older frames,
        would count its delay (a stall of the receiving thread, a late reply) as tracking error.
        Missing feedback is its own watchdog (``feedback lost``)."""
        lag = self.lag
        if len(self.t) <= lag:
            return np.zeros((0, self.commanded.shape[1] if self.commanded.ndim == 2 else 0))
        err = np.abs(self.commanded[:-lag] - self.measured[lag:])
        return np.where(self.answered()[lag:], err, np.nan)

    def max_following_error(self) -> np.ndarray:
        """The largest following error [joint units] per joint over the cycles whose feedback
        answers a setpoint (nan for a joint that never sent fresh feedback)."""
        err = self.following_error()
        if err.size == 0:
            return np.zeros(err.shape[1])
        seen = np.isfinite(err).any(axis=0)
        out = np.full(err.shape[1], np.nan)
        out[seen] = np.nanmax(err[:, seen], axis=0)
        return out

    def summary(self) -> dict:
        """The run's figures (summary.json): stop_reason is the stop in words (str(Stop)), stop
        the same as fields (Stop.record: the StopReason's value, joint, detail...). On the wall clock the timing figures are
        measurements; in lockstep (clock "lockstep") virtual time moves one period per cycle,
        so jitter_us, deadline_misses and latency_ms are null (their members too) and
        not_measured gives the reason and the figures (null on the wall clock). The measured
        bus load is the wire time of the frames (worst-case stuffing) over the time given by
        bus_load.measured_over; in lockstep it is given only over the streaming cycles
        (load_over_cycles, drivers.execute), else null: the set-up frames take no virtual time."""
        ferr = self.max_following_error()
        lat = self.latency[np.isfinite(self.latency)]
        pct = lambda a, q: float(np.percentile(a, q)) if len(a) else float("nan")  # noqa: E731
        timed = self.clock != "lockstep"
        over = "the streaming cycles" if self.load_over_cycles else "the run since the bus opened"
        measured_load = self.measured_load if timed or self.load_over_cycles else None
        return {
            "stop_reason": self.stop_reason, "stop": self.stop.record(), "fault_cycle": self.fault_cycle,
            "clock": self.clock,
            "not_measured": None if timed else {"reason": NOT_MEASURED, "figures": list(TIMING_FIGURES)},
            "cycles": int(len(self.t)), "duration": float(self.t[-1] - self.t[0]) if len(self.t) else 0.0,
            "max_following_error": ferr.tolist() if len(self.t) > self.lag else [],
            # the share of cycles whose feedback the figure above could pair, per joint
            "following_error_cycles": self.answered()[self.lag:].mean(axis=0).tolist() if len(self.t) > self.lag else [],
            "jitter_us": {"p50": 1e6 * pct(self.lateness, 50), "p99": 1e6 * pct(self.lateness, 99),
                          "max": 1e6 * float(self.lateness.max()) if len(self.lateness) else float("nan")}
            if timed else dict.fromkeys(("p50", "p99", "max")),
            "deadline_misses": int(self.deadline_misses) if timed else None,
            "latency_ms": {"p50": 1e3 * pct(lat, 50), "p99": 1e3 * pct(lat, 99)} if timed
            else dict.fromkeys(("p50", "p99")),
            "bus_load": {"planned": self.planned_load, "measured": measured_load,
                         "measured_over": f"{over} ({'wall clock' if timed else 'virtual time'})"},
            "late_replies": self.late_replies() if len(self.t) else 0,
            "counted": {r.value: n for r, n in self.counted.items()},
            "at_rest": bool(self.at_rest), "events": self.events,
        }


def _lock_memory() -> bool:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in the loop (Linux; needs the right)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.mlockall(1 | 2) == 0
    except (OSError, AttributeError):
        return False


def prepare_process(config: DrivesConfig) -> str:
    """What streaming needs of the process, done before connecting to the drives (it can stall
    every thread for tens of milliseconds, which drives and heartbeat watchdogs would notice):
    collect garbage, and with realtime_priority > 0 ask for SCHED_FIFO and lock the process's
    memory. Returns the scheduling policy in words."""
    gc.collect()
    prio = config.stream.realtime_priority
    if prio <= 0:
        return "normal (realtime_priority = 0)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (AttributeError, PermissionError, OSError) as exc:
        log.warning("realtime priority %d refused (%s): streaming with normal scheduling", prio, exc)
        return f"normal (SCHED_FIFO {prio} refused: {exc})"
    locked = _lock_memory()
    return f"SCHED_FIFO {prio}" + (", memory locked" if locked else ", memory not locked")


@dataclass
class CycleRecord:
    """One cycle: t [s] its start; lateness [s] after its deadline; commanded: the setpoint in
    force after it (joint units); measured, stamps [s], fresh, answered: the feedback read at
    its start (per joint: when it was on the bus, whether it came after the previous setpoint,
    whether it answers that setpoint); sent: whether its setpoint went out; send_start,
    send_end [s]: when its frames began and finished going out (nan if not sent); latency [s]:
    from the previous cycle's frames to the first feedback after them (nan: none)."""

    t: float
    lateness: float
    commanded: np.ndarray
    measured: np.ndarray
    stamps: np.ndarray
    fresh: np.ndarray
    answered: np.ndarray
    sent: bool = False
    send_start: float = float("nan")
    send_end: float = float("nan")
    latency: float = float("nan")


@dataclass
class _Motion:
    """What the loop carries from one cycle to the next."""

    positions: np.ndarray
    contact: np.ndarray
    history: list  # the last HISTORY setpoints, newest last
    deadline: float
    silent: np.ndarray  # cycles since each drive's feedback last came
    records: list = field(default_factory=list)
    stop: Stop | None = None
    fault_cycle: int | None = None
    ramp: StopRamp | None = None
    quick: bool = False
    misses: int = 0
    consecutive: int = 0
    sent_at: float | None = None  # when the last setpoint that went out began to [s]
    stamps: np.ndarray | None = None  # the previous cycle's feedback times
    rest_count: int = 0
    at_rest: bool = False
    hold_cycles: int = 0
    send_failures: int = 0
    counted: Counter = field(default_factory=Counter)


class Streamer:
    """Streams joint positions (cycles, joints) [joint units] at the config's rate to an
    enabled ArmDriver, on the arm's clock. hook(k, streamer), if given, runs at the start of
    every cycle (tests use it to inject faults at a chosen cycle). measure_timing: the
    TIMING_WATCHDOGS count the cycles they would have stopped instead of stopping (a
    benchmark's measurement; never for motion that matters)."""

    def __init__(self, arm: ArmDriver, config: DrivesConfig, hook=None, policy: str = "",
                 measure_timing: bool = False):
        self.arm, self.config = arm, config
        self.clock = arm.clock
        self.period = 1.0 / config.protocol.rate_hz
        self.hook = hook
        self.measure_timing = measure_timing
        # One entry per stop request: the signal that made it, or None. Appending to a list is
        # atomic, so a signal handler can add a request while this thread is reading them; a lock
        # here would deadlock when the handler interrupts this thread inside it.
        self._stop_signals: list[int | None] = []
        self._bus = arm.bus
        self.errors_seen = 0
        self.lag = type(arm.protocol).feedback_lag_cycles if arm.is_connected else 1
        self.window = config.protocol.reply_window * self.period  # how soon a drive answers [s]
        self._policy = policy  # from prepare_process(), if the caller ran it

    # -- stop requests ----------------------------------------------------------------------------

    def request_stop(self, signum: int | None = None) -> None:
        """First call: controlled stop; a second: quick stop. Safe from signal handlers; signum:
        the signal that asked (kept from the first request, Stop.signal). Takes no lock: the
        handler runs in the main thread between two bytecodes of whatever it interrupted,
        possibly this class's own reading of the requests."""
        self._stop_signals.append(signum)

    def _requests(self) -> int:
        return len(self._stop_signals)

    def signal_handlers(self):
        """A context in which SIGINT and SIGTERM request stops (main thread only,
        :func:`pbd.exits.signals_to`)."""
        return signals_to(self.request_stop)

    # -- the watchdogs, each one behaviour --------------------------------------------------------

    def _interrupt(self) -> Stop | None:
        if not self._requests():
            return None
        return Stop(StopReason.INTERRUPT, signal=self._stop_signals[0])

    @staticmethod
    def _drive_fault(state: ArmState) -> Stop | None:
        """A fault a drive reports, before a heartbeat the master lost."""
        reported = [f for f in state.faults if not isinstance(f, HeartbeatLoss)]
        for reason, faults in ((StopReason.DRIVE_FAULT, reported), (StopReason.HEARTBEAT_LOST, state.faults)):
            if faults:
                joint, code, text = faults[0]
                return Stop(reason, f"{joint} 0x{code:04X} {text}", joint)
        return None

    def _bus_fault(self) -> Stop | None:
        if getattr(self._bus, "state", can.BusState.ACTIVE) == can.BusState.ERROR:
            return Stop(StopReason.BUS_OFF, "the CAN controller left the bus")
        errors = getattr(self._bus, "error_frames", 0)
        if errors > self.errors_seen:
            self.errors_seen = errors
            return Stop(StopReason.BUS_ERRORS, f"{errors} error frame(s) received")
        return None

    def _feedback_lost(self, m: _Motion, k: int, state: ArmState) -> Stop | None:
        """A drive silent for feedback_timeout_cycles cycles, its feedback as many periods old.

        Missing feedback is counted in cycles the loop ran (a cycle the loop itself was late
        for gave the drive nothing new to answer), and in time: a cycle less than late_factor
        periods late keeps the schedule, so the next ones follow it closely and give the drive
        no time to answer; a drive that answers within a cycle has feedback younger than
        feedback_timeout_cycles periods until it has really missed that many. In lockstep both
        are virtual: cycles of virtual time."""
        n = self.config.stream.feedback_timeout_cycles
        if k <= n:
            return None
        over = np.flatnonzero((m.silent >= n) & (state.age >= n * self.period))
        if not len(over):
            return None
        j = int(over[0])
        joint = self.config.names[j]
        return Stop(StopReason.FEEDBACK_LOST, f"{joint} silent for {m.silent[j]} cycles "
                                              f"({1e3 * state.age[j]:.0f} ms)", joint)

    def _path_tolerance(self, m: _Motion, k: int, state: ArmState, answered: np.ndarray) -> Stop | None:
        """The setpoint of lag cycles before vs the feedback that answers it (the following
        error's pairing); a joint whose feedback does not answer it is not judged."""
        if k <= max(self.lag, 2):
            return None
        err = np.where(answered, np.abs(state.positions - m.history[-self.lag]), 0.0)
        j = int(np.argmax(err))
        tol = self.config.stream.path_tolerance
        if err[j] <= tol:
            return None
        joint = self.config.names[j]
        return Stop(StopReason.PATH_TOLERANCE, f"{joint} {err[j]:.4f} from its setpoint (> {tol})", joint)

    def _deadlines(self, m: _Motion) -> Stop | None:
        if m.consecutive >= self.config.stream.deadline_miss_limit:
            return Stop(StopReason.PROTECTIVE_STOP, f"{m.consecutive} deadline misses in a row")
        return None

    def _timing(self, m: _Motion, stop: Stop | None) -> Stop | None:
        """A timing watchdog's stop, or in a benchmark a count of the cycle instead."""
        if stop is not None and self.measure_timing:
            m.counted[stop.reason] += 1
            return None
        return stop

    def _watchdogs(self, m: _Motion, k: int, state: ArmState, answered: np.ndarray) -> Stop | None:
        return (self._interrupt() or self._drive_fault(state) or self._bus_fault()
                or self._timing(m, self._feedback_lost(m, k, state))
                or self._path_tolerance(m, k, state, answered)
                or self._timing(m, self._deadlines(m)))

    # -- one cycle, step by step ------------------------------------------------------------------

    def _start_cycle(self, m: _Motion) -> tuple[float, float]:
        """Wait for the cycle's deadline; returns (now, lateness) [s]. A late cycle is not made
        up by a burst of setpoints (the drives would see the motion sped up): the schedule
        starts again from now, the motion is delayed."""
        self.clock.wait_until(m.deadline, self.config.stream.spin)
        now = self.clock.now()
        lateness = now - m.deadline
        if lateness > self.config.stream.late_factor * self.period:
            m.misses += 1
            m.consecutive += 1
            m.deadline = now + self.period
        else:
            m.consecutive = 0
            m.deadline += self.period
        return now, lateness

    def _read_feedback(self, m: _Motion, state: ArmState) -> tuple[np.ndarray, np.ndarray, float]:
        """(fresh, answered, latency [s]) of the feedback read now, and the silence counters.
        Fresh: on the bus after the last setpoint began to go out (before any: changed since
        the previous cycle); answered: it answers the previous cycle's frames (answers_after)."""
        n = len(self.config.joints)
        fresh = np.ones(n, dtype=bool) if m.stamps is None else state.stamps != m.stamps
        latency = np.nan
        if m.sent_at is not None:
            fresh = state.stamps > m.sent_at
            latency = float(state.stamps[fresh].min() - m.sent_at) if fresh.any() else np.nan
        m.stamps = state.stamps
        m.silent = np.where(fresh, 0, m.silent + 1)
        answered = np.zeros(n, dtype=bool)
        if m.records:
            before = m.records[-2].send_end if len(m.records) > 1 else -np.inf
            with np.errstate(invalid="ignore"):
                answered = state.stamps > answers_after(m.records[-1].send_start, before, self.window)
        return fresh, answered, latency

    def _begin_stop(self, m: _Motion, k: int, stop: Stop) -> None:
        """A controlled stop from the last commanded position, velocity and acceleration."""
        h, dt = m.history, self.period
        v = (h[-1] - h[-2]) / dt
        a = (h[-1] - 2 * h[-2] + h[-3]) / dt ** 2
        cfg = self.config
        m.stop, m.fault_cycle = stop, k
        m.ramp = StopRamp(h[-1], v, a, cfg.limits("acceleration"), cfg.limits("jerk"), dt)
        log.warning("stopping at cycle %d: %s", k, stop)

    def _judge(self, m: _Motion, k: int, state: ArmState, answered: np.ndarray) -> None:
        """Run the watchdogs while moving; once stopping, a second stop request is a quick stop."""
        if m.stop is None:
            why = self._watchdogs(m, k, state, answered)
            if why is not None:
                self._begin_stop(m, k, why)
        elif not m.quick and self._requests() >= 2:
            m.quick = True
            m.stop = replace(m.stop, quick=True)
            try:
                self.arm.quick_stop()
            except can.CanError as exc:
                log.warning("quick stop not sent: %s (the drives' own command timeout stops them)", exc)

    @staticmethod
    def _setpoint(m: _Motion, k: int) -> np.ndarray | None:
        """This cycle's setpoint: none in a quick stop, the ramp's while stopping, else the
        trajectory's (after its end: the last point, held until at rest)."""
        if m.quick:
            return None
        if m.ramp is not None:
            return m.ramp.step()
        return m.positions[min(k, len(m.positions) - 1)]

    def _send(self, m: _Motion, k: int, setpoint: np.ndarray | None, rec: CycleRecord) -> None:
        """Send the setpoint (a send that fails is a stop, and is never repeated), then let the
        clock settle (lockstep: the drives have answered it)."""
        if setpoint is not None:
            # Feedback is fresh when it was on the bus after this: a drive quick to answer can
            # do so before command() returns.
            rec.send_start = self.clock.now()
            try:
                self.arm.command(setpoint, bool(m.contact[min(k, len(m.contact) - 1)]))
                rec.sent = True
                m.sent_at, m.send_failures = rec.send_start, 0
            except can.CanOperationError as exc:
                m.send_failures += 1
                m.sent_at = None
                if m.stop is None:
                    self._begin_stop(m, k, Stop(StopReason.SEND_FAILURE, str(exc)))
            rec.send_end = self.clock.now()  # a failed send's frames may have gone out in part
            if not rec.sent:
                rec.send_start = np.nan
            m.history = m.history[1:] + [np.asarray(setpoint, dtype=float)]
        rec.commanded = m.history[-1]
        self.clock.settle()

    def _finished(self, m: _Motion, k: int, state: ArmState) -> bool:
        """After the trajectory or the ramp: whether the measured joints are at rest (or the
        loop has waited HOLD_LIMIT, or sends keep failing)."""
        done = m.quick or (m.ramp is not None and m.ramp.done) or (m.stop is None and k >= len(m.positions))
        if not done:
            return False
        s = self.config.stream
        moving = np.abs(state.velocities) > s.rest_velocity + state.velocity_resolution
        m.rest_count = m.rest_count + 1 if not moving.any() else 0
        m.hold_cycles += 1
        m.at_rest = m.at_rest or m.rest_count >= s.rest_cycles
        return m.at_rest or m.hold_cycles > int(HOLD_LIMIT / self.period) or m.send_failures >= SEND_FAILURE_LIMIT

    # -- the loop ---------------------------------------------------------------------------------

    def run(self, positions: np.ndarray, contact: np.ndarray | None = None) -> StreamResult:
        # A full garbage collection can stall every thread for tens of milliseconds: keep the
        # collector off while streaming (collect() before enabling the drives, see execute()).
        # And hand the interpreter lock over more often than every 5 ms, so that the threads
        # that receive feedback are not held up behind the loop's spin.
        was_enabled, interval = gc.isenabled(), sys.getswitchinterval()
        gc.disable()
        sys.setswitchinterval(min(interval, SWITCH_INTERVAL))
        # prepare_process() (collection, realtime, memory lock) belongs before connecting: the
        # drives' watchdogs notice while it runs; without it the loop runs with normal scheduling.
        policy = self._policy or "normal (prepare_process() not called)"
        try:
            res = self._run(positions, contact)
            res.events.append(f"scheduling: {policy}")
            return res
        finally:
            if policy.startswith("SCHED_FIFO"):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            self._policy = ""  # the scheduling is undone: a next run needs prepare_process() again
            sys.setswitchinterval(interval)
            if was_enabled:
                gc.enable()

    def _run(self, positions: np.ndarray, contact: np.ndarray | None) -> StreamResult:
        positions = np.asarray(positions, dtype=float)
        n = len(positions)
        m = _Motion(positions, np.zeros(n, dtype=bool) if contact is None else np.asarray(contact, dtype=bool),
                    [positions[0]] * HISTORY, self.clock.now() + self.period,
                    np.zeros(len(self.config.joints), dtype=int))
        k = 0
        while True:
            now, lateness = self._start_cycle(m)
            if self.hook is not None:
                self.hook(k, self)
                self.clock.settle()  # lockstep: what the hook set off is answered first
            state = self.arm.read_state()
            fresh, answered, latency = self._read_feedback(m, state)
            self._judge(m, k, state, answered)
            rec = CycleRecord(now, lateness, m.history[-1], state.positions, state.stamps, fresh, answered,
                              latency=latency)
            self._send(m, k, self._setpoint(m, k), rec)
            m.records.append(rec)
            k += 1
            if self._finished(m, k, state):
                break
        self._disable()
        return self._result(m)

    def _disable(self) -> None:
        try:
            self.arm.disable()
        except can.CanError as exc:
            log.warning("disable failed: %s (the drives' own command timeout stops them)", exc)
            self.arm.enabled = False

    def _result(self, m: _Motion) -> StreamResult:
        recs, nj = m.records, len(self.config.joints)

        def col(name, dtype=float):
            return np.array([getattr(r, name) for r in recs], dtype=dtype)

        def table(name, dtype=float):
            return np.array([getattr(r, name) for r in recs], dtype=dtype).reshape(len(recs), nj)

        return StreamResult(m.stop or COMPLETED, m.fault_cycle, col("t"), table("commanded"), table("measured"),
                            col("lateness"), m.misses, col("latency"), m.at_rest, events=self.arm.events(),
                            measured_load=getattr(self._bus, "measured_load", lambda: float("nan"))(),
                            sent=col("sent", bool), lag=self.lag, fresh=table("fresh", bool),
                            stamps=table("stamps"), send_start=col("send_start"), send_end=col("send_end"),
                            reply_window=self.window, clock="lockstep" if self.clock.lockstep else "wall",
                            counted=dict(m.counted))
