"""Kinesthetic teaching: the person moves the robot itself.

The drives go compliant (MIT mode: kp = kd = 0 and no torque; CiA 402: power stage off), the
joints are read at a fixed rate (>= 100 Hz), forward kinematics and the grasp's inverse give the
spindle pose ``(y, z, theta)`` in the task frame, the gripper position gives ``delta``, and the
operator marks contact-state changes by typing the new formation's label and Enter (an empty
line keeps the previous label, ``q`` ends the recording). The result is a demonstration
(pbd-demo/1, source "robot").

Time [s] is the arm's clock's (drivers.frame_clock): on hardware the wall clock, sample k taken
at t0 + k / rate and kept when every drive's answer was on the bus within 0.8 of a period. On
virtual drives stepped with the master (drivers.lockstep) it is virtual time: each sample moves
it on by one period, the drives' and the master's heartbeats and timers run on it, and each
sample waits until every drive has handled the request and its answer is in (a stuck simulation
is a LockstepTimeout after the lockstep's timeout, not an end of the session). A stall of the
host then changes no sample, and the same dry run records the same samples. Virtual time is kept
from running ahead of the wall clock (``pace``), so that a person at the keyboard (labels,
Ctrl-C) sees the session in real time; on a busy host it falls behind, which nothing judges.

A session that ends otherwise keeps what it recorded up to then: Ctrl-C or SIGTERM (taken as a
request between samples, pbd.exits.stop_requests, never raised inside a lock's release), a drive
fault, a bus that fails (a send raises) or falls silent (no sample in ``LOST_AFTER``
seconds) end the recording, and ``Recording.ended`` says why; the samples before are a valid
demonstration like any other.

For dry runs on virtual drives, ``Follower`` plays the part of the person: it moves the virtual
joints along a demonstration's C-space path (through IK) by its time law (position at time t of
the demonstration, linear between samples; in lockstep a function of virtual time) and types its
labels when they begin.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import can
import numpy as np

from drivers.errors import DriverError, LockstepTimeout
from pbd.errors import InputError
from pbd.exits import stop_requests
from pbd.io.demo import RATE_RANGE, Demonstration

log = logging.getLogger(__name__)


class Annotator:
    """Operator annotations: each line is a formation label that applies from the moment it
    arrives (on `clock`, [s]); "q" (or the end of the stream) ends the recording. Lines come
    from a text stream (stdin), read on a thread of its own, or are put() by the Follower, at
    once (in lockstep: at the virtual time it types them)."""

    def __init__(self, stream=None, clock=time.monotonic):
        self.events: list[tuple[float, str]] = []
        self.finished = threading.Event()
        self._clock = clock
        if stream is not None:
            threading.Thread(target=self._read, args=(stream,), name="annotations", daemon=True).start()

    def put(self, line: str) -> None:
        """A line typed now."""
        text = line.strip()
        if text == "q":
            self.finished.set()
        elif text:
            self.events.append((self._clock(), text))

    def _read(self, stream) -> None:
        for line in stream:
            self.put(line)
            if self.finished.is_set():
                return
        self.finished.set()

    def label_at(self, t: float) -> str:
        label = ""
        for when, text in self.events:
            if when <= t:
                label = text
            else:
                break
        return label


#: Teaching reads the drives at rates from this [Hz] up to RATE_RANGE's top.
MIN_RATE_HZ = 100.0
#: A bus on which no sample was complete for this long [s] counts as lost.
LOST_AFTER = 0.5
#: Recording.ended after Ctrl-C.
INTERRUPTED = "interrupted (Ctrl-C)"


@dataclass
class Recording:
    """demo: what was recorded; out_of_plane: the largest distance of the spindle from the task
    plane [m]; ended: why the session ended before its end ('q', the end of the annotations or
    the duration) -- "interrupted (Ctrl-C)", a drive fault or a lost bus -- or None."""

    demo: Demonstration
    out_of_plane: float
    ended: str | None = None


def record(arm, robot, task, rate_hz: float = 100.0, annotator: Annotator | None = None,
           duration: float | None = None, name: str = "taught", max_out_of_plane: float = 0.005,
           pace: bool = True) -> Recording:
    """Record a demonstration from a connected ArmDriver whose joints are `robot`'s trajectory
    joints (same names), on the arm's clock (see the module's docstring). Stops after `duration`
    [s] or when the annotator finishes; Ctrl-C, a drive fault or a lost bus stop it too, keeping
    what was recorded (``Recording.ended``). pace: in lockstep, keep virtual time from running
    ahead of the wall clock (False: as fast as the host goes, for tests); the wall clock is its
    own pace. Raises LockstepTimeout when a lockstep sample is not answered within the
    lockstep's timeout."""
    if not MIN_RATE_HZ <= rate_hz <= RATE_RANGE[1]:
        raise InputError(f"teaching reads the drives at {MIN_RATE_HZ:g}-{RATE_RANGE[1]:g} Hz, got {rate_hz:g}")
    idx = [arm.joints.index(j) for j in robot.joints]
    period = 1.0 / rate_hz
    from drivers.streaming import answers_after

    clock = arm.clock
    window = arm.config.protocol.reply_window / arm.config.protocol.rate_hz  # how soon drives answer [s]
    arm.begin_compliant()
    t0 = clock.now()
    wall0 = time.monotonic()  # t0 on the wall clock, for the pace
    samples = []  # (t [s], joint positions, label): one append a sample, so a Ctrl-C never splits one
    k = skipped = 0
    sent = -np.inf  # when the previous request had gone out
    last = t0  # when the last complete sample was taken
    ended = None
    try:
        with stop_requests() as stop:
            while True:
                if stop.is_set():  # Ctrl-C or SIGTERM, taken between samples
                    ended = INTERRUPTED
                    break
                if pace or not clock.lockstep:
                    _sleep_until(wall0 + k * period)
                clock.wait_until(t0 + k * period, 0.0)  # lockstep: virtual time moves on to it
                now = clock.now()
                arm.sample_compliant()
                after = float(answers_after(now, sent, window))  # not an answer to the previous request
                sent = clock.now()
                st = _answers_to(arm, after, now + 0.8 * period)
                faults = (st or arm.read_state()).faults
                if faults:
                    joint, code, text = faults[0]
                    ended = f"drive fault: {joint} 0x{code:04X} {text}"
                    break
                if k > 2:
                    if st is None:
                        skipped += 1
                    else:
                        samples.append((now - t0, st.positions[idx], annotator.label_at(now) if annotator else ""))
                        last = now
                if now - last > LOST_AFTER:
                    ended = f"bus lost: no complete sample for {now - last:.2f} s"
                    break
                k += 1
                if duration is not None and now - t0 >= duration:
                    break
                if annotator is not None and annotator.finished.is_set():
                    break
    except KeyboardInterrupt:  # raised otherwise than through stop_requests' handlers
        ended = INTERRUPTED
    except LockstepTimeout:
        raise  # the simulation is stuck: no end of the session, an error
    except (can.CanError, DriverError) as exc:
        ended = f"bus lost: {exc}"
    if ended is not None:
        log.debug("teaching ended early after %.2f s (%d samples): %s", clock.now() - t0, len(samples), ended)
    if len(samples) < 2:
        if ended == INTERRUPTED:
            raise KeyboardInterrupt
        if ended is not None:
            raise DriverError(f"teaching ended by {ended} before anything was recorded")
        raise InputError("nothing recorded")
    if skipped:
        log.warning("%d of %d samples left out: not every drive answered within 0.8 of a period",
                    skipped, skipped + len(samples))
    ts, Q, labels = (list(column) for column in zip(*samples))
    q, off = robot.cspace(np.array(Q))
    worst = float(np.abs(off[:, 0]).max())
    if worst > max_out_of_plane:
        log.warning("the spindle left the task plane by %.1f mm while teaching", 1e3 * worst)
    t = np.array(ts)
    demo = Demonstration(name=name, t=t - t[0], q=q, wrench={}, label=labels if annotator else None, true_q=None,
                         true_state=None, true_noise=None, rate_hz=rate_hz, source="robot",
                         meta={"task": task.name, "robot": robot.config.model.name})
    return Recording(demo, worst, ended)


