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

    The offset between the two clocks is taken once, at construction. An interface whose
    timestamps are on another clock (some USB adapters count from their own start) shows at
    its first frame, which is then more than TOLERANCE [s] from now: from then on the callback's
    own time is used, and a warning says so. A time is never later than now (a stepped system
    clock can only make feedback look older, which the feedback watchdog answers by stopping)."""

    TOLERANCE = 1.0

    def __init__(self, name: str = "bus"):
        self.name = name
        self._offset = time.monotonic() - time.time()
        self.on_bus_time: bool | None = None  # None until the first frame with a timestamp

    def monotonic(self, timestamp: float | None) -> float:
        """timestamp: a received frame's python-can timestamp [s] (None or 0: it has none)."""
        now = time.monotonic()
        if not timestamp:
            return now
        t = timestamp + self._offset
        if self.on_bus_time is None:
            self.on_bus_time = abs(now - t) < self.TOLERANCE
            if not self.on_bus_time:
                log.warning("%s: frame timestamps are %.1f s from the system clock; feedback is "
                            "timed when it is handled instead", self.name, now - t)
        return min(t, now) if self.on_bus_time else now
