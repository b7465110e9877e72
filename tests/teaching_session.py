"""A teaching session on virtual drives, for the teaching tests: the drives of
config/drives/panda_{family}.toml on a virtual channel of their own, moved along a demonstration
by pbd.teach.robot.Follower (which also types its labels) and read by pbd.teach.robot.record.

In lockstep (the default) drives and master run on virtual time (drivers.lockstep) with the
shipped watchdogs, and record() runs as fast as the host goes (pace=False); on the wall clock
(lockstep=False, for checking that a test fails there) with the in-process watchdogs widened as
drivers.virtual.in_process_watchdogs does for timing runs."""

from __future__ import annotations

import uuid
from dataclasses import replace
from pathlib import Path

from drivers.arm import ArmDriver
from drivers.bus import open_bus
from drivers.config import load_drives_config
from drivers.lockstep import TIMEOUT
from drivers.virtual import FaultyBus, VirtualDrives, in_process_watchdogs
from pbd.teach.robot import Annotator, Follower, record

ROOT = Path(__file__).resolve().parent.parent


def drives_config(family: str = "cia402"):
    cfg = load_drives_config(ROOT / "config" / "drives" / f"panda_{family}.toml")
    return replace(cfg, bus=replace(cfg.bus, channel=f"teach-{uuid.uuid4().hex[:8]}"))


def teach(demo, robot, task, family: str = "cia402", lockstep: bool = True, rate_hz: float = 200.0,
          inject=None, lockstep_timeout: float = TIMEOUT, **record_args):
    """Record a session along `demo` (a Demonstration); returns pbd.teach.robot.Recording.
    inject(drives, arm, faulty), if given, runs once the Follower has started and before the
    recording: drives is the VirtualDrives (drives.lockstep for timers on virtual time), arm the
    connected ArmDriver, faulty the drivers.virtual.FaultyBus under the master's side."""
    cfg = drives_config(family)
    if not lockstep:
        cfg = in_process_watchdogs(cfg)
    follower = Follower(demo, robot, cfg.names)
    with VirtualDrives(cfg, follower.start_positions(), lockstep=lockstep, lockstep_timeout=lockstep_timeout) as vd:
        faulty = FaultyBus(open_bus(cfg.bus))
        bus = vd.master_bus(faulty)
        try:
            with ArmDriver(cfg, bus, vd.master_clock()) as arm:
                annotator = Annotator(clock=arm.clock.now)
                follower.start(vd, annotator)
                if inject is not None:
                    inject(vd, arm, faulty)
                return record(arm, robot, task, rate_hz=rate_hz, annotator=annotator, pace=False,
                              **record_args)
        finally:
            if bus is not faulty:
                bus.shutdown()  # the lockstep wrapper only
            faulty.shutdown()
