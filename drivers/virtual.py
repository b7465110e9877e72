"""Virtual drives for tests, dry runs and teaching: one simulated drive per joint (and the
gripper) on a python-can bus, speaking the configured family's device side, each drive's own
timers run about every millisecond (wall clock) or at every step of virtual time (lockstep).

    with VirtualDrives(config, joint_positions) as drives:   # on config.bus (virtual channel)
        drives["panda_joint3"].inject(silent=True)           # fault injection

Two ways to run them:

- lockstep (``lockstep=True``; dry runs of execution and teaching, ``pbd run``, the tests):
  drives and master are stepped together on virtual time (drivers.lockstep): every cycle's
  setpoints reach the drives and their answers come back before the next cycle, whatever the
  host's load, and every watchdog about time counts virtual time. The master side needs
  ``master_bus(bus)`` and ``master_clock()`` (drivers.execute.execute(...,
  lockstep=drives.lockstep) does it; so does pbd.pipeline's teaching);
- timing (the default; in a process of its own for benchmarks, ``python -m drivers.virtual``):
  the wall clock, so the host's scheduling shows, as jitter and late replies. In the streamer's
  own process a stall of the process looks like a silent drive: in_process_watchdogs() widens
  the watchdogs for that.

Also ``FaultyBus``: a bus wrapper for the master side that fails sends (CanOperationError, e.g.
ENOBUFS), goes bus-off, or delivers error frames, as a real controller does.
"""

from __future__ import annotations

import errno
import random
import time
from contextlib import ExitStack

import can
import numpy as np

from drivers import lockstep as ls
from drivers.bus import open_bus
from drivers.config import DrivesConfig
from drivers.frame_clock import FrameClock
from drivers.protocol import device_factory

TICK_PERIOD = 0.001  # [s] how often the drives' own timers run on the wall clock

# Simulated drives on the wall clock in the streamer's own process share its interpreter: a
# stall of the process on a loaded machine looks like a silent drive, a missing setpoint or a
# lost heartbeat. Timing runs against them watch feedback over at least this many cycles (0.1 s
# at 250 Hz) rather than the shipped 3 meant for hardware, and their watchdogs wait at least
# these times [s]. (Lockstep needs none of this: its time is virtual.)
IN_PROCESS_FEEDBACK_CYCLES = 25
IN_PROCESS_COMMAND_TIMEOUT = 0.2
IN_PROCESS_HEARTBEAT_TIMEOUT = 0.4


def in_process_watchdogs(config: DrivesConfig) -> DrivesConfig:
    """config, its watchdogs widened (IN_PROCESS_*) when its bus is python-can's virtual one,
    where the drives are simulated in this process on the wall clock (a timing run);
    unchanged on hardware."""
    from dataclasses import replace

    if config.bus.interface != "virtual":
        return config
    s, p = config.stream, config.protocol
    return replace(config,
                   stream=replace(s, feedback_timeout_cycles=max(s.feedback_timeout_cycles, IN_PROCESS_FEEDBACK_CYCLES)),
                   protocol=replace(p, command_timeout=max(p.command_timeout, IN_PROCESS_COMMAND_TIMEOUT),
                                    heartbeat_timeout=max(p.heartbeat_timeout, IN_PROCESS_HEARTBEAT_TIMEOUT)))


