"""The master's heartbeat and the drivers' callbacks: heartbeats go out by python-can's cyclic
sender on absolute times (the n-th beat due n periods after the first, whatever each send
costs), under canopen's send lock, and stop with close(); in lockstep they tick on virtual
time. Every callback takes the feedback lock and records the frame's bus time, not the time it
runs.

The wall-clock tests judge drift by the lower envelope of the beats' offsets from their
schedule (t_n - n * period): each beat is late by the host's scheduling (never early), so the
earliest offset among a dozen beats at the start and among a dozen at the end are both the
schedule's own, give or take a few milliseconds on a busy host, unless the schedule itself
drifts. A sender that waits a period after each send (the drift these tests catch) drifts by the
send's time every beat: SEND_TIME * beats, several periods over a second."""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.arm import ArmDriver
from drivers.bus import open_bus
from drivers.cia402.master import HEARTBEAT_BASE, NMT_OPERATIONAL, CiA402Protocol, HeartbeatProducer
from drivers.config import load_drives_config
from drivers.frame_clock import CyclicSend, FrameClock, Periodic
from drivers.mit import codec
from drivers.mit.master import MITProtocol
from drivers.virtual import VirtualDrives

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 0.02  # [s] the shipped heartbeat period
SEND_TIME = 0.005  # [s] what each send of the slow bus costs: a quarter of the period
RUN = 1.0  # [s, wall] how long the wall-clock senders run
WINDOW = 12  # beats at each end whose earliest offset is compared
Q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.02])


def config(family: str):
    cfg = load_drives_config(ROOT / "config" / "drives" / f"panda_{family}.toml")
    return replace(cfg, bus=replace(cfg.bus, channel=f"test-hb-{uuid.uuid4().hex[:8]}"))


class SlowBus(can.BusABC):
    """A bus whose every send takes SEND_TIME [s] before the frame goes out (a slow adapter)."""

    def __init__(self, inner: can.BusABC):
        self.inner = inner
        super().__init__(channel="slow")

    def send(self, msg, timeout=None):
        time.sleep(SEND_TIME)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(0.0)) is not None:
        out.append(msg)
    return out


def drift(stamps, period: float) -> float:
    """How far [s] the schedule of the beats at `stamps` [s] moved from the first WINDOW to the
    last WINDOW: the earliest offset t_n - n * period in each, the later minus the earlier."""
    offsets = np.asarray(stamps) - period * np.arange(len(stamps))
    return float(offsets[-WINDOW:].min() - offsets[:WINDOW].min())


def assert_quiet_after_stop(rx: can.BusABC, period: float, cob_id: int) -> None:
    """No frame of cob_id arrives for 3 periods once its sender has stopped."""
    drain(rx)
    time.sleep(3 * period)
    assert [m for m in drain(rx) if m.arbitration_id == cob_id] == []


def test_master_heartbeats_keep_their_schedule_however_long_each_send_takes():
    channel = f"test-hb-{uuid.uuid4().hex[:8]}"
    tx, rx = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    slow = SlowBus(tx)
    notes = []
    try:
        hb = HeartbeatProducer(slow, HEARTBEAT_BASE + 127, PERIOD, notes.append, FrameClock(),
                               threading.Lock())
        assert isinstance(hb._task, CyclicSend) and not hb._task.native  # python-can's thread
        time.sleep(RUN)
        hb.stop()
        beats = drain(rx)
        assert {(m.arbitration_id, bytes(m.data)) for m in beats} == {(0x77F, bytes([NMT_OPERATIONAL]))}
        # one beat per period (python-can catches up on a late one), less a few the host may
        # have held up at the end; a sender waiting a period after each send makes 40
        assert RUN / PERIOD - 5 <= len(beats) <= RUN / PERIOD + 2
        # and it would be SEND_TIME * (len - WINDOW) ~ 0.19 s behind its schedule
        assert abs(drift([m.timestamp for m in beats], PERIOD)) <= PERIOD / 2
        assert_quiet_after_stop(rx, PERIOD, 0x77F)
        assert notes == []
    finally:
        slow.shutdown()
        tx.shutdown()
        rx.shutdown()


