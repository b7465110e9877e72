"""Lockstep: the master and the virtual drives stepped together on virtual time, as
ros2_control's mock hardware is, so that a dry run is judged on the drives' behaviour and not
on the host's scheduler.

Real frames still go over python-can's virtual bus and the virtual drives still implement the
protocol's device side (drivers.cia402.device, drivers.mit.device); what lockstep changes is
time:

- virtual time [s] starts at START and moves only when the master starts a cycle
  (LockstepClock.wait_until: to the cycle's deadline, by exactly one period unless the master
  itself was made late, Lockstep.stall; teaching, pbd.teach.robot: by one sampling period)
  or when a test waits (Lockstep.advance_to). Every
  periodic action (the drives' own timers, the heartbeats of master and drives) and every
  delayed action (a late reply) runs on it, when virtual time reaches it;
- within a cycle the master's frames are on the bus at the cycle's time, the drives' answers
  REPLY_SHARE of the reply window (ProtocolConfig.reply_window) later;
- after sending, the master waits (Lockstep.settle) until every frame on the channel has been
  handled by every bus it went to, the answers included: a cycle's feedback is complete before
  the next cycle starts, whatever the host's load. A drive that does not answer (silent,
  dropped or delayed reply) is not waited for: its frames were handled all the same, and the
  feedback watchdog sees the missing answer. The wait is bounded by `timeout` [s, wall
  clock]; running out of it is a LockstepTimeout (the simulation is stuck), never a stop.

Frames are counted by LockstepBus, a wrapper around each side's bus: a frame is expected by
every other wrapped bus when it is sent, and handled by one when its reader (the python-can
Notifier) asks for the next frame, i.e. after every listener has run. Only wrapped buses may
send on a lockstep channel: a frame from elsewhere is not expected, and the next settle() is a
LockstepOverrun naming the bus that handled it (else every later cycle would settle early). A
send that fails, whatever the exception, is not expected of anyone.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading

import can

from drivers.errors import LockstepOverrun, LockstepTimeout
from drivers.frame_clock import send_guarded

log = logging.getLogger(__name__)

START = 1.0  # [s] virtual time at creation: no bus time is 0, which means "none yet"
REPLY_SHARE = 0.5  # the drives' answers are on the bus this share of the reply window after the cycle
TIMEOUT = 5.0  # [s, wall] a cycle's exchange takes well under a millisecond of work
SLACK = 1e-9  # [s] virtual times this close count as equal (sums of periods are not exact)


class _Ticker:
    """fn(now) once virtual time has reached next, then next moves on by period [s] (> 0)
    past now: a step longer than the period runs it once, as a held-up thread would."""

    def __init__(self, owner: "Lockstep", period: float, fn, name: str):
        if not period > 0:
            raise ValueError(f"{name}: a periodic action needs a period > 0, got {period}")
        self.owner, self.period, self.fn, self.name = owner, period, fn, name
        self.next = owner.t + period

    def due(self, t: float) -> bool:
        if t < self.next - SLACK:
            return False
        while self.next <= t + SLACK:
            self.next += self.period
        return True

    def stop(self) -> None:
        self.owner._remove(self)


class LockstepBus(can.BusABC):
    """A side's bus on a lockstep channel: frames pass through unchanged; they are counted
    for Lockstep.settle (see the module's docstring). shutdown() leaves the lockstep (no frame
    is expected of this bus after) and the inner bus to its owner."""

    def __init__(self, inner: can.BusABC, owner: "Lockstep", name: str):
        self.inner, self.owner, self.name = inner, owner, name
        self.expected = self.handled = 0
        self._pending = False  # a frame handed to the reader, not yet handled
        super().__init__(channel=getattr(inner, "channel_info", name))
        self.channel_info = f"lockstep {inner.channel_info}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        others = self.owner._expect(self)
        sent = False
        try:
            self.inner.send(msg, timeout)
            sent = True
        finally:
            if not sent:  # not sent, whatever the error: no bus waits for it
                self.owner._unexpect(others)

    def _recv_internal(self, timeout):
        if self._pending:
            self._pending = False
            self.owner._handled(self)
        msg = self.inner.recv(timeout)
        if msg is not None and not msg.is_error_frame:
            self._pending = True
        return msg, False

    @property
    def state(self):
        return self.inner.state

    def shutdown(self) -> None:
        self.owner._leave(self)
        super().shutdown()


class LockstepClock:
    """The clock a side runs on in lockstep (the methods of drivers.frame_clock.FrameClock):
    now() is virtual time; a received frame was on the bus `frame_delay` [s] after the
    current cycle's time (0 for the master's frames as the drives see them, the answer delay
    for the drives' as the master sees them)."""

    lockstep = True  # time is virtual: the host's load shows in no figure

    def __init__(self, owner: "Lockstep", frame_delay: float, name: str):
        self.owner, self.frame_delay, self.name = owner, frame_delay, name
        self.foreign = 0

    def now(self) -> float:
        return self.owner.t

    def monotonic(self, timestamp: float | None) -> float:
        return self.owner.t + self.frame_delay

    def pause(self, seconds: float) -> None:
        """A set-up step's wait: until what was sent is answered (no virtual time passes)."""
        self.owner.settle()

    def wait_until(self, deadline: float, spin: float) -> None:
        self.owner.advance_to(deadline)

    def settle(self) -> None:
        self.owner.settle()

    def every(self, period: float, fn, name: str) -> _Ticker:
        return self.owner.every(period, fn, name)

    def send_periodic(self, bus: can.BusABC, msg: can.Message, period: float, lock=None,
                      on_error=None) -> _Ticker:
        """msg on bus every `period` [s] of virtual time (a ticker, the first a period from
        now; python-can's cyclic tasks run on the wall clock), sent as FrameClock's are
        (drivers.frame_clock.send_guarded: a copy, under `lock`, a can.CanError to on_error)."""
        return self.owner.every(period, lambda now: send_guarded(bus, msg, lock, on_error),
                                f"cyclic 0x{msg.arbitration_id:X}")

    def after(self, delay: float, fn, *args) -> None:
        self.owner.after(delay, fn, *args)


