"""The arm driver: the robot's joints mapped onto drives (config/drives/*.toml).

    with ArmDriver(config, bus) as arm:      # connect() on enter, disable() + close() on exit
        arm.enable()
        arm.command(q)                       # joint units; limits checked first
        state = arm.read_state()

The bus is injected (canopen style): the caller opens it (drivers.bus.open_bus) and owns it;
so is the clock (default: the wall clock, drivers.frame_clock.FrameClock; in lockstep with
virtual drives, drivers.lockstep.Lockstep.master_clock()), which times feedback and heartbeats.
Using the arm before connect() raises NotConnectedError; commanding it before enable() (and
after any stop or disable) raises NotEnabledError; a value beyond a joint's limits raises
LimitViolation carrying the joint, the value and the limit; nothing is sent then.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import can
import numpy as np

from drivers.config import DrivesConfig
from drivers.errors import DriverError, FaultReport, HeartbeatLoss, NotConnectedError, NotEnabledError
from drivers.frame_clock import FrameClock
from drivers.protocol import DriveProtocol, protocol_class
from pbd.errors import LimitViolation

log = logging.getLogger(__name__)

FIRST_FEEDBACK_POLL = 0.01  # [s] between requests for the drives' first feedback
FIRST_FEEDBACK_TIMEOUT = 1.0  # [s, wall clock] how long connect() waits for every drive's first feedback


@dataclass
class ArmState:
    """positions [joint units], velocities [joint units/s] (to within velocity_resolution), age
    [s] since each drive's last feedback was on the bus, stamps: when it was (on the arm's
    clock, see drivers.frame_clock), enabled per joint, faults: FaultReport(joint, code, text)
    per drive that reports one, and a HeartbeatLoss per drive whose heartbeat the master lost;
    events (EMCY, heartbeat...)."""

    positions: np.ndarray
    velocities: np.ndarray
    velocity_resolution: np.ndarray
    age: np.ndarray
    stamps: np.ndarray
    enabled: np.ndarray
    faults: list
    events: list


class ArmDriver:
    def __init__(self, config: DrivesConfig, bus: can.BusABC, clock=None):
        self.config, self.bus = config, bus
        self.clock = clock or FrameClock(f"{config.bus.interface} bus {config.bus.channel}")
        self.protocol: DriveProtocol | None = None
        self.enabled = False
        self.joints = config.names
        self.lower, self.upper = config.limits("lower"), config.limits("upper")

    # -- life cycle --------------------------------------------------------------------------------

    def connect(self, timeout: float = FIRST_FEEDBACK_TIMEOUT) -> None:
        """Set the drives up and wait for every one's first feedback, for `timeout` [s, wall clock]."""
        if self.protocol is not None:
            return
        proto = protocol_class(self.config.protocol.family)(self.bus, self.config)
        proto.clock = self.clock
        proto.connect()
        self.protocol = proto
        t_end = time.monotonic() + timeout  # [s, wall clock]
        while time.monotonic() < t_end:
            proto.request_feedback()
            self.clock.pause(FIRST_FEEDBACK_POLL)
            if all(f.stamp > 0 for f in proto.feedback):
                return
        silent = [f"{j.name} (node {j.node_id})" for j, f in zip(self.config.joints, proto.feedback) if not f.stamp]
        self.close()
        raise DriverError(f"no answer from {', '.join(silent)}")

    @property
    def is_connected(self) -> bool:
        """Whether connect() has set the drives up (and close() has not been called since)."""
        return self.protocol is not None

    def _need(self) -> DriveProtocol:
        if self.protocol is None:
            raise NotConnectedError("the arm is not connected: call connect() first")
        return self.protocol

    def enable(self) -> None:
        """Power the drives holding their measured positions (clears drive faults first)."""
        proto = self._need()
        state = self.read_state()
        proto.enable(self._to_motor(state.positions))
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False
        if self.protocol is not None:
            self.protocol.disable()

    def quick_stop(self) -> None:
        self.enabled = False
        self._need().quick_stop()

    def close(self) -> None:
        if self.protocol is not None:
            self.protocol.close()
            self.protocol = None
        self.enabled = False

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        try:
            if self.protocol is not None and self.enabled:
                self.disable()
        finally:
            self.close()

    # -- motion -------------------------------------------------------------------------------------

    def _to_motor(self, q: np.ndarray) -> np.ndarray:
        return np.array([j.to_motor(v) for j, v in zip(self.config.joints, q)], dtype=float)

    def check(self, q: np.ndarray) -> None:
        """LimitViolation for the first joint whose value is not finite or beyond its limits."""
        q = np.asarray(q, dtype=float)
        if q.shape != (len(self.joints),):
            raise DriverError(f"a command needs {len(self.joints)} joint values, got shape {q.shape}")
        for name, v, lo, hi in zip(self.joints, q, self.lower, self.upper):
            if not np.isfinite(v):
                raise LimitViolation("position", name, v, hi)
            if v < lo or v > hi:
                raise LimitViolation("position", name, v, lo if v < lo else hi)

    def command(self, q: np.ndarray, contact: bool = False) -> None:
        """Send one cycle's joint setpoints q [joint units] (checked first; nothing sent if bad)."""
        proto = self._need()
        if not self.enabled:
            raise NotEnabledError("the drives are not enabled: call enable() (needed again after any stop)")
        self.check(q)
        proto.send(self._to_motor(q), contact)

    def request_feedback(self) -> None:
        self._need().request_feedback()

    def begin_compliant(self) -> None:
        """Teaching mode: no stiffness, a person moves the arm; commands are refused meanwhile."""
        self.enabled = False
        self._need().begin_compliant()

    def sample_compliant(self) -> None:
        self._need().sample_compliant()

    def events(self) -> list[str]:
        """The drives' events so far (EMCY, heartbeat, bus), oldest first; none when not connected."""
        return self.protocol.event_list() if self.is_connected else []

    def read_state(self) -> ArmState:
        proto = self._need()
        # One snapshot: a reply that comes while the state is read would otherwise give a
        # position from the reply before with the time of this one.
        snap = proto.snapshot()
        now = self.clock.now()
        joints = self.config.joints
        pos = np.array([j.to_joint(p) for j, (p, _, _, _) in zip(joints, snap)])
        vel = np.array([v / (j.direction * j.scale) for j, (_, v, _, _) in zip(joints, snap)])
        stamps = np.array([s for _, _, s, _ in snap])
        age = np.where(stamps > 0, now - stamps, np.inf)
        faults = [(HeartbeatLoss if isinstance(f, HeartbeatLoss) else FaultReport)(self.joints[f[0]], f[1], f[2])
                  for f in proto.faults()]
        res = proto.velocity_resolution() / np.array([j.scale for j in joints])
        return ArmState(pos, vel, res, age, stamps, np.array([e for _, _, _, e in snap]), faults, proto.event_list())