def test_an_interface_with_its_own_cyclic_sender_sends_the_heartbeat_itself():
    """As SocketCAN's broadcast manager: the interface's task, not python-can's thread, and
    stopping it twice (close() after the bus's own shutdown) is one stop."""

    class Native(can.BusABC):
        def __init__(self):
            self.tasks = []
            super().__init__(channel="native")

        def send(self, msg, timeout=None):
            raise AssertionError("the interface's own task sends, not send()")

        def _recv_internal(self, timeout):
            return None, False

        def _send_periodic_internal(self, msgs, period, duration=None, autostart=True, modifier_callback=None):
            task = type("Task", (), {"stops": 0, "msgs": msgs, "period": period})()
            task.stop = lambda: setattr(task, "stops", task.stops + 1)
            self.tasks.append(task)
            return task

    bus = Native()
    hb = HeartbeatProducer(bus, HEARTBEAT_BASE + 127, PERIOD, [].append, FrameClock())
    assert hb._task.native and len(bus.tasks) == 1
    (task,) = bus.tasks
    assert task.period == PERIOD and [(m.arbitration_id, bytes(m.data)) for m in task.msgs] == [(0x77F, b"\x05")]
    hb.stop()
    hb.stop()
    assert task.stops == 1
    bus.shutdown()


def test_the_simulations_periodic_actions_keep_their_schedule_however_long_each_takes():
    """Periodic (the virtual drives' timers and heartbeats on the wall clock) runs an action
    that takes half its period once per period. It skips the slots a held-up thread missed
    (one call per step), so the count is what is judged: one call per period, less those a busy
    host held up by more than a period; a timer that waited a period after each call would make
    a third fewer."""
    calls = []

    def slow(now):
        calls.append(now)
        time.sleep(PERIOD / 2)

    task = Periodic(PERIOD, slow, "test periodic")
    time.sleep(RUN)
    task.stop()
    n = len(calls)
    assert RUN / PERIOD - 8 <= n <= RUN / PERIOD + 1
    time.sleep(3 * PERIOD)
    assert len(calls) == n  # stopped


def test_a_connected_master_beats_on_python_cans_sender_under_canopens_send_lock_until_closed():
    cfg = config("cia402")
    period = cfg.protocol.heartbeat_period
    master_id = HEARTBEAT_BASE + cfg.protocol.master_node_id
    with VirtualDrives(cfg, Q0):
        raw, rx = open_bus(cfg.bus), open_bus(cfg.bus)
        try:
            arm = ArmDriver(cfg, raw)
            arm.connect()
            try:
                time.sleep(RUN)
                beats = [m for m in drain(rx) if m.arbitration_id == master_id]
                assert {bytes(m.data) for m in beats} == {bytes([NMT_OPERATIONAL])}
                # as many beats as their schedule spans (a held-up sender catches up on its
                # absolute times), and most of RUN's however busy the machine
                stamps = [m.timestamp for m in beats]
                assert abs(len(beats) - 1 - (stamps[-1] - stamps[0]) / period) <= 2, len(beats)
                assert len(beats) >= 0.5 * RUN / period, len(beats)
                assert abs(drift([m.timestamp for m in beats], period)) <= period / 2
                # while a PDO or SYNC holds canopen's send lock, no heartbeat goes out between
                with arm.protocol.network.send_lock:
                    time.sleep(period)  # a beat that was already past the lock is out by now
                    drain(rx)
                    time.sleep(3 * period)
                    assert [m for m in drain(rx) if m.arbitration_id == master_id] == []
            finally:
                arm.close()
            assert_quiet_after_stop(rx, period, master_id)
        finally:
            raw.shutdown()
            rx.shutdown()


def test_lockstep_heartbeats_tick_on_virtual_time():
    """One second of virtual time carries one second's beats, however long it took."""
    cfg = config("cia402")
    period = cfg.protocol.heartbeat_period
    master_id = HEARTBEAT_BASE + cfg.protocol.master_node_id
    with VirtualDrives(cfg, Q0, lockstep=True) as vd:
        raw, rx = open_bus(cfg.bus), open_bus(cfg.bus)
        bus = vd.master_bus(raw)
        try:
            with ArmDriver(cfg, bus, vd.master_clock()):
                drain(rx)
                vd.wait(1.0)
                beats = [m for m in drain(rx) if m.arbitration_id == master_id]
            assert abs(len(beats) - round(1.0 / period)) <= 1
        finally:
            bus.shutdown()
            raw.shutdown()
            rx.shutdown()


