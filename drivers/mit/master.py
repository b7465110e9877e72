"""The master side of MIT mode: one command frame per actuator per cycle (position setpoint,
the velocity feed-forward of successive setpoints, kp, kd, no torque feed-forward), each
answered by a reply frame that a python-can Notifier hands to ``_on_reply``.

In contact segments the stiffness drops to ``contact_kp`` / ``contact_kd``. A quick stop is
pure damping (kp = 0, kd = stop_kd, zero velocity); disabling sends the disable frame.
Frames go out as CAN FD (with bitrate switch) when the bus config says fd = true.

Two rules hold for the reply callback (the notifier's thread), as for every callback of the
drivers (drivers.cia402.master):
- lock: what it writes that others read (the drive's feedback, events) it writes under the one
  feedback_lock, and the readers (snapshot(), faults(), event_list()) read under it;
- clock: the time it records is when the reply was on the bus, the frame's python-can
  timestamp through the protocol's clock (self.clock.monotonic(msg.timestamp)), never the
  time the callback happens to run.
"""

from __future__ import annotations

import logging
import time

import can
import numpy as np

from drivers.errors import DriverError
from drivers.mit import codec
from drivers.protocol import DriveProtocol

log = logging.getLogger(__name__)

CLEAR_PAUSE = 0.01  # [s] after clearing errors, before enabling
ENABLE_TIMEOUT = 0.5  # [s, wall clock] for every actuator to report itself enabled
POLL_PAUSE = 0.002  # [s] between looks at the replies while enabling
NOTIFIER_POLL = 0.05  # [s] how long the reply notifier's thread waits on the bus at a time
NOTIFIER_STOP = 0.2  # [s] how long close() waits for the notifier's thread to end


class MITProtocol(DriveProtocol):
    feedback_lag_cycles = 2

    def __init__(self, bus, config):
        super().__init__(bus, config)
        self.ranges = config.protocol.mit
        self._index = {codec.REPLY_BASE + j.node_id: i for i, j in enumerate(config.joints)}
        self._notifier: can.Notifier | None = None
        self._last = None
        self._fd = bool(config.bus.fd)

    def _frame(self, node_id: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=node_id, data=data, is_extended_id=False,
                           is_fd=self._fd, bitrate_switch=self._fd)

    def _on_reply(self, msg: can.Message) -> None:
        i = self._index.get(msg.arbitration_id)
        if i is None or msg.is_error_frame or len(msg.data) < 8:
            return
        r = codec.unpack_reply(bytes(msg.data), self.ranges)
        stamp = self.clock.monotonic(msg.timestamp)
        faulted = r["state"] >= codec.STATE_ERROR_MIN
        with self.feedback_lock:  # read_state() sees a reply whole, its time with its values
            fb = self.feedback[i]
            fb.position, fb.velocity, fb.torque = r["position"], r["velocity"], r["torque"]
            fb.temperature = r["t_rotor"]
            fb.stamp = stamp
            fb.enabled = r["state"] == codec.STATE_ENABLED
            fb.status = "enabled" if fb.enabled else codec.ERROR_TEXT.get(r["state"], "disabled")
            if faulted and fb.fault is None:
                self.events.append(f"{self.config.joints[i].name}: error 0x{r['state']:X} "
                                   f"{codec.ERROR_TEXT.get(r['state'], '')}")
            fb.fault = (r["state"], codec.ERROR_TEXT.get(r["state"], "fault")) if faulted else None

    def velocity_resolution(self) -> np.ndarray:
        return np.full(len(self.config.joints), 2 * self.ranges.v_max / 4095)

    def _all(self, data: bytes) -> None:
        for j in self.config.joints:
            self.bus.send(self._frame(j.node_id, data))

    def connect(self) -> None:
        self._notifier = can.Notifier(self.bus, [self._on_reply], NOTIFIER_POLL)
        self._all(codec.DISABLE)  # a known state; every actuator answers with its position

    def enable(self, positions: np.ndarray) -> None:
        if self.faults():
            self._all(codec.CLEAR_ERROR)
            self.clock.pause(CLEAR_PAUSE)
        self._all(codec.ENABLE)
        t_end = time.monotonic() + ENABLE_TIMEOUT  # wall clock: how long the actuators may take
        while time.monotonic() < t_end and not all(f.enabled for f in self.feedback):
            self.clock.pause(POLL_PAUSE)
        if not all(f.enabled for f in self.feedback):
            bad = [j.name for j, f in zip(self.config.joints, self.feedback) if not f.enabled]
            raise DriverError(f"actuators did not enable: {', '.join(bad)}")
        self._last = np.asarray(positions, dtype=float).copy()
        self.send(self._last)

    def send(self, setpoints: np.ndarray, contact: bool = False) -> None:
        p = self.config.protocol
        kp, kd = (p.contact_kp, p.contact_kd) if contact else (p.kp, p.kd)
        setpoints = np.asarray(setpoints, dtype=float)
        v = (setpoints - self._last) * p.rate_hz if self._last is not None else np.zeros(len(setpoints))
        v = np.clip(v, -self.ranges.v_max, self.ranges.v_max)
        self._last = setpoints.copy()
        for j, sp, vi in zip(self.config.joints, setpoints, v):
            self.bus.send(self._frame(j.node_id, codec.pack_command(sp, vi, kp, kd, 0.0, self.ranges)))

    def request_feedback(self) -> None:
        if self._last is not None and all(f.enabled for f in self.feedback):
            self.send(self._last)  # hold: the same setpoint, zero feed-forward velocity
        else:
            self._all(codec.DISABLE)

    def quick_stop(self) -> None:
        p = self.config.protocol
        for j, f in zip(self.config.joints, self.feedback):
            self.bus.send(self._frame(j.node_id, codec.pack_command(f.position, 0.0, 0.0, p.stop_kd, 0.0,
                                                                    self.ranges)))

    def disable(self) -> None:
        self._all(codec.DISABLE)
        self._last = None

    def begin_compliant(self) -> None:
        self._all(codec.ENABLE)
        self.sample_compliant()

    def sample_compliant(self) -> None:
        # kp = kd = 0 and no torque: the motor is free; every command is answered with its state.
        for j, f in zip(self.config.joints, self.feedback):
            self.bus.send(self._frame(j.node_id, codec.pack_command(f.position, 0.0, 0.0, 0.0, 0.0, self.ranges)))

    def close(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(NOTIFIER_STOP)
            self._notifier = None

    @classmethod
    def cycle_frames(cls, config):
        n = len(config.joints)
        return [(8, bool(config.bus.fd))] * (2 * n)
