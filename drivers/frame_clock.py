"""When a received frame was on the bus, on the clock the streamer runs on (time.monotonic()).

python-can stamps every received frame on the system clock: SocketCAN with the kernel's
receive time, the virtual bus with the sender's send time. That is when the frame was on the
bus, however late the thread that handles it gets to run; the time a callback runs is not (a
stall of the receiving thread would age every drive's feedback at once, and feedback that came
on time would look as if it came after the next cycle's setpoints).
"""

from __future__ import annotations

import logging
import time

log = logging.getLogger(__name__)


class FrameClock:
    """Converts frames' bus timestamps [s, system clock] into time.monotonic() [s].

    Each frame is converted on its own: its delay is the system clock now minus its
    timestamp, its time is the monotonic clock now minus that delay; a stepped system clock
    (NTP at boot, someone setting the date) shifts no later frame. A delay outside
    [0, TOLERANCE] (up to a millisecond early counts as now) is not a bus time on this clock:
    an adapter that counts from its own start, or a clock stepped between the frame and now.
    Such a frame is timed when it is handled, and a warning says so once."""

    TOLERANCE = 1.0
    EARLY = 0.001

    def __init__(self, name: str = "bus"):
        self.name = name
        self.foreign = 0  # frames timed when handled, their timestamps not on this clock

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