class Lockstep:
    """Virtual time and the frame counts of one virtual channel. period [s]: the control cycle
    (test waits step by it); reply_delay [s]: how long after a cycle's frames the drives'
    answers are on the bus; timeout [s, wall]: how long settle() waits."""

    def __init__(self, period: float, reply_delay: float, timeout: float = TIMEOUT):
        self.period, self.reply_delay, self.timeout = period, reply_delay, timeout
        self.t = START
        self._cond = threading.Condition()
        self._buses: list[LockstepBus] = []
        self._tickers: list[_Ticker] = []
        self._timers: list = []  # heap of (due, order, fn, args)
        self._order = itertools.count()

    # -- the two sides ----------------------------------------------------------------------------

    def wrap(self, bus: can.BusABC, name: str) -> LockstepBus:
        wrapped = LockstepBus(bus, self, name)
        with self._cond:
            self._buses.append(wrapped)
        return wrapped

    def clock(self, frame_delay: float, name: str) -> LockstepClock:
        return LockstepClock(self, frame_delay, name)

    def master_clock(self) -> LockstepClock:
        return self.clock(self.reply_delay, "lockstep master")

    # -- frame counts (called by LockstepBus) --------------------------------------------------

    def _expect(self, sender: LockstepBus) -> list[LockstepBus]:
        with self._cond:
            others = [b for b in self._buses if b is not sender]
            for b in others:
                b.expected += 1
            return others

    def _unexpect(self, others: list[LockstepBus]) -> None:
        with self._cond:
            for b in others:
                b.expected -= 1

    def _handled(self, bus: LockstepBus) -> None:
        with self._cond:
            bus.handled += 1
            self._cond.notify_all()

    def _leave(self, bus: LockstepBus) -> None:
        with self._cond:
            if bus in self._buses:
                self._buses.remove(bus)
            self._cond.notify_all()

    def _overrun(self) -> dict[str, tuple[int, int]]:
        return {b.name: (b.handled, b.expected) for b in self._buses if b.handled > b.expected}

    def _settled(self) -> bool:
        return all(b.handled >= b.expected for b in self._buses) or bool(self._overrun())

    def settle(self) -> None:
        """Wait until every frame sent on the channel has been handled by every bus it went to
        (the answers to it included); LockstepTimeout after `timeout` [s, wall]. A bus that
        handled more frames than the lockstep's buses sent it is a LockstepOverrun naming it
        (a sender outside the lockstep: counting on, every later cycle would settle early)."""
        with self._cond:
            settled = self._cond.wait_for(self._settled, self.timeout)
            over = self._overrun()
            if over:
                raise LockstepOverrun(over)
            if not settled:
                raise LockstepTimeout(self.timeout, {b.name: (b.handled, b.expected) for b in self._buses})

    # -- virtual time ---------------------------------------------------------------------------

    def every(self, period: float, fn, name: str) -> _Ticker:
        ticker = _Ticker(self, period, fn, name)
        with self._cond:
            self._tickers.append(ticker)
        return ticker

    def _remove(self, ticker: _Ticker) -> None:
        with self._cond:
            if ticker in self._tickers:
                self._tickers.remove(ticker)

    def after(self, delay: float, fn, *args) -> None:
        with self._cond:
            heapq.heappush(self._timers, (self.t + delay, next(self._order), fn, args))

    def advance_to(self, t: float) -> None:
        """Settle, move virtual time to t [s] (never back), run what is due by then (timers in
        their order, then the periodic actions in the order they were added), settle."""
        self.settle()
        with self._cond:
            self.t = max(self.t, t)
            due = []
            while self._timers and self._timers[0][0] <= self.t + SLACK:
                due.append(heapq.heappop(self._timers))
            tickers = [k for k in self._tickers if k.due(self.t)]
        for _, _, fn, args in due:
            fn(*args)
        for k in tickers:
            k.fn(self.t)
        self.settle()

    def stall(self, seconds: float) -> None:
        """The master is held up for `seconds` [s] of virtual time (a test of late cycles):
        the drives' timers run meanwhile, as they would."""
        self.advance_to(self.t + seconds)

    def wait(self, seconds: float) -> None:
        """Let `seconds` [s] of virtual time pass one period at a time (nothing is sent)."""
        for _ in range(max(1, round(seconds / self.period))):
            self.advance_to(self.t + self.period)
