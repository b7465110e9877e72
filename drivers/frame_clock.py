"""The clocks the drivers run on: when a received frame was on the bus, what time it is, how a
cycle waits, and periodic and delayed actions (heartbeats, a drive's timers, late replies).

``FrameClock`` is the wall clock (time.monotonic() [s]), for hardware and for timing runs.
python-can stamps every received frame on the system clock: SocketCAN with the kernel's
receive time, the virtual bus with the sender's send time. That is when the frame was on the
bus, however late the thread that handles it gets to run; the time a callback runs is not (a
stall of the receiving thread would age every drive's feedback at once, and feedback that came
on time would look as if it came after the next cycle's setpoints).

A frame sent at a fixed period (the master's heartbeat) goes out by python-can's own cyclic
sender on the wall clock (FrameClock.send_periodic, CyclicSend): the bus's own where its
interface has one (SocketCAN: the kernel's broadcast manager, which times the frames itself),
else python-can's ThreadBasedCyclicSendTask, a thread that sends on absolute times (the n-th
frame is due n periods after the first, so a slow send or a late wake-up delays that frame,
never the ones after it). The thread sends under the caller's lock (canopen's
network.send_lock, which its PDOs and SYNC take), a fresh copy of the frame each time (a wrapper
that stamps sent frames stamps each at its own send), and a can.CanError of one send is handed
to the caller and the task goes on. A bus wrapper (drivers.bus.InstrumentedBus,
drivers.lockstep.LockstepBus) has no cyclic sender of its own: through one it is the thread, on
the wrapper's send, so that the wrapper sees every frame.

The periodic actions of simulations (Periodic: the virtual drives' timers and heartbeats) run
on absolute times too (due k periods after the start; a step longer than a period runs the
action once and goes on with the next due time after now, as drivers.lockstep's ticker does).

The lockstep clock (drivers.lockstep.LockstepClock) offers the same methods on virtual time,
for dry runs and tests on the virtual bus; its send_periodic is a ticker on virtual time, since
python-can's cyclic tasks know only the wall clock (through a LockstepBus a wall-clock thread
would send at wall times between the lockstep's cycles, not at virtual ones).
"""

from __future__ import annotations

import copy
import logging
import math
import threading
import time

import can
from can.broadcastmanager import ThreadBasedCyclicSendTask

log = logging.getLogger(__name__)

STOP_JOIN = 1.0  # [s, wall] how long stop() waits for a periodic thread beyond its period


def send_guarded(bus: can.BusABC, msg: can.Message, lock=None, on_error=None) -> None:
    """Send a copy of msg on bus (under `lock`, if given); a can.CanError goes to on_error(exc)
    (default: a warning in the log) instead of being raised."""
    try:
        if lock is None:
            bus.send(copy.copy(msg))
        else:
            with lock:
                bus.send(copy.copy(msg))
    except can.CanError as exc:
        if on_error is None:
            log.warning("periodic frame 0x%X not sent: %s", msg.arbitration_id, exc)
        else:
            on_error(exc)


class _GuardedSender:
    """What python-can's cyclic thread sends through: send_guarded on the real bus."""

    def __init__(self, bus: can.BusABC, lock, on_error):
        self.bus, self.lock, self.on_error = bus, lock, on_error

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        send_guarded(self.bus, msg, self.lock, self.on_error)


def has_cyclic_sender(bus: can.BusABC) -> bool:
    """Whether the bus's interface has a cyclic sender of its own (it overrides python-can's
    thread-based default, as SocketCAN does with the kernel's broadcast manager)."""
    return type(bus)._send_periodic_internal is not can.BusABC._send_periodic_internal


