"""CiA 402 cyclic synchronous position over CANopen, on the canopen library.

Set-up per drive (SDO, in PRE-OPERATIONAL): mode 8 (CSP), the interpolation period and the
communication cycle, the following-error window and time, the drive's heartbeat producer time
and its consumer time for the master's heartbeat; PDO mapping: RPDO1 = controlword + target
position, TPDO1 = statusword + position actual, both synchronous (every SYNC). Then NMT start,
the master's heartbeat producer, and per cycle: every RPDO, then one SYNC; the drives answer the
SYNC with their TPDO; the other PDOs the drive's dictionary has are disabled. Each drive's
dictionary is the built-in one (drivers.cia402.od) or, where the joint names one, its EDS file
(drivers.cia402.eds, checked for what this master uses). EMCY messages and the drives'
heartbeats are watched. Times [s] are the protocol's clock's (drivers.frame_clock): the wall
clock on hardware, virtual time in lockstep.

The master's heartbeat (COB-ID 0x700 + master_node_id, data [0x05]: NMT operational) goes out
every heartbeat_period by the clock's send_periodic: on the wall clock python-can's cyclic
sender (the kernel's broadcast manager on SocketCAN, elsewhere python-can's thread on absolute
times, under canopen's network.send_lock like the PDOs and SYNC), in lockstep a ticker on
virtual time. close() stops it before anything else.

Two rules hold for every callback (the notifier's thread: TPDO, EMCY, a drive's heartbeat; the
heartbeat sender's, for a send that failed):
- lock: whatever it writes that others read (feedback, the drives' heartbeat times, the last
  EMCY codes, events) it writes under the one feedback_lock, and the readers (snapshot(),
  faults(), heartbeat_age(), event_list()) read under it;
- clock: every time it records is when the frame was on the bus, the frame's python-can
  timestamp through the protocol's clock (self.clock.monotonic(timestamp)), never the time the
  callback happens to run (a held-up notifier thread would age every drive at once).
"""

from __future__ import annotations

import logging
import time

import can
import canopen
import numpy as np

from drivers.cia402 import od
from drivers.cia402.eds import drive_dictionary
from drivers.cia402.statemachine import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    FAULT,
    FAULT_REACTION,
    OPERATION_ENABLED,
    state_of,
)
from drivers.errors import DriveFault, DriverError, FaultReport, HeartbeatLoss
from drivers.protocol import DriveProtocol

log = logging.getLogger(__name__)

EMCY_TEXT = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x5000: "device hardware",
    0x8130: "life guard or heartbeat error",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0x8612: "reference limit",
}
HEARTBEAT_ERROR = 0x8130  # CiA 301: life guard or heartbeat error
RESET_PAUSE = 0.01  # [s] after a fault reset, before the next controlword
STEP_PAUSE = 0.005  # [s] between the controlwords of enabling, and between SYNCs while waiting
SDO_TIMEOUT = 1.0  # [s] for each SDO answer during set-up (a drive, or a simulated one on a busy machine, may take more than canopen's 0.3 s)
STATE_TIMEOUT = 0.5  # [s, wall clock] for every drive to reach a power state
NMT_OPERATIONAL = 0x05  # the state byte of the master's heartbeat (CiA 301)
HEARTBEAT_BASE = 0x700  # a node's heartbeat COB-ID is this + its node id (CiA 301)
NOTIFIER_STOP = 0.2  # [s] how long close() waits for canopen's notifier thread to end


class HeartbeatProducer:
    """The master's heartbeat (NMT state operational) every period [s] by clock.send_periodic
    (python-can's cyclic sender on the wall clock, virtual time in lockstep), under `lock`
    (canopen's network.send_lock); a send that fails is noted (note(text), the first failure
    only), not raised (a bus-off is the streamer's to handle)."""

    def __init__(self, bus, cob_id: int, period: float, note, clock, lock=None):
        self.period, self.note = period, note
        self.msg = can.Message(arbitration_id=cob_id, data=[NMT_OPERATIONAL], is_extended_id=False)
        self.failures = 0
        self._task = clock.send_periodic(bus, self.msg, period, lock, self._failed)

    def _failed(self, exc: can.CanError) -> None:
        self.failures += 1
        if self.failures == 1:
            self.note(f"master heartbeat not sent: {exc}")

    def stop(self) -> None:
        self._task.stop()


