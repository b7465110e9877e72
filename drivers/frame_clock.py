"""The clocks the drivers run on: when a received frame was on the bus, what time it is, how a
cycle waits, and periodic and delayed actions (heartbeats, a drive's timers, late replies).

``FrameClock`` is the wall clock (time.monotonic() [s]), for hardware and for timing runs.
python-can stamps every received frame on the system clock: SocketCAN with the kernel's
receive time, the virtual bus with the sender's send time. That is when the frame was on the
bus, however late the thread that handles it gets to run; the time a callback runs is not (a
stall of the receiving thread would age every drive's feedback at once, and feedback that came
on time would look as if it came after the next cycle's setpoints).

The lockstep clock (drivers.lockstep.LockstepClock) offers the same methods on virtual time,
for dry runs and tests on the virtual bus.
"""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger(__name__)


class Periodic:
    """A periodic action on its own thread: fn(now [s]) every `period` [s] until stop()."""

    def __init__(self, period: float, fn, name: str):
        self.period, self.fn = period, fn
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.fn(time.monotonic())

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(1.0)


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

    def after(self, delay: float, fn, *args) -> None:
        """fn(*args) in `delay` [s], on a timer thread."""
        threading.Timer(delay, fn, args).start()
