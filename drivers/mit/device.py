"""A virtual MIT-mode actuator: decodes command and special frames, runs an impedance joint
(first-order position response whose time constant grows as kp drops; pure damping at kp = 0),
answers every frame with a reply, and times out like the firmware does: no command for
command_timeout while enabled -> error 0xD (communication lost) and damping to rest.

A command it gets to later than the protocol's reply_window after it was on the bus is applied
but not answered (drivers.virtual_drive.VirtualDriveBase). While it follows commands, the joint
moves on their bus times (drivers.virtual_drive.JointDynamics)."""

from __future__ import annotations

import can

from drivers.mit import codec
from drivers.virtual_drive import VirtualDriveBase

REFERENCE_KP = 120.0  # [N m/rad] the stiffness at which the joint's time constant is REFERENCE_TAU
REFERENCE_TAU = 0.002  # [s] the joint's time constant at REFERENCE_KP (it grows as kp drops)
MOSFET_TEMPERATURE = 35.0  # [deg C] what every reply reports for the driver's MOSFETs
ROTOR_TEMPERATURE = 30.0  # [deg C] and for the rotor
NOTIFIER_POLL = 0.05  # [s] how long the drives' notifier thread waits on the bus at a time
NOTIFIER_STOP = 0.2  # [s] how long close() waits for that thread to end


class VirtualMITDrive(VirtualDriveBase):
    def __init__(self, bus: can.BusABC, spec, protocol, position: float, rng, clock=None):
        super().__init__(spec, protocol, position, rng, clock)
        self.bus = bus
        self.ranges = protocol.mit
        self.state = codec.STATE_DISABLED
        self.kp = self.kd = 0.0
        self._fd = False

    def on_message(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.spec.node_id or msg.is_error_frame or len(msg.data) != 8:
            return
        with self.lock:
            if self.faults.silent:
                return
            self._fd = msg.is_fd
            now = self.clock.monotonic(msg.timestamp)  # when the frame was on the bus
            data = bytes(msg.data)
            kind = codec.SPECIAL.get(data)
            self._step(now)
            if kind == "enable" and self.state == codec.STATE_DISABLED:
                self.state = codec.STATE_ENABLED
                self.dyn.target = self.dyn.position
                self.kp = self.kd = 0.0
                self.last_command = now
                self.beyond_since = None
            elif kind == "disable" and self.state < codec.STATE_ERROR_MIN:
                self.state = codec.STATE_DISABLED
            elif kind == "clear" and self.state >= codec.STATE_ERROR_MIN:
                self.state = codec.STATE_DISABLED
            elif kind == "zero":
                self.dyn.position = self.dyn.target = 0.0
            elif kind is None and self.state == codec.STATE_ENABLED:
                p, v, kp, kd, t = codec.unpack_command(data, self.ranges)
                self.dyn.target, self.kp, self.kd = p, kp, kd
                self.last_command = now
                if self._too_late(now):
                    return
            self._send_reply(now)

    def _mode(self) -> str:
        if self.state != codec.STATE_ENABLED:
            return "stop" if self.state >= codec.STATE_ERROR_MIN else "hold"
        if self.kp <= 0.0:
            return "stop" if self.kd > 0 else "hold"
        return "follow"

    def _step(self, now: float) -> None:
        if self.state == codec.STATE_ENABLED and self.kp > 0:
            self.dyn.tau = REFERENCE_TAU * REFERENCE_KP / self.kp
        self.dyn.step(self._mode(), now, self.faults.jammed)
        if self.state == codec.STATE_ENABLED and self.kp > 0 and self.following_error_exceeded(now):
            self.state = codec.STATE_OVERLOAD

    def _send_reply(self, at: float | None = None) -> None:
        """at [s]: the bus time of the frame answered (the joint is sampled then)."""
        position = self.dyn.position if at is None else self.dyn.position_at(at)
        torque = self.kp * (self.dyn.target - position) - self.kd * self.dyn.velocity
        data = codec.pack_reply(self.spec.node_id, self.state, position, self.dyn.velocity, torque,
                                MOSFET_TEMPERATURE, ROTOR_TEMPERATURE, self.ranges)
        msg = can.Message(arbitration_id=codec.REPLY_BASE + self.spec.node_id, data=data, is_extended_id=False,
                          is_fd=self._fd, bitrate_switch=self._fd)
        self._reply(self.bus.send, msg)

    def raise_fault(self, code: int = 0xA) -> None:
        with self.lock:
            self.state = code
            self._send_reply()

    def tick(self, now: float) -> None:
        with self.lock:
            if self._mode() != "follow":
                self._step(now)  # following, the commands step the joint (at their bus times)
            if self.state == codec.STATE_ENABLED and now - self.last_command > self.protocol.command_timeout:
                self.state = codec.STATE_COMM_LOST  # communication lost: the firmware damps the joint to rest
                self.kp, self.kd = 0.0, self.protocol.stop_kd


def attach(bus, config, positions, rng, clock=None):
    """Virtual actuators for every joint of `config` on `bus`, on `clock` (default: each its
    own wall clock); returns (drives, close)."""
    drives = [VirtualMITDrive(bus, spec, config.protocol, float(p), rng, clock)
              for spec, p in zip(config.joints, positions)]
    notifier = can.Notifier(bus, [d.on_message for d in drives], NOTIFIER_POLL)

    def close():
        notifier.stop(NOTIFIER_STOP)

    return drives, close