class CiA402Protocol(DriveProtocol):
    """The drives of one bus in CSP mode (node ids from the config)."""

    def __init__(self, bus, config):
        super().__init__(bus, config)
        self.network: canopen.Network | None = None
        self.nodes: list[canopen.RemoteNode] = []
        self._last_emcy: dict[int, int] = {}
        self._heartbeat_seen = [0.0] * len(config.joints)
        self._heartbeat_task = None
        self._prev_pos: list[tuple[float, float] | None] = [None] * len(config.joints)

    # -- set-up ------------------------------------------------------------------------------------

    def connect(self) -> None:
        cfg, proto = self.config, self.config.protocol
        self.network = canopen.Network(self.bus)
        self.network.connect()
        for i, jd in enumerate(cfg.joints):
            node = canopen.RemoteNode(jd.node_id, drive_dictionary(jd.eds, jd.node_id))
            node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT
            self.network.add_node(node)
            self.nodes.append(node)
            self.network.subscribe(HEARTBEAT_BASE + jd.node_id, self._heartbeat_callback(i))
            node.emcy.add_callback(self._emcy_callback(i))
        self.network.nmt.state = "PRE-OPERATIONAL"
        period_us = int(round(1e6 / proto.rate_hz))
        for i, (jd, node) in enumerate(zip(cfg.joints, self.nodes)):
            try:
                sdo = node.sdo
                sdo[od.MODES_OF_OPERATION].raw = od.CSP
                sdo[od.COMMUNICATION_CYCLE].raw = period_us
                sdo[od.INTERPOLATION_PERIOD][1].raw = max(1, int(round(1e3 / proto.rate_hz)))
                sdo[od.FOLLOWING_ERROR_WINDOW].raw = int(round(jd.following_error_window * jd.scale))
                sdo[od.FOLLOWING_ERROR_TIMEOUT].raw = int(round(1e3 * proto.following_error_time))
                consumer = (proto.master_node_id << 16) | int(round(1e3 * proto.heartbeat_timeout))
                sdo[od.CONSUMER_HEARTBEAT][1].raw = consumer
                sdo[od.PRODUCER_HEARTBEAT].raw = int(round(1e3 * proto.heartbeat_period))
                node.rpdo.read()
                node.tpdo.read()
                for pdos in (node.rpdo, node.tpdo):  # the dictionary's own PDOs, e.g. RPDO2..4
                    for n in pdos.map:
                        if n != 1:
                            pdos[n].enabled = False
                rp, tp = node.rpdo[1], node.tpdo[1]
                rp.clear()
                rp.add_variable(od.CONTROLWORD)
                rp.add_variable(od.TARGET_POSITION)
                rp.trans_type, rp.enabled = 1, True
                tp.clear()
                tp.add_variable(od.STATUSWORD)
                tp.add_variable(od.POSITION_ACTUAL)
                tp.trans_type, tp.enabled = 1, True
                node.rpdo.save()
                node.tpdo.save()
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
                raise DriverError(f"{jd.name} (node {jd.node_id}): set-up over SDO failed: {exc}") from None
            tp.add_callback(self._tpdo_callback(i))
        self._heartbeat_task = HeartbeatProducer(self.bus, HEARTBEAT_BASE + proto.master_node_id,
                                                 proto.heartbeat_period, self.note, self.clock,
                                                 self.network.send_lock)
        self.network.nmt.state = "OPERATIONAL"

    # -- callbacks (notifier thread) ---------------------------------------------------------------

    def _tpdo_callback(self, i: int):
        def on_tpdo(pdo_map):
            now = self.clock.monotonic(pdo_map.timestamp)
            status = pdo_map[od.STATUSWORD].raw
            pos = float(pdo_map[od.POSITION_ACTUAL].raw)
            with self.feedback_lock:  # read_state() sees a reply whole, its time with its values
                fb = self.feedback[i]
                prev = self._prev_pos[i]
                if prev is not None and now > prev[1]:
                    fb.velocity = (pos - prev[0]) / (now - prev[1])
                self._prev_pos[i] = (pos, now)
                fb.position, fb.stamp = pos, now
                state = state_of(status)
                fb.enabled = state == OPERATION_ENABLED
                if state in (FAULT, FAULT_REACTION):
                    code = self._last_emcy.get(i, 0x1000)
                    fb.fault = (code, EMCY_TEXT.get(code, "drive fault"))
                else:
                    fb.fault = None
                fb.status = state
        return on_tpdo

    def _emcy_callback(self, i: int):
        def on_emcy(entry):
            if entry.code == 0:
                return
            text = EMCY_TEXT.get(entry.code, "emergency")
            with self.feedback_lock:  # as a TPDO: read_state() sees the fault with its code
                self._last_emcy[i] = entry.code
                self.feedback[i].fault = (entry.code, text)
                self.events.append(f"EMCY {self.config.joints[i].name}: 0x{entry.code:04X} {text}")
        return on_emcy

    def _heartbeat_callback(self, i: int):
        def on_heartbeat(can_id, data, timestamp):
            seen = self.clock.monotonic(timestamp)  # when it was on the bus
            with self.feedback_lock:
                self._heartbeat_seen[i] = seen
        return on_heartbeat

    def heartbeat_age(self) -> np.ndarray:
        """Seconds since each drive's last heartbeat was on the bus (inf before the first)."""
        now = self.clock.now()
        with self.feedback_lock:
            seen = list(self._heartbeat_seen)
        return np.array([now - t if t else np.inf for t in seen])

    def faults(self) -> list[FaultReport]:
        """The drives' own faults, then a HeartbeatLoss for each drive without a fault whose
        last heartbeat is older than heartbeat_timeout."""
        reported = super().faults()
        out = [FaultReport(*f) for f in reported]
        faulted = {i for i, _, _ in reported}
        age = self.heartbeat_age()
        for i, a in enumerate(age):
            if np.isfinite(a) and a > self.config.protocol.heartbeat_timeout and i not in faulted:
                out.append(HeartbeatLoss(i, HEARTBEAT_ERROR, f"heartbeat lost ({1e3 * a:.0f} ms)"))
        return out

    # -- cycle ------------------------------------------------------------------------------------

    def _write(self, controlword: int, setpoints=None) -> None:
        for i, node in enumerate(self.nodes):
            rp = node.rpdo[1]
            rp[od.CONTROLWORD].raw = controlword
            if setpoints is not None:
                rp[od.TARGET_POSITION].raw = int(round(float(setpoints[i])))
            rp.transmit()
        self.network.sync.transmit()

    def _wait_state(self, want: str, timeout: float) -> None:
        """SYNC after SYNC until every drive reports `want`, for `timeout` [s, wall clock]."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if all(f.status == want for f in self.feedback):
                return
            self.network.sync.transmit()
            self.clock.pause(STEP_PAUSE)
        bad = [self.config.joints[i].name for i, f in enumerate(self.feedback) if f.status != want]
        raise DriverError(f"drives did not reach {want}: {', '.join(bad)}")

    def enable(self, positions: np.ndarray) -> None:
        faulted = [i for i, f in enumerate(self.feedback) if f.fault]
        if faulted:
            self._write(CW_FAULT_RESET, positions)
            self.clock.pause(RESET_PAUSE)
            self._write(CW_DISABLE_VOLTAGE, positions)
            with self.feedback_lock:
                for i in faulted:
                    self.feedback[i].fault = None
                    self._last_emcy.pop(i, None)
        for cw in (CW_SHUTDOWN, CW_SWITCH_ON):
            self._write(cw, positions)
            self.clock.pause(STEP_PAUSE)
        self._write(CW_ENABLE_OPERATION, positions)
        self._wait_state(OPERATION_ENABLED, STATE_TIMEOUT)
        for i, f in enumerate(self.feedback):
            if f.fault:
                jd = self.config.joints[i]
                raise DriveFault(jd.name, *f.fault)

    def send(self, setpoints: np.ndarray, contact: bool = False) -> None:
        self._write(CW_ENABLE_OPERATION, setpoints)

    def request_feedback(self) -> None:
        self.network.sync.transmit()

    def quick_stop(self) -> None:
        self._write(CW_QUICK_STOP)

    def begin_compliant(self) -> None:
        # Power stage off (switch on disabled): no torque, the drive still reports its encoder.
        # A real arm needs its brakes released and gravity compensated for this; see the README.
        self._write(CW_DISABLE_VOLTAGE)

    def sample_compliant(self) -> None:
        self.network.sync.transmit()

    def disable(self) -> None:
        self._write(CW_DISABLE_VOLTAGE)

    def close(self) -> None:
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()
            self._heartbeat_task = None
        if self.network is not None:
            for node in self.nodes:
                node.pdo.stop()
            if self.network.notifier is not None:
                self.network.notifier.stop(NOTIFIER_STOP)
            self.network.bus = None  # the bus belongs to the caller
            self.network = None

    @classmethod
    def cycle_frames(cls, config):
        n = len(config.joints)
        return [(0, False)] + [(6, False)] * (2 * n)  # SYNC, n RPDO, n TPDO
