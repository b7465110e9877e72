"""The protocol layer: what every drive family offers the arm driver, and the registry that
finds a family by name (``[protocol] family`` in a drives config; a name it does not have is
an UnknownFamilyError, a ConfigError).

A protocol object owns the drives of one bus. It speaks in motor units (see drivers.config);
the arm driver above it converts joints, checks limits and refuses use before connect.
"""

from __future__ import annotations

import importlib
import json
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass

import can
import numpy as np

from drivers.config import DrivesConfig
from drivers.frame_clock import FrameClock
from pbd.errors import ConfigError

# family name -> "module:class"; imported only when a config asks for it.
PROTOCOLS = {
    "cia402": "drivers.cia402.master:CiA402Protocol",
    "mit": "drivers.mit.master:MITProtocol",
}
DEVICES = {
    "cia402": "drivers.cia402.device:attach",
    "mit": "drivers.mit.device:attach",
}


class UnknownFamilyError(ConfigError):
    """A drive family the registry does not have. family: the name asked for; known: the
    registered names; what: "drive family" (PROTOCOLS) or "virtual drive family" (DEVICES)."""

    def __init__(self, family: str, known: list[str], what: str = "drive family"):
        self.family, self.known, self.what = family, list(known), what
        super().__init__(f"no {what} {json.dumps(family)} (known: {', '.join(self.known)})")


def _load(table: dict, family: str, what: str):
    if family not in table:
        raise UnknownFamilyError(family, sorted(table), what)
    module, name = table[family].split(":")
    return getattr(importlib.import_module(module), name)


def families() -> list[str]:
    """The registered drive family names."""
    return sorted(PROTOCOLS)


def protocol_class(family: str) -> type[DriveProtocol]:
    return _load(PROTOCOLS, family, "drive family")


def device_factory(family: str):
    """attach(bus, config, motor_positions, rng) -> (virtual drives, close) of a family."""
    return _load(DEVICES, family, "virtual drive family")


@dataclass
class DriveFeedback:
    """The latest reply of one drive: position [motor units], velocity [motor units/s], torque
    [N m or drive units]; stamp: when it was on the bus, in time.monotonic() [s] (0 before
    any; see drivers.frame_clock); enabled;
    fault: None, or the drive's error code and text; status: the drive's own state name."""

    position: float = 0.0
    velocity: float = 0.0
    torque: float = 0.0
    stamp: float = 0.0
    enabled: bool = False
    fault: tuple[int, str] | None = None
    temperature: float = float("nan")
    status: str = ""


class DriveProtocol(ABC):
    """One drive family on one bus. Subclasses implement the methods below; all take and
    return motor units, one entry per drive in config order.

    feedback_lag_cycles: the feedback read at the start of cycle k answers the setpoint sent
    that many cycles before (CiA 402: the TPDO of SYNC k-1 shows the target of cycle k-1; MIT:
    the reply to command k-1 shows the joint before that command took effect)."""

    feedback_lag_cycles = 1

    def __init__(self, bus: can.BusABC, config: DrivesConfig):
        self.bus, self.config = bus, config
        self.feedback = [DriveFeedback() for _ in config.joints]
        self.clock = FrameClock(f"{config.bus.interface} bus {config.bus.channel}")
        # Held by every callback that writes what others read (a reply's DriveFeedback, events,
        # a family's own records of the drives), and by the readers.
        self.feedback_lock = threading.Lock()
        self.events: list[str] = []  # EMCY, heartbeat and bus events, newest last (note(), event_list())

    @abstractmethod
    def connect(self) -> None:
        """Bring the drives to a state where they can be enabled (NMT, set-up, PDO mapping)."""

    @abstractmethod
    def enable(self, positions: np.ndarray) -> None:
        """Switch the drives on holding `positions` (their measured positions)."""

    @abstractmethod
    def send(self, setpoints: np.ndarray, contact: bool = False) -> None:
        """One cycle's position setpoints (contact: a contact segment, where impedance drives
        use their lower stiffness). Raises can.CanOperationError if the bus refuses a frame."""

    @abstractmethod
    def request_feedback(self) -> None:
        """Ask every drive for its state without moving it (a scan or a hold)."""

    @abstractmethod
    def quick_stop(self) -> None:
        """Each drive's own fastest stop (CiA 402 quick stop; MIT: damping only)."""

    @abstractmethod
    def disable(self) -> None:
        """Remove power from the motors (drives stay connected)."""

    @abstractmethod
    def close(self) -> None:
        """Stop heartbeats and listeners; the bus itself belongs to the caller."""

    @abstractmethod
    def begin_compliant(self) -> None:
        """Let a person move the joints by hand (no stiffness): for teaching."""

    @abstractmethod
    def sample_compliant(self) -> None:
        """One teaching cycle: ask for positions without adding stiffness."""

    @classmethod
    @abstractmethod
    def cycle_frames(cls, config: DrivesConfig) -> list[tuple[int, bool]]:
        """The frames one cycle puts on the bus: [(data bytes, is CAN FD)] (for the bus load)."""

    def velocity_resolution(self) -> np.ndarray:
        """The smallest velocity step each drive reports [motor units/s] (0: exact)."""
        return np.zeros(len(self.config.joints))

    def snapshot(self) -> list[tuple[float, float, float, bool]]:
        """(position, velocity, stamp, enabled) of every drive, each from one and the same reply."""
        with self.feedback_lock:
            return [(f.position, f.velocity, f.stamp, f.enabled) for f in self.feedback]

    def faults(self) -> list[tuple[int, int, str]]:
        """(drive index, code, text) of every drive that reports a fault now."""
        with self.feedback_lock:
            return [(i, f.fault[0], f.fault[1]) for i, f in enumerate(self.feedback) if f.fault]

    def note(self, text: str) -> None:
        """Add an event (under feedback_lock: callbacks of other threads add them too)."""
        with self.feedback_lock:
            self.events.append(text)

    def event_list(self) -> list[str]:
        """A copy of the events so far, oldest first."""
        with self.feedback_lock:
            return list(self.events)