def test_a_failing_heartbeat_is_one_event_and_goes_on():
    class Refusing(can.BusABC):
        def __init__(self):
            self.tries = 0
            super().__init__(channel="refusing")

        def send(self, msg, timeout=None):
            self.tries += 1
            raise can.CanOperationError("No buffer space available")

        def _recv_internal(self, timeout):
            return None, False

    bus = Refusing()
    proto = CiA402Protocol(None, config("cia402"))
    hb = HeartbeatProducer(bus, HEARTBEAT_BASE + 127, PERIOD, proto.note, FrameClock())
    deadline = time.monotonic() + 10.0
    while bus.tries < 3 and time.monotonic() < deadline:
        time.sleep(PERIOD)
    hb.stop()
    bus.shutdown()
    assert bus.tries >= 3 and hb.failures == bus.tries
    assert proto.event_list() == ["master heartbeat not sent: No buffer space available"]


@pytest.fixture
def frozen_clocks(monkeypatch):
    """The system clock that stamps frames and the monotonic one, frozen [s]."""
    now = {"system": 1.7e9, "monotonic": 500.0}
    monkeypatch.setattr(time, "time", lambda: now["system"])
    monkeypatch.setattr(time, "monotonic", lambda: now["monotonic"])
    return now


def test_a_drives_heartbeat_is_timed_by_its_frame_not_by_when_it_is_handled(frozen_clocks):
    proto = CiA402Protocol(None, config("cia402"))
    proto._heartbeat_callback(1)(0x702, bytearray([NMT_OPERATIONAL]), frozen_clocks["system"] - 0.3)
    assert proto._heartbeat_seen[1] == pytest.approx(499.7, abs=1e-6)  # on the bus 0.3 s ago
    frozen_clocks["monotonic"] += 0.1  # read a while later
    age = proto.heartbeat_age()
    assert age[1] == pytest.approx(0.4, abs=1e-6) and np.isinf(age[0])


def test_an_mit_reply_is_timed_by_its_frame_not_by_when_it_is_handled(frozen_clocks):
    cfg = config("mit")
    proto = MITProtocol(None, cfg)
    node = cfg.joints[2].node_id
    data = codec.pack_reply(node, codec.STATE_ENABLED, 0.5, 0.0, 0.0, 35.0, 30.0, cfg.protocol.mit)
    old = frozen_clocks["system"] - 0.25
    proto._on_reply(can.Message(arbitration_id=codec.REPLY_BASE + node, data=data, timestamp=old,
                                is_extended_id=False))
    assert proto.feedback[2].stamp == pytest.approx(499.75, abs=1e-6)


@pytest.mark.parametrize("callback", ["heartbeat", "mit reply", "heartbeat failure"])
def test_every_callback_waits_for_the_feedback_lock(callback):
    if callback == "mit reply":
        cfg = config("mit")
        proto = MITProtocol(None, cfg)
        node = cfg.joints[0].node_id
        data = codec.pack_reply(node, 0xA, 0.5, 0.0, 0.0, 35.0, 30.0, cfg.protocol.mit)
        msg = can.Message(arbitration_id=codec.REPLY_BASE + node, data=data, timestamp=time.time(),
                          is_extended_id=False)
        call, done = (lambda: proto._on_reply(msg)), (lambda: proto.feedback[0].stamp > 0 and proto.events)
    elif callback == "heartbeat":
        proto = CiA402Protocol(None, config("cia402"))
        call = lambda: proto._heartbeat_callback(0)(0x701, bytearray([5]), time.time())  # noqa: E731
        done = lambda: proto._heartbeat_seen[0] > 0  # noqa: E731
    else:
        proto = CiA402Protocol(None, config("cia402"))
        hb = HeartbeatProducer.__new__(HeartbeatProducer)
        hb.failures, hb.note = 0, proto.note
        call = lambda: hb._failed(can.CanOperationError("bus-off"))  # noqa: E731
        done = lambda: bool(proto.events)  # noqa: E731
    with proto.feedback_lock:
        t = threading.Thread(target=call, daemon=True)
        t.start()
        t.join(0.2)
        assert t.is_alive() and not done()  # waiting for the lock
    t.join(5.0)
    assert done()
