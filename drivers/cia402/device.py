"""A virtual CiA 402 drive: the device side of the protocol on a canopen LocalNode.

It answers SDO (the LocalNode's server), takes its PDO mapping from its own dictionary when
NMT starts it, runs the power state machine on the controlword, follows the target position of
each SYNC with first-order dynamics, answers each SYNC with its TPDO (not one it gets to later
than the protocol's reply_window: drivers.virtual_drive), produces heartbeats every producer
time (0x1017, on the drive's clock: the wall clock or lockstep's virtual time), and
watches what a real drive watches: the master's heartbeat (consumer time, 0x1016), the
setpoint stream (a command timeout) and the following error (0x6065/0x6066); each of those
faults it with an EMCY and a quick stop. Its dictionary is the built-in one (drivers.cia402.od)
or, where the joint names one, the same EDS file as the master's (drivers.cia402.eds, checked
for what the device side uses: DEVICE_NEEDS); it serves the file's DefaultValues.
"""

from __future__ import annotations

import logging

import canopen
from canopen.nmt import NMT_STATES

from drivers.cia402 import od
from drivers.cia402.eds import DEVICE_NEEDS, drive_dictionary
from drivers.cia402.statemachine import (
    FAULT,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    SWITCH_ON_DISABLED,
    next_state,
    statusword_of,
)
from drivers.virtual_drive import VirtualDriveBase

log = logging.getLogger(__name__)

NMT_CODE = {name: code for code, name in NMT_STATES.items()}  # the state byte a heartbeat carries
HEARTBEAT_BASE = 0x700  # a node's heartbeat COB-ID is this + its node id (CiA 301)
NOTIFIER_STOP = 0.2  # [s] how long close() waits for canopen's notifier thread to end


