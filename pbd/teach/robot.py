"""Kinesthetic teaching: the person moves the robot itself.

The drives go compliant (MIT mode: kp = kd = 0 and no torque; CiA 402: power stage off), the
joints are read at a fixed rate (>= 100 Hz), forward kinematics and the grasp's inverse give the
spindle pose ``(y, z, theta)`` in the task frame, the gripper position gives ``delta``, and the
operator marks contact-state changes by typing the new formation's label and Enter (an empty
line keeps the previous label, ``q`` ends the recording). The result is a demonstration
(pbd-demo/1, source "robot").

A session that ends otherwise keeps what it recorded up to then: Ctrl-C (KeyboardInterrupt), a
drive fault, a bus that fails (a send raises) or falls silent (no sample in ``LOST_AFTER``
seconds) end the recording, and ``Recording.ended`` says why; the samples before are a valid
demonstration like any other.

For dry runs on virtual drives, ``Follower`` plays the part of the person: it moves the virtual
joints along a demonstration's C-space path (through IK) and types its labels on time.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass

import can
import numpy as np

from drivers.errors import DriverError
from pbd.errors import InputError
from pbd.io.demo import RATE_RANGE, Demonstration

log = logging.getLogger(__name__)


class Annotator:
    """Operator annotations from a text stream (stdin): each line is a formation label that
    applies from the moment it arrives; "q" (or the end of the stream) ends the recording."""

    def __init__(self, stream, clock=time.monotonic):
        self.events: list[tuple[float, str]] = []
        self.finished = threading.Event()
        self._clock = clock
        self._thread = threading.Thread(target=self._read, args=(stream,), name="annotations", daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            text = line.strip()
            if text == "q":
                break
            if text:
                self.events.append((self._clock(), text))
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
           duration: float | None = None, name: str = "taught", max_out_of_plane: float = 0.005) -> Recording:
    """Record a demonstration from a connected ArmDriver whose joints are `robot`'s trajectory
    joints (same names). Stops after `duration` [s] or when the annotator finishes; Ctrl-C, a
    drive fault or a lost bus stop it too, keeping what was recorded (``Recording.ended``)."""
    if not MIN_RATE_HZ <= rate_hz <= RATE_RANGE[1]:
        raise InputError(f"teaching reads the drives at {MIN_RATE_HZ:g}-{RATE_RANGE[1]:g} Hz, got {rate_hz:g}")
    idx = [arm.joints.index(j) for j in robot.joints]
    period = 1.0 / rate_hz
    from drivers.streaming import answers_after

    window = arm.config.protocol.reply_window / arm.config.protocol.rate_hz  # how soon drives answer [s]
    arm.begin_compliant()
    t0 = time.monotonic()
    ts, Q, labels = [], [], []
    k = skipped = 0
    sent = -np.inf  # when the previous request had gone out
    last = t0  # when the last complete sample was taken
    ended = None
    try:
        while True:
            deadline = t0 + k * period
            while (left := deadline - time.monotonic()) > 0:
                time.sleep(min(left, 0.0005))
            now = time.monotonic()
            arm.sample_compliant()
            after = float(answers_after(now, sent, window))  # not an answer to the previous request
            sent = time.monotonic()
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
                    ts.append(now - t0)
                    Q.append(st.positions[idx])
                    labels.append(annotator.label_at(now) if annotator else "")
                    last = now
            if now - last > LOST_AFTER:
                ended = f"bus lost: no complete sample for {now - last:.2f} s"
                break
            k += 1
            if duration is not None and now - t0 >= duration:
                break
            if annotator is not None and annotator.finished.is_set():
                break
    except KeyboardInterrupt:
        ended = INTERRUPTED
    except (can.CanError, DriverError) as exc:
        ended = f"bus lost: {exc}"
    if ended is not None:
        log.debug("teaching ended early after %.2f s (%d samples): %s", time.monotonic() - t0, len(ts), ended)
    if len(ts) < 2:
        if ended == INTERRUPTED:
            raise KeyboardInterrupt
        if ended is not None:
            raise DriverError(f"teaching ended by {ended} before anything was recorded")
        raise InputError("nothing recorded")
    if skipped:
        log.warning("%d of %d samples left out: not every drive answered within 0.8 of a period",
                    skipped, skipped + len(ts))
    q, off = robot.cspace(np.array(Q))
    worst = float(np.abs(off[:, 0]).max())
    if worst > max_out_of_plane:
        log.warning("the spindle left the task plane by %.1f mm while teaching", 1e3 * worst)
    t = np.array(ts)
    demo = Demonstration(name=name, t=t - t[0], q=q, wrench={}, label=labels if annotator else None, true_q=None,
                         true_state=None, true_noise=None, rate_hz=rate_hz, source="robot",
                         meta={"task": task.name, "robot": robot.config.model.name})
    return Recording(demo, worst, ended)


def _answers_to(arm, after: float, until: float):
    """The arm's state once every drive's feedback was on the bus after `after` [s,
    time.monotonic()], or None if one's was not by `until`: a sample must not put one joint's
    position from an earlier request beside the others' (that configuration never existed)."""
    while True:
        st = arm.read_state()
        if np.all(st.stamps > after):
            return st
        if time.monotonic() >= until:
            return None
        time.sleep(0.0002)


class Follower:
    """Moves virtual drives along a demonstration, as a person would, and types its labels.

    demo: the demonstration to follow (its measured q); robot: the RobotModel (IK); names: the
    drives' joint order; lines: where the labels are written (an object with put(str))."""

    def __init__(self, demo: Demonstration, robot, names: list[str], lines=None, speed: float = 1.0):
        from robot.retarget import solve_waypoints

        self.demo, self.lines, self.speed = demo, lines, speed
        self.drives = None
        Q, _ = solve_waypoints(robot, demo.q)
        self.columns = [robot.joints.index(n) for n in names]
        self.Q = Q
        self.done = threading.Event()
        self._thread = None

    def start_positions(self) -> np.ndarray:
        return self.Q[0][self.columns]

    def start(self, drives, delay: float = 0.1) -> None:
        """Start moving `drives` (VirtualDrives) after `delay` [s]."""
        self.drives = drives
        self._thread = threading.Thread(target=self._run, args=(delay,), name="follower", daemon=True)
        self._thread.start()

    def _run(self, delay: float) -> None:
        t = self.demo.t
        labels = self.demo.label or [""] * len(t)
        time.sleep(delay)
        t0 = time.monotonic()
        last = None
        while True:
            el = (time.monotonic() - t0) * self.speed
            if el > t[-1]:
                break
            k = int(np.searchsorted(t, el, side="right") - 1)
            f = (el - t[k]) / (t[k + 1] - t[k]) if k + 1 < len(t) else 0.0
            q = self.Q[k] + f * (self.Q[min(k + 1, len(t) - 1)] - self.Q[k])
            self.drives.move_joints(q[self.columns])
            if self.lines is not None and labels[k] and labels[k] != last:
                self.lines.put(labels[k] + "\n")
                last = labels[k]
            time.sleep(0.001)
        self.drives.move_joints(self.Q[-1][self.columns])
        if self.lines is not None:
            self.lines.put("q\n")
        self.done.set()


class QueueLines:
    """A line stream fed from a queue (the Follower's keypresses)."""

    def __init__(self):
        self.q: queue.Queue = queue.Queue()

    def put(self, line: str) -> None:
        self.q.put(line)

    def __iter__(self):
        while True:
            line = self.q.get()
            yield line
            if line.strip() == "q":
                return
