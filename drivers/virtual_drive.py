"""What every simulated drive shares: first-order joint dynamics, the drive's own watchdogs
(command timeout, following error), and fault injection. The protocol-specific device sides
(drivers.cia402.device, drivers.mit.device) build on it.

Every time [s] a drive uses comes from its clock: the wall clock (drivers.frame_clock.FrameClock,
time.monotonic()) when it runs beside a timing run, or virtual time (drivers.lockstep) when it
is stepped with the master; frames' bus times, its timers and its late replies alike.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections import deque
from dataclasses import dataclass

from drivers.frame_clock import FrameClock
from drivers.lockstep import LockstepClock


@dataclass
class Faults:
    """Injected faults of one virtual drive.

    silent: it stops replying altogether; no_heartbeat: its heartbeat producer stops; jammed:
    the joint stops moving (so a following error builds up); delay [s]: replies go out this late;
    drop: probability [0, 1] that a reply is lost; fault_code: raise this fault (EMCY) at once."""

    silent: bool = False
    no_heartbeat: bool = False
    jammed: bool = False
    delay: float = 0.0
    drop: float = 0.0


class JointDynamics:
    """A position-controlled joint: the actual position follows the target with a first-order
    lag tau [s]; in a quick stop it coasts to rest with time constant stop_tau [s].

    Time runs on the drive's clock from t0 [s] (default time.monotonic()). While the joint
    follows setpoints it is stepped at each setpoint's bus time (when the frame was on the bus,
    drivers.frame_clock), not when the simulating thread got to it: frames a held-up thread
    handles in a burst are then still 4 ms apart for the joint, as they were for a real drive."""

    def __init__(self, position: float, tau: float = 0.002, stop_tau: float = 0.02, t0: float | None = None):
        self.position = float(position)
        self.velocity = 0.0
        self.target = float(position)
        self.tau, self.stop_tau = tau, stop_tau
        self.t = time.monotonic() if t0 is None else t0
        # Where a hand put the joint (teaching), newest last: [(time [s], position)], and the
        # position before the oldest kept; a sample at a SYNC's bus time reads from these.
        self._moves: deque[tuple[float, float]] = deque(maxlen=64)
        self._before = self.position

    def moved_to(self, position: float, at: float) -> None:
        """A hand moved the joint to `position` at time `at` [s] (not before its last step)."""
        at = max(at, self.t)
        if not self._moves:
            self._before = self.position
        elif len(self._moves) == self._moves.maxlen:
            self._before = self._moves[0][1]
        dt = max(at - self.t, 1e-6)
        self.velocity = (position - self.position) / dt
        self.position = float(position)
        self.t = at
        self._moves.append((at, self.position))

    def position_at(self, t: float) -> float:
        """The position at time t [s]: where the hand had put it by then, if it is being moved
        by hand (a drive samples at the SYNC's arrival, not when its thread gets to it), else
        the current one."""
        for at, p in reversed(self._moves):
            if at <= t:
                return p
        return self._before if self._moves else self.position

    def step(self, mode: str, now: float, jammed: bool = False) -> None:
        """mode: "follow" (track the target), "stop" (coast to rest) or "hold" (brake); now [s]:
        a time before the last step is no step (time never runs backwards)."""
        if now <= self.t:
            return
        dt = now - self.t
        self.t = now
        if mode != "hold":
            self._moves.clear()  # the motor moves it now, not a hand
        if jammed or mode == "hold":
            self.velocity = 0.0
            return
        if mode == "stop":
            v = self.velocity * math.exp(-dt / self.stop_tau)
            self.position += 0.5 * (self.velocity + v) * dt
            self.velocity = v if abs(v) > 1e-9 else 0.0
            return
        old = self.position
        self.position = self.target + (self.position - self.target) * math.exp(-dt / self.tau)
        self.velocity = (self.position - old) / dt


class VirtualDriveBase:
    """Common device-side behaviour; subclasses provide the protocol."""

    def __init__(self, spec, protocol, position: float, rng: random.Random,
                 clock: FrameClock | LockstepClock | None = None):
        self.spec, self.protocol = spec, protocol
        self.clock = clock or FrameClock(f"virtual drive {spec.name}")
        self.dyn = JointDynamics(position, t0=self.clock.now())
        self.faults = Faults()
        self.rng = rng
        self.lock = threading.RLock()
        self.last_command = 0.0
        self.beyond_since: float | None = None
        self.frames_sent = 0
        # A real drive answers within a fraction of a millisecond of the frame (CiA 402: it
        # samples at the SYNC's arrival). On the wall clock this one runs in a thread the
        # scheduler can hold up: a frame it gets to later than reply_deadline [s] after it was
        # on the bus is applied but not answered, since the answer would reach the master after
        # newer frames and pass for the answer to one of them. A missing answer is what the
        # feedback watchdog is for. (In lockstep every frame is handled at its own time.)
        self.reply_deadline = protocol.reply_window / protocol.rate_hz
        self.late_frames = 0  # frames applied but not answered, for being handled too late

    # fault injection ------------------------------------------------------------------------------

    def inject(self, **faults) -> None:
        """Set injected faults, e.g. inject(silent=True) or inject(delay=0.02)."""
        for k, v in faults.items():
            if not hasattr(self.faults, k):
                raise AttributeError(f"no fault {k!r}")
            setattr(self.faults, k, v)

    def raise_fault(self, code: int) -> None:  # pragma: no cover - protocol specific
        raise NotImplementedError

    def move_externally(self, position: float, at: float | None = None) -> None:
        """A hand moves the joint (compliant mode, teaching): the actual position becomes this,
        at time `at` [s, the drive's clock; default now]."""
        with self.lock:
            self.dyn.moved_to(position, self.clock.now() if at is None else at)

    def _too_late(self, at: float) -> bool:
        """Whether a frame on the bus at `at` [s, the drive's clock] is handled too late to be
        answered (see reply_deadline); counts it in late_frames if so."""
        late = self.clock.now() - at > self.reply_deadline
        self.late_frames += late
        return late

    def _reply(self, send, *args) -> None:
        """Send a reply through `send`, unless silent, dropped, or later (on the drive's clock)
        when delayed."""
        if self.faults.silent or (self.faults.drop and self.rng.random() < self.faults.drop):
            return
        self.frames_sent += 1
        if self.faults.delay > 0:
            self.clock.after(self.faults.delay, send, *args)
        else:
            send(*args)

    def following_error_exceeded(self, now: float) -> bool:
        """The drive's own following-error detection: beyond the window for longer than the time."""
        window = self.spec.following_error_window * self.spec.scale
        if abs(self.dyn.target - self.dyn.position) <= window:
            self.beyond_since = None
            return False
        if self.beyond_since is None:
            self.beyond_since = now
        return now - self.beyond_since >= self.protocol.following_error_time

    def tick(self, now: float) -> None:  # pragma: no cover - protocol specific
        """Called about every millisecond on the wall clock (by the group's watchdog thread), at
        every step of virtual time in lockstep. It steps the joint
        only when it is not following setpoints (the setpoints step it then, at their bus
        times: a tick stepping on while the thread that handles them was held up would run the
        joint ahead of setpoints already on the bus)."""