class VirtualDrives:
    """positions: joint values the drives start at (joint units); bus: a bus for the drives'
    side (default: a new bus on config.bus, e.g. the same virtual channel as the master);
    seed: of the random drops; lockstep: step drives and master together on virtual time
    (self.lockstep, drivers.lockstep.Lockstep; None on the wall clock); lockstep_timeout [s,
    wall]: how long a lockstep cycle may take to settle before LockstepTimeout."""

    def __init__(self, config: DrivesConfig, positions=None, bus: can.BusABC | None = None, seed: int = 0,
                 lockstep: bool = False, lockstep_timeout: float = ls.TIMEOUT):
        self.config = config
        n = len(config.joints)
        q = np.zeros(n) if positions is None else np.asarray(positions, dtype=float)
        motor = [j.to_motor(v) for j, v in zip(config.joints, q)]
        self._own_bus = bus is None
        self._raw = bus or open_bus(config.bus)
        self.lockstep: ls.Lockstep | None = None
        if lockstep:
            p = config.protocol
            period = 1.0 / p.rate_hz
            self.lockstep = ls.Lockstep(period, ls.REPLY_SHARE * p.reply_window * period, lockstep_timeout)
            self.bus = self.lockstep.wrap(self._raw, "virtual drives")
            self.clock = self.lockstep.clock(0.0, "lockstep drives")
        else:
            self.bus = self._raw
            self.clock = FrameClock(f"virtual drives on {config.bus.channel}")
        self.drives, self._close = device_factory(config.protocol.family)(self.bus, config, motor,
                                                                          random.Random(seed), clock=self.clock)
        self._by_name = {j.name: d for j, d in zip(config.joints, self.drives)}
        self._ticker = self.clock.every(TICK_PERIOD, self._tick, "virtual-drives")

    def _tick(self, now: float) -> None:
        for d in self.drives:
            d.tick(now)

    def master_bus(self, bus: can.BusABC) -> can.BusABC:
        """The master's side of `bus`: in lockstep wrapped so that its frames are counted (its
        owner shuts the wrapper down, then the bus); unchanged on the wall clock."""
        return self.lockstep.wrap(bus, "master") if self.lockstep is not None else bus

    def master_clock(self):
        """The clock for the master's ArmDriver: lockstep's, or None (the wall clock)."""
        return self.lockstep.master_clock() if self.lockstep is not None else None

    def wait(self, seconds: float) -> None:
        """Let `seconds` [s] pass for the drives: virtual time in lockstep, else sleep."""
        if self.lockstep is not None:
            self.lockstep.wait(seconds)
        else:
            time.sleep(seconds)

    def __getitem__(self, joint: str):
        return self._by_name[joint]

    def move_joints(self, q) -> None:
        """A person moves the arm (compliant drives): every joint to q [joint units], all at
        one instant. Every drive's lock is held meanwhile, so no SYNC is handled between two
        joints' moves, and the drives that handle it afterwards read the moves by time."""
        with ExitStack() as stack:
            for d in self.drives:
                stack.enter_context(d.lock)
            now = self.clock.now()
            for j, d, v in zip(self.config.joints, self.drives, q):
                d.move_externally(j.to_motor(float(v)), now)

    def joint_positions(self) -> np.ndarray:
        """Every drive's actual position, in joint units."""
        return np.array([j.to_joint(d.dyn.position) for j, d in zip(self.config.joints, self.drives)])

    def close(self) -> None:
        self._ticker.stop()
        self._close()
        if self.lockstep is not None:
            self.bus.shutdown()  # the wrapper only
        if self._own_bus:
            self._raw.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FaultyBus(can.BusABC):
    """Wraps a bus; fail_sends(n) makes the next n sends raise CanOperationError (ENOBUFS),
    bus_off() makes the controller bus-off (state ERROR, every send fails), error_frames(n)
    delivers n error frames to the receiver."""

    def __init__(self, inner: can.BusABC):
        self.inner = inner
        self._fail = 0
        self._off = False
        self._errors = 0
        super().__init__(channel=getattr(inner, "channel_info", "faulty"))
        self.channel_info = f"faulty {inner.channel_info}"

    def fail_sends(self, n: int = 1) -> None:
        self._fail = n

    def bus_off(self) -> None:
        self._off = True

    def error_frames(self, n: int = 1) -> None:
        self._errors += n

    @property
    def state(self):
        return can.BusState.ERROR if self._off else can.BusState.ACTIVE

    def send(self, msg: can.Message, timeout=None) -> None:
        if self._off:
            raise can.CanOperationError("bus-off: the controller left the bus", errno.ENETDOWN)
        if self._fail > 0:
            self._fail -= 1
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        if self._errors > 0:
            self._errors -= 1
            return can.Message(is_error_frame=True, arbitration_id=0x20000004, timestamp=time.time()), False
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


def main(argv=None) -> int:
    """Serve virtual drives on a bus until interrupted (for a second process, e.g. over
    python-can-remote: ``python -m drivers.virtual --drives X --interface remote --channel
    ws://127.0.0.1:54701/``)."""
    import argparse
    from dataclasses import replace

    from drivers.config import load_drives_config

    p = argparse.ArgumentParser(prog="python -m drivers.virtual", description=main.__doc__)
    p.add_argument("--drives", required=True, help="drives TOML")
    p.add_argument("--interface", help="python-can interface (default from the config)")
    p.add_argument("--channel", help="channel (default from the config)")
    p.add_argument("--fd", action="store_true", help="CAN FD bus")
    p.add_argument("--positions", help="comma-separated start positions [joint units]")
    a = p.parse_args(argv)
    cfg = load_drives_config(a.drives)
    bus_cfg = replace(cfg.bus, interface=a.interface or cfg.bus.interface, channel=a.channel or cfg.bus.channel,
                      fd=a.fd or cfg.bus.fd)
    cfg = replace(cfg, bus=bus_cfg)
    q = [float(v) for v in a.positions.split(",")] if a.positions else None
    # A drive answers within a cycle: no collector pauses here, short interpreter-lock slices.
    import gc
    import sys

    gc.disable()
    sys.setswitchinterval(2e-4)
    with VirtualDrives(cfg, q):
        sys.stdout.write("ready\n")  # the parent process waits for this line
        sys.stdout.flush()
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