class CyclicSend:
    """msg every `period` [s] on `bus` by python-can, the first at once (the module's
    docstring): the bus's own cyclic sender where it has one (lock and on_error do not apply:
    the interface sends), else python-can's ThreadBasedCyclicSendTask through send_guarded
    (under `lock`; on_error(exc) for a can.CanError, the task going on). stop() ends it: no
    frame is sent after it returns."""

    def __init__(self, bus: can.BusABC, msg: can.Message, period: float, lock=None, on_error=None):
        self.period = period
        self._stopped = False
        if has_cyclic_sender(bus):
            self.native = True
            self._task = bus.send_periodic(msg, period)
        else:
            self.native = False
            self._task = ThreadBasedCyclicSendTask(_GuardedSender(bus, lock, on_error), threading.Lock(), msg, period)

    def stop(self) -> None:
        """End the sending (a second call does nothing). A cyclic sender of the interface's that
        cannot be told to stop (its bus already shut down, which stops its tasks) is noted."""
        if self._stopped:
            return
        self._stopped = True
        try:
            self._task.stop()
        except can.CanError as exc:
            log.info("cyclic frame's task not stopped by its interface: %s (its bus already shut down?)", exc)
        thread = getattr(self._task, "thread", None)  # the thread sleeps out its period, then ends
        if thread is not None and thread is not threading.current_thread():
            thread.join(self.period + STOP_JOIN)


class Periodic:
    """A periodic action on its own thread: fn(now [s]) when due, every `period` [s] from the
    start on absolute times (a call that ends after the next due time skips to the first due
    time after now: one call per step, as a held-up thread would), until stop()."""

    def __init__(self, period: float, fn, name: str):
        if not period > 0:
            raise ValueError(f"{name}: a periodic action needs a period > 0, got {period}")
        self.period, self.fn = period, fn
        self._stop = threading.Event()
        self._next = time.monotonic() + period
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _wait(self) -> float:
        """How long [s] until the next due time (>= 0), that time moved past now if missed."""
        now = time.monotonic()
        if now >= self._next + self.period:
            self._next += self.period * math.floor((now - self._next) / self.period)
        return max(self._next - now, 0.0)

    def _run(self) -> None:
        while not self._stop.wait(self._wait()):
            self._next += self.period
            self.fn(time.monotonic())

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(STOP_JOIN)


class FrameClock:
    """The wall clock: time.monotonic() [s], and frames' bus timestamps [s, system clock]
    converted onto it.

    Each frame is converted on its own: its delay is the system clock now minus its
    timestamp, its time is the monotonic clock now minus that delay; a stepped system clock
    (NTP at boot, someone setting the date) shifts no later frame. A delay outside
    [0, TOLERANCE] (up to a millisecond early counts as now) is not a bus time on this clock:
    an adapter that counts from its own start, or a clock stepped between the frame and now.
    Such a frame is timed when it is handled, and a warning says so once."""

    TOLERANCE = 1.0
    EARLY = 0.001
    lockstep = False  # time is the host's: a busy host shows in every figure

    def __init__(self, name: str = "bus"):
        self.name = name
        self.foreign = 0  # frames timed when handled, their timestamps not on this clock

    def now(self) -> float:
        return time.monotonic()

    def monotonic(self, timestamp: float | None) -> float:
        """timestamp: a received frame's python-can timestamp [s] (None or 0: it has none)."""
        now = time.monotonic()
        if not timestamp:
            return now
        delay = time.time() - timestamp
        if -self.EARLY <= delay <= self.TOLERANCE:
            return now - max(delay, 0.0)
        self.foreign += 1
        if self.foreign == 1:
            log.warning("%s: a frame's timestamp is %.3f s from the system clock; frames like it are "
                        "timed when they are handled", self.name, delay)
        return now

    def pause(self, seconds: float) -> None:
        """Give the drives `seconds` [s] to answer what was sent (a set-up step)."""
        time.sleep(seconds)

    def wait_until(self, deadline: float, spin: float) -> None:
        """Until `deadline` [s]: sleep until `spin` [s] before it, then spin (a cycle's start)."""
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            if left > spin:
                time.sleep(left - spin)

    def settle(self) -> None:
        """On the wall clock frames are answered when they are: nothing to wait for."""

    def every(self, period: float, fn, name: str) -> Periodic:
        """fn(now) every `period` [s] on a thread of its own; stop() ends it."""
        return Periodic(period, fn, name)

    def send_periodic(self, bus: can.BusABC, msg: can.Message, period: float, lock=None,
                      on_error=None) -> CyclicSend:
        """msg on bus every `period` [s] by python-can's cyclic sender (CyclicSend); stop() ends it."""
        return CyclicSend(bus, msg, period, lock, on_error)

    def after(self, delay: float, fn, *args) -> None:
        """fn(*args) in `delay` [s], on a timer thread."""
        threading.Timer(delay, fn, args).start()
