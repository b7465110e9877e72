"""The fixed-rate streaming loop with its safety behaviours.

Each cycle (deadline k / rate on the monotonic clock; sleep until ``spin`` before it, then spin):
read the latest feedback, run the watchdogs, send this cycle's setpoints, record. Behaviours,
each with its stop reason:

- ``completed``: the last sample was sent; the arm holds it until at rest, then is disabled;
- ``drive fault``: a drive reports a fault or an EMCY -> controlled stop of all joints;
- ``heartbeat lost``: a drive's heartbeat is older than the timeout -> controlled stop;
- ``feedback lost``: no feedback from a drive for feedback_timeout_cycles cycles (and as many
  periods) -> controlled stop;
- ``path tolerance``: commanded vs measured beyond path_tolerance -> controlled stop;
- ``bus-off`` / ``bus errors`` / ``send failure``: the controller left the bus, error frames
  were received, or a send raised CanOperationError -> controlled stop while frames still go
  out; a setpoint that failed is never sent again (the next cycle sends the next ramp value);
- ``interrupt``: request_stop() (Ctrl-C, SIGTERM) -> controlled stop; a second request is a
  ``quick stop`` (the drives' own fastest stop);
- ``protective stop``: deadline_miss_limit cycles in a row started late.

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
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import can
import numpy as np

from drivers.arm import ArmDriver
from drivers.config import DrivesConfig
from drivers.stopping import StopRamp

log = logging.getLogger(__name__)


def answers_after(start, end_before, window: float):
    """From when [s] feedback answers a request whose frames began to go out at `start` [s],
    the frames before it having gone out at `end_before` [s] (nan: none went out; -inf: there
    were none): after both `start` and `end_before` + window, since a drive answers within
    `window` [s] (ProtocolConfig.reply_window) and an answer to the older frames is on the bus
    before that. nan where `start` is nan (no frames, no answer). Scalars or arrays."""
    return np.maximum(start, np.fmax(np.asarray(end_before) + window, start))


@dataclass
class StreamResult:
    """stop_reason: "completed" or the behaviour that stopped the motion (with detail);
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
    (ProtocolConfig.reply_window)."""

    stop_reason: str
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
        after[2:] = answers_after(self.send_start[1:-1], self.send_end[:-2], self.reply_window)
        if len(after) > 1:
            after[1] = self.send_start[0]  # nothing went out before cycle 0's frames
        with np.errstate(invalid="ignore"):
            return self.stamps > after[:, None]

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
        ferr = self.max_following_error()
        lat = self.latency[np.isfinite(self.latency)]
        pct = lambda a, q: float(np.percentile(a, q)) if len(a) else float("nan")  # noqa: E731
        return {
            "stop_reason": self.stop_reason, "fault_cycle": self.fault_cycle,
            "cycles": int(len(self.t)), "duration": float(self.t[-1] - self.t[0]) if len(self.t) else 0.0,
            "max_following_error": ferr.tolist() if len(self.t) > self.lag else [],
            # the share of cycles whose feedback the figure above could pair, per joint
            "following_error_cycles": self.answered()[self.lag:].mean(axis=0).tolist() if len(self.t) > self.lag else [],
            "jitter_us": {"p50": 1e6 * pct(self.lateness, 50), "p99": 1e6 * pct(self.lateness, 99),
                          "max": 1e6 * float(self.lateness.max()) if len(self.lateness) else float("nan")},
            "deadline_misses": int(self.deadline_misses),
            "latency_ms": {"p50": 1e3 * pct(lat, 50), "p99": 1e3 * pct(lat, 99)},
            "bus_load": {"planned": self.planned_load, "measured": self.measured_load},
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


class Streamer:
    """Streams joint positions (cycles, joints) [joint units] at the config's rate to an
    enabled ArmDriver. hook(k, streamer), if given, runs at the start of every cycle (tests use
    it to inject faults at a chosen cycle)."""

    def __init__(self, arm: ArmDriver, config: DrivesConfig, hook=None, policy: str = ""):
        self.arm, self.config = arm, config
        self.period = 1.0 / config.protocol.rate_hz
        self.hook = hook
        self._stop_requests = 0
        self._lock = threading.Lock()
        self._bus = arm.bus
        self.errors_seen = 0
        self.lag = type(arm.protocol).feedback_lag_cycles if arm.protocol is not None else 1
        self._policy = policy  # from prepare_process(), if the caller ran it

    # -- stop requests ----------------------------------------------------------------------------

    def request_stop(self) -> None:
        """First call: controlled stop; a second: quick stop. Safe from signal handlers."""
        with self._lock:
            self._stop_requests += 1

    @contextmanager
    def signal_handlers(self):
        """SIGINT and SIGTERM request stops while the context is active (main thread only)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in old:
            signal.signal(s, lambda *_: self.request_stop())
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    # -- the loop ---------------------------------------------------------------------------------

    def _wait(self, deadline: float) -> None:
        spin = self.config.stream.spin
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            if left > spin:
                time.sleep(left - spin)

    def _watchdogs(self, k: int, state, fresh: np.ndarray, commanded_prev) -> str | None:
        s, cfg = self.config.stream, self.config
        with self._lock:
            requests = self._stop_requests
        if requests:
            return "interrupt"
        if state.faults:
            joint, code, text = state.faults[0]
            kind = "heartbeat lost" if code == 0x8130 and "heartbeat lost" in text else "drive fault"
            return f"{kind}: {joint} 0x{code:04X} {text}"
        bus_state = getattr(self._bus, "state", can.BusState.ACTIVE)
        if bus_state == can.BusState.ERROR:
            return "bus-off: the CAN controller left the bus"
        errors = getattr(self._bus, "error_frames", 0)
        if errors > self.errors_seen:
            self.errors_seen = errors
            return f"bus errors: {errors} error frame(s) received"
        # Missing feedback is counted in cycles the loop ran (a cycle the loop itself was late
        # for gave the drive nothing new to answer): a drive whose latest feedback did not change
        # since the previous cycle missed that cycle. And in time: a cycle less than late_factor
        # periods late keeps the schedule, so the next ones follow it closely and give the drive
        # no time to answer; a drive that answers within a cycle has feedback younger than
        # feedback_timeout_cycles periods until it has really missed that many.
        self._silent = np.where(fresh, 0, self._silent + 1)
        if k > s.feedback_timeout_cycles:
            over = np.flatnonzero((self._silent >= s.feedback_timeout_cycles)
                                  & (state.age >= s.feedback_timeout_cycles * self.period))
            if len(over):
                j = int(over[0])
                return (f"feedback lost: {cfg.names[j]} silent for {self._silent[j]} cycles "
                        f"({1e3 * state.age[j]:.0f} ms)")
        if commanded_prev is not None and k > 2:
            err = np.abs(state.positions - commanded_prev)
            j = int(np.argmax(err))
            if err[j] > s.path_tolerance:
                return f"path tolerance: {cfg.names[j]} {err[j]:.4f} from its setpoint (> {s.path_tolerance})"
        return None

    def run(self, positions: np.ndarray, contact: np.ndarray | None = None) -> StreamResult:
        # A full garbage collection can stall every thread for tens of milliseconds: keep the
        # collector off while streaming (collect() before enabling the drives, see execute()).
        # And hand the interpreter lock over more often than every 5 ms, so that the threads
        # that receive feedback are not held up behind the loop's spin.
        was_enabled, interval = gc.isenabled(), sys.getswitchinterval()
        gc.disable()
        sys.setswitchinterval(min(interval, 2e-4))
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
        contact = np.zeros(n, dtype=bool) if contact is None else np.asarray(contact, dtype=bool)
        cfg, s = self.config, self.config.stream
        dt = self.period
        acc, jerk = cfg.limits("acceleration"), cfg.limits("jerk")
        t_rec, cmd_rec, meas_rec, late_rec, lat_rec, sent_rec, fresh_rec = [], [], [], [], [], [], []
        start_rec, end_rec, stamp_rec = [], [], []
        reason, fault_cycle, ramp = None, None, None
        quick = False
        misses = consecutive = 0
        history = [positions[0]] * 4  # the last commanded setpoints, newest last

        def ramp_from_history() -> StopRamp:
            """A controlled stop from the last commanded position, velocity and acceleration."""
            v = (history[-1] - history[-2]) / dt
            a = (history[-1] - 2 * history[-2] + history[-3]) / dt ** 2
            return StopRamp(history[-1], v, a, acc, jerk, dt)
        sent_at = None
        rest_count, at_rest = 0, False
        hold_cycles = 0
        send_failures = 0
        deadline = time.monotonic() + dt
        k = 0
        self._silent = np.zeros(len(cfg.joints), dtype=int)
        stamps = None  # the previous cycle's feedback arrival times
        while True:
            self._wait(deadline)
            now = time.monotonic()
            lateness = now - deadline
            late_rec.append(lateness)
            if lateness > s.late_factor * dt:
                misses += 1
                consecutive += 1
                # A late cycle is not made up by a burst of setpoints (the drives would see the
                # motion sped up): the schedule starts again from now, the motion is delayed.
                deadline = now + dt
            else:
                consecutive = 0
                deadline += dt
            if self.hook is not None:
                self.hook(k, self)
            state = self.arm.read_state()
            fresh = np.ones(len(cfg.joints), dtype=bool) if stamps is None else state.stamps != stamps
            stamps = state.stamps
            if sent_at is not None:
                fresh = state.stamps > sent_at
                lat_rec.append(float(state.stamps[fresh].min() - sent_at) if fresh.any() else np.nan)
            if reason is None:
                lag = self.lag
                why = self._watchdogs(k, state, fresh, history[-1 - lag] if k > lag else None)
                if why is None and consecutive >= s.deadline_miss_limit:
                    why = f"protective stop: {consecutive} deadline misses in a row"
                if why is not None:
                    reason, fault_cycle = why, k
                    ramp = ramp_from_history()
                    log.warning("stopping at cycle %d: %s", k, why)
            elif not quick:
                with self._lock:
                    if self._stop_requests >= 2:
                        quick = True
                        reason += "; quick stop (second request)"
                        try:
                            self.arm.quick_stop()
                        except can.CanError:
                            pass
            # This cycle's setpoint.
            if quick:
                setpoint = None
            elif ramp is not None:
                setpoint = ramp.step()
            elif k < n:
                setpoint = positions[k]
            else:
                setpoint = positions[-1]  # completed: hold the last point until at rest
            sent = False
            starting = ending = np.nan
            if setpoint is not None:
                # Feedback is fresh when it was on the bus after this: a drive quick to answer can
                # do so before command() returns.
                starting = time.monotonic()
                try:
                    self.arm.command(setpoint, bool(contact[min(k, n - 1)]))
                    ending = time.monotonic()
                    sent_at = starting
                    send_failures = 0
                    sent = True
                except can.CanOperationError as exc:
                    ending = time.monotonic()  # some of the cycle's frames may have gone out
                    send_failures += 1
                    sent_at = None
                    if reason is None:
                        reason, fault_cycle = f"send failure: {exc}", k
                        ramp = ramp_from_history()
                history = history[1:] + [np.asarray(setpoint, dtype=float)]
            t_rec.append(now)
            sent_rec.append(sent)
            start_rec.append(starting if sent else np.nan)
            end_rec.append(ending)
            cmd_rec.append(history[-1])
            meas_rec.append(state.positions)
            fresh_rec.append(fresh)
            stamp_rec.append(state.stamps)
            k += 1
            # Finishing: after the trajectory or the ramp, wait until the measured joints rest.
            finishing = quick or (ramp is not None and ramp.done) or (reason is None and k >= n)
            if finishing:
                moving = np.abs(state.velocities) > s.rest_velocity + state.velocity_resolution
                rest_count = rest_count + 1 if not moving.any() else 0
                hold_cycles += 1
                if rest_count >= s.rest_cycles:
                    at_rest = True
                if at_rest or hold_cycles > int(1.0 / dt) or send_failures >= 3:
                    break
        if reason is None:
            reason = "completed"
        try:
            self.arm.disable()
        except can.CanError as exc:
            log.warning("disable failed: %s (the drives' own command timeout stops them)", exc)
            self.arm.enabled = False
        measured_load = getattr(self._bus, "measured_load", lambda: float("nan"))()
        return StreamResult(reason, fault_cycle, np.array(t_rec), np.array(cmd_rec), np.array(meas_rec),
                            np.array(late_rec), misses, np.array(lat_rec), at_rest,
                            events=list(self.arm.read_state().events) if self.arm.protocol else [],
                            measured_load=measured_load, sent=np.array(sent_rec), lag=self.lag,
                            fresh=np.array(fresh_rec, dtype=bool).reshape(len(fresh_rec), len(cfg.joints)),
                            stamps=np.array(stamp_rec, dtype=float).reshape(len(stamp_rec), len(cfg.joints)),
                            send_start=np.array(start_rec), send_end=np.array(end_rec),
                            reply_window=cfg.protocol.reply_window * dt)