class VirtualCiA402Drive(VirtualDriveBase):
    def __init__(self, network: canopen.Network, spec, protocol, position: float, rng, clock=None):
        super().__init__(spec, protocol, position, rng, clock)
        self.network = network
        self.node = canopen.LocalNode(spec.node_id, drive_dictionary(spec.eds, spec.node_id, DEVICE_NEEDS))
        # The heartbeat producer runs on the drive's clock, not on canopen's send_periodic
        # thread (which only knows the wall clock): the NmtSlave starts and stops it, on a write
        # of 0x1017 and on its state changes, through these.
        self._heartbeat = None
        self.node.nmt.start_heartbeat = self._start_heartbeat
        self.node.nmt.stop_heartbeat = self._stop_heartbeat
        network.add_node(self.node)
        self.state = SWITCH_ON_DISABLED
        self.controlword = 0
        self.following_error = False
        self.pdo_ready = False
        self.master_heartbeat = 0.0
        self.master_id = protocol.master_node_id
        network.subscribe(0x80, self._on_sync)
        network.subscribe(HEARTBEAT_BASE + self.master_id, self._on_master_heartbeat)
        self._set_actual()

    # -- SDO / NMT -------------------------------------------------------------------------------

    def _ensure_pdo(self) -> None:
        if self.pdo_ready or self.node.nmt.state != "OPERATIONAL":
            return
        self.node.rpdo.read()
        self.node.tpdo.read()
        self.node.rpdo[1].add_callback(self._on_rpdo)
        self.node.rpdo.subscribe()
        self.pdo_ready = True

    def _on_master_heartbeat(self, can_id, data, timestamp):
        seen = self.clock.monotonic(timestamp)  # when it was on the bus
        with self.lock:  # as every callback of the drive: tick() reads it under the lock
            self.master_heartbeat = seen

    def _start_heartbeat(self, heartbeat_time_ms: int) -> None:
        self._stop_heartbeat()
        if heartbeat_time_ms > 0:
            self._heartbeat = self.clock.every(heartbeat_time_ms / 1e3, self._beat,
                                               f"heartbeat node {self.spec.node_id}")

    def _stop_heartbeat(self) -> None:
        if self._heartbeat is not None:
            self._heartbeat.stop()
            self._heartbeat = None

    def _beat(self, now: float) -> None:
        """One heartbeat (NMT state), unless its loss is injected."""
        if not self.faults.no_heartbeat:
            self.network.send_message(HEARTBEAT_BASE + self.spec.node_id, [NMT_CODE[self.node.nmt.state]])

    # -- RPDO / SYNC -------------------------------------------------------------------------------

    def _on_rpdo(self, pdo_map) -> None:
        with self.lock:
            if self.faults.silent:
                return
            cw = int(pdo_map[od.CONTROLWORD].raw)
            target = float(pdo_map[od.TARGET_POSITION].raw)
            new = next_state(self.state, cw, self.controlword)
            if new == OPERATION_ENABLED and self.state != OPERATION_ENABLED:
                self.dyn.target = self.dyn.position  # enabling holds where the joint is
                self.beyond_since = None
            self.state, self.controlword = new, cw
            if self.state == OPERATION_ENABLED:
                self._pending_target = target
            self.last_command = self.clock.now()

    def _on_sync(self, can_id, data, timestamp) -> None:
        with self.lock:
            self._ensure_pdo()
            at = self.clock.monotonic(timestamp)  # when the SYNC was on the bus
            if self.state == OPERATION_ENABLED and hasattr(self, "_pending_target"):
                self.dyn.target = self._pending_target  # CSP: the target takes effect at SYNC
            self._step(at)
            if not self.pdo_ready:
                return
            tp = self.node.tpdo[1]
            self._set_actual()
            if self._too_late(at):
                return
            tp[od.STATUSWORD].raw = statusword_of(self.state, self.following_error)
            tp[od.POSITION_ACTUAL].raw = int(round(self.dyn.position_at(at)))  # sampled at the SYNC
            payload = bytes(tp.data)
            self._reply(self.network.send_message, tp.cob_id, payload)

    def _mode(self) -> str:
        if self.state == OPERATION_ENABLED:
            return "follow"
        if self.state == QUICK_STOP_ACTIVE:
            return "stop"
        return "hold"

    def _step(self, now: float) -> None:
        self.dyn.step(self._mode(), now, self.faults.jammed)
        if self.state == OPERATION_ENABLED and self.following_error_exceeded(now):
            self.following_error = True
            self._fault(0x8611)

    def _set_actual(self) -> None:
        self.node.sdo[od.POSITION_ACTUAL].raw = int(round(self.dyn.position))
        self.node.sdo[od.STATUSWORD].raw = statusword_of(self.state, self.following_error)

    def _fault(self, code: int) -> None:
        if self.state == FAULT:
            return
        self.state = FAULT
        # Fault reaction: the drive stops the joint itself (here: it coasts to rest and holds).
        self.dyn.target = self.dyn.position
        self.node.sdo[od.ERROR_CODE].raw = code
        if not self.faults.silent:
            self.node.emcy.send(code, 0x01)

    # -- faults and watchdogs -------------------------------------------------------------------

    def raise_fault(self, code: int = 0x5000) -> None:
        with self.lock:
            self._fault(code)

    def tick(self, now: float) -> None:
        with self.lock:
            if self._mode() != "follow":
                self._step(now)  # stopping or holding: the drive's own loop runs without SYNC
            if self.state not in (OPERATION_ENABLED, QUICK_STOP_ACTIVE):
                return
            consumer = self.node.sdo[od.CONSUMER_HEARTBEAT][1].raw & 0xFFFF
            if consumer and self.master_heartbeat and now - self.master_heartbeat > consumer / 1e3:
                self._fault(0x8130)
                return
            if self.state == OPERATION_ENABLED and now - self.last_command > self.protocol.command_timeout:
                # No setpoint for too long: a real drive quick-stops and reports an RPDO timeout.
                self._fault(0x8250)


def attach(bus, config, positions, rng, clock=None):
    """Virtual drives for every joint of `config` on `bus` (motor-unit start positions), on
    `clock` (default: each its own wall clock); returns (drives, close)."""
    network = canopen.Network(bus)
    network.connect()
    drives = [VirtualCiA402Drive(network, spec, config.protocol, float(p), rng, clock)
              for spec, p in zip(config.joints, positions)]
    for d in drives:
        d.node.nmt.state = "PRE-OPERATIONAL"

    def close():
        for d in drives:
            d.node.nmt.stop_heartbeat()
        if network.notifier is not None:
            network.notifier.stop(NOTIFIER_STOP)
        network.bus = None

    return drives, close
