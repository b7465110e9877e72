"""Driver exceptions: one root (a PbdError), subclasses that carry the joint, value and limit;
and the typed fault reports the arm driver hands up (FaultReport, HeartbeatLoss)."""

from __future__ import annotations

from typing import NamedTuple

from pbd.errors import ConfigError, InputError, PbdError


class DriverError(PbdError):
    """Something at the drives or on the bus stopped the motion."""


class BusOpenError(DriverError):
    """The CAN interface could not be opened (no such interface or device, link down, no permission)."""


class NotConnectedError(DriverError):
    """An arm or drive was used before connect() (or after close())."""


class NotEnabledError(DriverError):
    """A command was sent to drives that are not enabled (after any stop, enable() again)."""


class BusLoadError(InputError):
    """The configured rate, drives and bitrate need more than the allowed share of the bus.

    load: the worst-case share [0..]; limit: the allowed share."""

    def __init__(self, load: float, limit: float, detail: str):
        self.load, self.limit = float(load), float(limit)
        super().__init__(f"bus load {100 * load:.1f} % exceeds {100 * limit:.0f} % ({detail})")


class PreflightError(InputError):
    """A trajectory is rejected before any frame is sent.

    reason: which check; joint: the joint concerned (or ""); sample: 0-based sample index;
    value and limit: what was found and what is allowed."""

    def __init__(self, reason: str, joint: str = "", sample: int | None = None,
                 value: float | None = None, limit: float | None = None, hint: str = ""):
        self.reason, self.joint, self.sample, self.value, self.limit = reason, joint, sample, value, limit
        parts = [reason]
        if joint:
            parts.append(f"joint {joint}")
        if sample is not None:
            parts.append(f"sample {sample}")
        if value is not None:
            parts.append(f"value {value:.6g}" + (f" beyond the limit {limit:.6g}" if limit is not None else ""))
        msg = ", ".join(parts)
        super().__init__(msg + (f"; {hint}" if hint else ""))


class TimingModeRefused(InputError):
    """measure_timing (the benchmark's timing mode: lost feedback and deadline misses counted,
    the motion going on) asked for on a bus that is not a benchmark's: interface, the bus's
    python-can interface (or its class)."""

    def __init__(self, interface: str, allowed: tuple[str, ...]):
        self.interface, self.allowed = interface, tuple(allowed)
        super().__init__(f"measure_timing turns the feedback and deadline watchdogs into counters: it is for "
                         f"benchmarks on {' or '.join(self.allowed)} buses only, not on {interface}")


class EdsError(ConfigError):
    """A drive's EDS file (CiA 306) that the CiA 402 master or the virtual drive cannot use.

    path: the file; reason: why; index, sub: the object concerned (None: the whole file); name:
    the object's name (the file's, else the standard's); where: who named the file (a drives
    config's file:line:col and key), "" if none."""

    def __init__(self, path: str, reason: str, index: int | None = None, sub: int | None = None,
                 name: str = "", where: str = ""):
        self.path, self.reason, self.index, self.sub, self.name, self.where = str(path), reason, index, sub, name, where
        what = "" if index is None else f" 0x{index:04X}:{sub or 0:02X} {name}".rstrip() + ":"
        named = f" (the eds of {where})" if where else ""
        super().__init__(f"{self.path}:{what} {reason}{named}")

    def named_by(self, where: str) -> EdsError:
        """The same error, saying who named the file (where: e.g. "cfg.toml:12:7 [[joints]] #1 eds")."""
        return EdsError(self.path, self.reason, self.index, self.sub, self.name, where)


class DriveFault(DriverError):
    """A drive reported a fault: joint, the drive's error code and its meaning."""

    def __init__(self, joint: str, code: int, text: str):
        self.joint, self.code, self.text = joint, int(code), text
        super().__init__(f"{joint}: drive fault 0x{code:04X} ({text})")


class ConfigMismatch(InputError):
    """The trajectory and the drive configuration do not describe the same joints."""


class LockstepTimeout(DriverError):
    """In lockstep (drivers.lockstep) a cycle's frames were not all handled within the
    lockstep's timeout [s]: the simulation is stuck (a drive's thread died or a frame was lost),
    which no busy host explains. buses: per bus, (frames handled, frames expected)."""

    def __init__(self, timeout: float, buses: dict[str, tuple[int, int]]):
        self.timeout, self.buses = float(timeout), dict(buses)
        behind = ", ".join(f"{name} handled {done} of {want}" for name, (done, want) in buses.items())
        super().__init__(f"lockstep: a cycle's frames were not all handled within {timeout:g} s ({behind})")


class LockstepOverrun(DriverError):
    """In lockstep (drivers.lockstep) a bus handled more frames than were sent to it by the
    lockstep's buses: a frame came from a bus outside the lockstep, and with it every later
    cycle would settle a frame early. buses: per bus over, (frames handled, frames expected)."""

    def __init__(self, buses: dict[str, tuple[int, int]]):
        self.buses = dict(buses)
        over = ", ".join(f"{name} handled {done} of {want}" for name, (done, want) in buses.items())
        super().__init__(f"lockstep: more frames handled than sent by the lockstep's buses ({over}): a frame "
                         f"from outside the lockstep is on its channel")


class FaultReport(NamedTuple):
    """A fault a drive reports (its error code and the code's meaning): who is the joint's name
    (ArmState.faults) or the drive's index (DriveProtocol.faults)."""

    who: str | int
    code: int
    text: str


class HeartbeatLoss(FaultReport):
    """No heartbeat of a drive for longer than the consumer time, seen by the master (CiA 301
    code 0x8130): a report of the master's, not one of the drive's."""

    __slots__ = ()