def _sleep_until(deadline: float) -> None:
    """Until `deadline` [s, time.monotonic()], in sleeps of at most half a millisecond."""
    while (left := deadline - time.monotonic()) > 0:
        time.sleep(min(left, 0.0005))


def _answers_to(arm, after: float, until: float):
    """The arm's state once every drive's feedback was on the bus after `after` [s, the arm's
    clock], or None if one's was not by `until`: a sample must not put one joint's position from
    an earlier request beside the others' (that configuration never existed). In lockstep the
    clock's settle() waits until every drive has handled the request and its answer is in: what
    has not come then (a silent drive) does not come."""
    clock = arm.clock
    clock.settle()
    while True:
        st = arm.read_state()
        if np.all(st.stamps > after):
            return st
        if clock.lockstep or clock.now() >= until:
            return None
        time.sleep(0.0002)


class Follower:
    """Moves virtual drives along a demonstration, as a person would, and types its labels.

    demo: the demonstration to follow (its measured q); robot: the RobotModel (IK); names: the
    drives' joint order; speed: how much faster than the demonstration it moves."""

    STEP = 0.0005  # [s] in lockstep the hand moves at each step of virtual time, at most this often

    def __init__(self, demo: Demonstration, robot, names: list[str], speed: float = 1.0):
        from robot.retarget import solve_waypoints

        self.demo, self.speed = demo, speed
        self.labels = demo.label or [""] * len(demo.t)
        self.drives = self.lines = None
        Q, _ = solve_waypoints(robot, demo.q)
        self.columns = [robot.joints.index(n) for n in names]
        self.Q = Q
        self.done = threading.Event()
        self._begin = 0.0  # [s, the drives' clock] when the demonstration's time 0 is
        self._typed = None  # the label typed last
        self._ticker = None

    def start_positions(self) -> np.ndarray:
        return self.Q[0][self.columns]

    def at(self, el: float) -> tuple[np.ndarray, str]:
        """The joints [drives' order, joint units] `el` [s] into the demonstration by its time
        law (linear between its samples; the last one after its end) and the label then."""
        t = self.demo.t
        k = min(max(int(np.searchsorted(t, el, side="right") - 1), 0), len(t) - 1)
        f = (el - t[k]) / (t[k + 1] - t[k]) if k + 1 < len(t) else 0.0
        q = self.Q[k] + f * (self.Q[min(k + 1, len(t) - 1)] - self.Q[k])
        return q[self.columns], self.labels[k]

    def start(self, drives, lines=None, delay: float = 0.1) -> None:
        """Start moving `drives` (VirtualDrives) `delay` [s] from now on their clock, typing the
        labels into `lines` (an object with put(str), e.g. an Annotator). In lockstep the hand
        moves at each step of virtual time, in the thread that steps it; on the wall clock on a
        thread of its own, about every millisecond."""
        self.drives, self.lines = drives, lines
        self._begin = drives.clock.now() + delay
        if drives.lockstep is not None:
            self._ticker = drives.lockstep.every(self.STEP, self._tick, "follower")
        else:
            threading.Thread(target=self._run, name="follower", daemon=True).start()

    def _move(self, now: float) -> bool:
        """Move the joints to where they are at `now` [s, the drives' clock]; whether the end
        of the demonstration has passed (the last position held, "q" typed)."""
        el = (now - self._begin) * self.speed
        if el < 0:
            return False
        if el > self.demo.t[-1]:
            self.drives.move_joints(self.Q[-1][self.columns])
            if self.lines is not None:
                self.lines.put("q\n")
            self.done.set()
            return True
        q, label = self.at(el)
        self.drives.move_joints(q)
        if self.lines is not None and label and label != self._typed:
            self.lines.put(label + "\n")
            self._typed = label
        return False

    def _tick(self, now: float) -> None:
        if self._move(now):
            self._ticker.stop()

    def _run(self) -> None:
        _sleep_until(self._begin)
        while not self._move(time.monotonic()):
            time.sleep(0.001)
