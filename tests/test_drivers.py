"""Drivers: the bus layer, both protocols against their virtual device sides on python-can's
virtual bus, and every safety behaviour of the streamer, each injected fault asserting the stop
reason, that nothing after the fault goes beyond the stopping ramp, and that the joints end at
rest.

Runs are in lockstep (drivers.lockstep): the virtual drives and the streamer are stepped
together on virtual time, so what is asserted is the drives' behaviour, not the host's
scheduling, and the shipped watchdogs (3 cycles of feedback, 0.05 s for a setpoint, 0.1 s for a
heartbeat) stand. The device tests of late frames run on the wall clock, which is what they are
about."""

from __future__ import annotations

import os
import signal
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.arm import ArmDriver
from drivers.bus import BusConfig, cycle_load, frame_time, open_bus
from drivers.cia402 import statemachine as sm
from drivers.config import load_drives_config
from drivers.errors import BusLoadError, LockstepTimeout, NotConnectedError, NotEnabledError, PreflightError
from drivers.execute import execute
from drivers.mit import codec
from drivers.preflight import check_trajectory
from drivers.streaming import COMPLETED, Stop, StopReason
from drivers.virtual import FaultyBus, VirtualDrives, in_process_watchdogs
from command import main
from pbd.errors import LimitViolation
from pbd.io.trajectory import JointTrajectory, write_trajectory

ROOT = Path(__file__).resolve().parent.parent
FAMILIES = ["cia402", "mit"]
Q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.02])


def config(family: str, **stream):
    """The shipped drives config (its watchdogs as shipped) on a fresh virtual channel."""
    cfg = load_drives_config(ROOT / "config" / "drives" / f"panda_{family}.toml")
    cfg = replace(cfg, bus=replace(cfg.bus, channel=f"test-{uuid.uuid4().hex[:8]}"))
    return replace(cfg, stream=replace(cfg.stream, **stream))


@contextmanager
def lockstep_arm(cfg, start=Q0, **drives):
    """Virtual drives in lockstep and a connected ArmDriver stepped with them: (drives, arm)."""
    with VirtualDrives(cfg, start, lockstep=True, **drives) as vd:
        raw = open_bus(cfg.bus)
        bus = vd.master_bus(raw)
        try:
            with ArmDriver(cfg, bus, vd.master_clock()) as arm:
                yield vd, arm
        finally:
            bus.shutdown()
            raw.shutdown()


def motion(cfg, seconds: float = 1.6, amplitude: float = 0.3) -> JointTrajectory:
    """Every arm joint moving by `amplitude` [rad] on a cosine profile (at rest at both ends)."""
    rate = cfg.protocol.rate_hz
    t = np.arange(int(seconds * rate) + 1) / rate
    s = 0.5 * (1 - np.cos(np.pi * t / seconds))
    sd = 0.5 * np.pi / seconds * np.sin(np.pi * t / seconds)
    amp = np.r_[np.full(7, amplitude), 0.01]
    P = Q0 + s[:, None] * amp
    V = sd[:, None] * amp
    return JointTrajectory(cfg.names, rate, t, P, V)


class Capture:
    """Every frame the master sent, decoded to per-joint setpoints [joint units]."""

    def __init__(self, cfg):
        self.cfg, self.frames = cfg, []

    def __call__(self, msg):
        if not msg.is_rx:
            self.frames.append(msg)

    def setpoints(self) -> dict[int, list[float]]:
        return {i: [v for _, v in frames] for i, frames in self.timed_setpoints().items()}

    def timed_setpoints(self) -> dict[int, list[tuple[float, float]]]:
        """Per joint: (the frame's timestamp [s], its setpoint [joint units])."""
        out = {i: [] for i in range(len(self.cfg.joints))}
        ids = {j.node_id: i for i, j in enumerate(self.cfg.joints)}
        for m in self.frames:
            if self.cfg.protocol.family == "cia402":
                i = ids.get(m.arbitration_id - 0x200)
                if i is not None and len(m.data) == 6 and m.data[0] & 0x0F == 0x0F:
                    counts = int.from_bytes(bytes(m.data[2:6]), "little", signed=True)
                    out[i].append((m.timestamp, self.cfg.joints[i].to_joint(counts)))
            else:
                i = ids.get(m.arbitration_id)
                if i is not None and bytes(m.data) not in codec.SPECIAL:
                    p = codec.unpack_command(bytes(m.data), self.cfg.protocol.mit)[0]
                    out[i].append((m.timestamp, self.cfg.joints[i].to_joint(p)))
        return out


def resolution(cfg) -> np.ndarray:
    if cfg.protocol.family == "cia402":
        return np.array([1.0 / j.scale for j in cfg.joints])
    return np.array([codec.resolution(cfg.protocol.mit) / j.scale for j in cfg.joints])


SETTLE = 0.05  # [s] of virtual time the drives get after a run before they are looked at


def run(cfg, traj, hook=None, bus=None, start=None, **kw):
    """Execute traj on virtual drives in lockstep: (execution, capture, rest [rad/s], final positions)."""
    cap = Capture(cfg)
    with VirtualDrives(cfg, traj.positions[0] if start is None else start, lockstep=True) as vd:
        master = bus or open_bus(cfg.bus)
        try:
            ex = execute(traj, cfg, bus=master, hook=hook, signals=kw.pop("signals", False), listeners=[cap],
                         lockstep=vd.lockstep, **kw)
        finally:
            master.shutdown()
        vd.wait(SETTLE)
        rest = max(abs(d.dyn.velocity) / d.spec.scale for d in vd.drives)
        final = vd.joint_positions()
    return ex, cap, rest, final


def assert_ramp_stop(ex, cap, rest, cfg, reason: StopReason, joint: str | None = None):
    res = ex.result
    assert res.stop.reason is reason and res.stop.joint == joint, res.stop_reason
    f = res.fault_cycle
    assert f is not None and f > 0
    dt = 1.0 / cfg.protocol.rate_hz
    C = res.commanded
    v = np.diff(C, axis=0) / dt
    acc, jerk = cfg.limits("acceleration"), cfg.limits("jerk")
    v_f = np.abs(v[f - 1])
    # Nothing after the fault speeds up beyond what the ramp's first cycles allow ...
    assert np.all(np.abs(v[f:]) <= v_f + 2 * acc * dt + 1e-9)
    # ... and the stop covers no more than its stopping distance.
    t_stop = v_f / acc + 2 * acc / jerk + 3 * dt
    assert np.all(np.abs(C[-1] - C[f - 1]) <= v_f * t_stop + 1e-6)
    # The last setpoint frames on the bus are the ramp's end, not a trajectory point.
    sent = cap.setpoints()
    for i, seq in sent.items():
        if seq:
            assert abs(seq[-1] - C[-1][i]) <= 1.01 * resolution(cfg)[i] + 1e-12 or not res.sent[-1]
    planned_after = ex.planned[min(f + 10, len(ex.planned) - 1)]
    assert np.any(np.abs(C[-1] - planned_after) > 1e-3), "the arm went on along the trajectory"
    assert rest < 1e-3, f"joints still moving at {rest} rad/s"


# --- bus layer ------------------------------------------------------------------------------------


def test_worst_case_frame_lengths():
    c = BusConfig()
    assert frame_time(8, c) * c.bitrate == 135  # 8 x 8 + 47 + floor(97 / 4)
    assert frame_time(0, c) * c.bitrate == 55
    assert frame_time(8, c, extended=True) * c.bitrate == 64 + 67 + (54 + 64 - 1) // 4
    fd = BusConfig(fd=True, data_bitrate=5_000_000)
    assert frame_time(8, fd, fd_frame=True) < frame_time(8, c)  # the data phase is 5x faster
    assert cycle_load([(8, False)] * 16, 500.0, c) == pytest.approx(1.08)


@pytest.mark.parametrize("family", FAMILIES)
def test_bus_load_above_the_limit_is_refused(family, tmp_path, capsys):
    cfg = config(family)
    text = (ROOT / "config" / "drives" / f"panda_{family}.toml").read_text().replace("rate_hz = 250.0", "rate_hz = 500.0")
    path = tmp_path / "fast.toml"
    path.write_text(text)
    traj = motion(replace(cfg, protocol=replace(cfg.protocol, rate_hz=500.0)))
    write_trajectory(traj, tmp_path / "t.csv")
    assert main(["execute", str(tmp_path / "t.csv"), "--drives", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bus load" in err[0] and "exceeds 80 %" in err[0]
    fd = replace(cfg, bus=replace(cfg.bus, fd=True), protocol=replace(cfg.protocol, rate_hz=500.0))
    if family == "mit":  # MIT frames go out as CAN FD frames then, and fit
        from drivers.preflight import check_bus_load

        assert check_bus_load(fd) < 0.8
    with pytest.raises(BusLoadError):
        from drivers.preflight import check_bus_load

        check_bus_load(replace(cfg, protocol=replace(cfg.protocol, rate_hz=500.0)))


# --- protocol pieces ---------------------------------------------------------------------------


def test_cia402_state_machine():
    s = sm.SWITCH_ON_DISABLED
    for cw, want in ((sm.CW_SHUTDOWN, sm.READY), (sm.CW_SWITCH_ON, sm.SWITCHED_ON),
                     (sm.CW_ENABLE_OPERATION, sm.OPERATION_ENABLED), (sm.CW_QUICK_STOP, sm.QUICK_STOP_ACTIVE),
                     (sm.CW_DISABLE_VOLTAGE, sm.SWITCH_ON_DISABLED)):
        s = sm.next_state(s, cw, 0)
        assert s == want
        assert sm.state_of(sm.statusword_of(s)) == s
    assert sm.next_state(sm.FAULT, sm.CW_ENABLE_OPERATION, 0) == sm.FAULT
    assert sm.next_state(sm.FAULT, sm.CW_FAULT_RESET, 0) == sm.SWITCH_ON_DISABLED
    assert sm.next_state(sm.FAULT, sm.CW_FAULT_RESET, sm.CW_FAULT_RESET) == sm.FAULT  # needs a rising edge


@settings(max_examples=200, deadline=None)
@given(st.floats(-12.5, 12.5), st.floats(-10, 10), st.floats(0, 500), st.floats(0, 5), st.floats(-28, 28))
def test_mit_command_round_trip(p, v, kp, kd, t):
    r = load_drives_config(ROOT / "config" / "drives" / "panda_mit.toml").protocol.mit
    data = codec.pack_command(p, v, kp, kd, t, r)
    assert len(data) == 8 and data not in codec.SPECIAL or abs(p) > 12.49
    got = codec.unpack_command(data, r)
    steps = [2 * r.p_max / 65535, 2 * r.v_max / 4095, r.kp_max / 4095, r.kd_max / 4095, 2 * r.t_max / 4095]
    for x, y, s in zip((p, v, kp, kd, t), got, steps):
        assert abs(x - y) <= 0.5 * s + 1e-9
    assert codec.in_range(p, v, kp, kd, t, r) is None
    assert "position" in codec.in_range(13.0, v, kp, kd, t, r)


def test_mit_reply_round_trip():
    r = load_drives_config(ROOT / "config" / "drives" / "panda_mit.toml").protocol.mit
    d = codec.pack_reply(5, 0xD, 1.234, -2.5, 3.0, 40.0, 35.0, r)
    out = codec.unpack_reply(d, r)
    assert out["id"] == 5 and out["state"] == 0xD and out["t_rotor"] == 35.0
    assert abs(out["position"] - 1.234) < 2 * r.p_max / 65535


@pytest.mark.parametrize("family", FAMILIES)
def test_arm_fails_loudly_before_connect_and_beyond_limits(family):
    cfg = config(family)
    with VirtualDrives(cfg, Q0, lockstep=True) as vd:
        bus = vd.master_bus(open_bus(cfg.bus))
        arm = ArmDriver(cfg, bus, vd.master_clock())
        assert not arm.is_connected
        with pytest.raises(NotConnectedError):
            arm.command(Q0)
        with pytest.raises(NotConnectedError):
            arm.read_state()
        with arm:
            assert arm.is_connected
            with pytest.raises(NotEnabledError):
                arm.command(Q0)
            arm.enable()
            bad = Q0.copy()
            bad[3] = 0.5  # panda_joint4's upper limit is -0.0698
            with pytest.raises(LimitViolation) as info:
                arm.command(bad)
            assert info.value.joint == "panda_joint4" and info.value.value == 0.5
            assert info.value.limit == pytest.approx(-0.0698)
            bad[3] = np.nan
            with pytest.raises(LimitViolation):
                arm.command(bad)
        assert not arm.is_connected
        bus.shutdown()
        bus.inner.shutdown()


def test_drive_command_timeout_and_master_heartbeat_loss():
    """The drive's own watchdogs: no setpoint for the command timeout -> RPDO timeout, and no
    sooner; no master heartbeat for the consumer time -> heartbeat error, and no sooner."""
    cfg = config("cia402")
    p = cfg.protocol
    period = 1.0 / p.rate_hz
    with lockstep_arm(cfg) as (vd, arm):
        arm.enable()
        vd.wait(p.command_timeout - 2 * period)
        assert vd.drives[0].state == sm.OPERATION_ENABLED
        vd.wait(3 * period)
        assert vd.drives[0].state == sm.FAULT
        assert vd.drives[0].node.sdo[0x603F].raw == 0x8250
        arm.request_feedback()
        vd.wait(period)
        assert any(code == 0x8250 for _, code, _ in arm.read_state().faults)
        arm.enable()  # fault reset and enable again
        assert vd.drives[0].state == sm.OPERATION_ENABLED
        arm.protocol._heartbeat_task.stop()
        cycles = 0
        while vd.drives[0].state != sm.FAULT and cycles < 2 * p.heartbeat_timeout / period:
            arm.command(Q0)
            vd.wait(period)
            cycles += 1
        assert vd.drives[0].node.sdo[0x603F].raw == 0x8130
        # the last heartbeat went out before the producer stopped: a timeout, plus at most a period of it
        assert p.heartbeat_timeout - p.heartbeat_period <= cycles * period <= p.heartbeat_timeout + 2 * period


def test_following_error_pairs_each_setpoint_with_the_feedback_that_answers_it():
    from drivers.streaming import StreamResult

    t = np.arange(6) * 0.004
    commanded = np.c_[np.arange(6) * 0.01, np.zeros(6)]
    # joint 0 follows one cycle behind, but its feedback of cycle 3 did not arrive (the value
    # is still cycle 2's); joint 1 is 0.005 off at cycle 4
    measured = np.c_[np.r_[0.0, 0.0, 0.01, 0.01, 0.03, 0.04], np.r_[0, 0, 0, 0, 0.005, 0]]
    fresh = np.ones((6, 2), dtype=bool)
    fresh[3, 0] = False
    res = StreamResult(COMPLETED, None, t, commanded, measured, np.zeros(6), 0, np.full(6, np.nan), True,
                       lag=1, fresh=fresh)
    err = res.following_error()
    assert err.shape == (5, 2) and np.isnan(err[2, 0])  # cycle 3's stale value answers no setpoint
    assert np.allclose(np.delete(err[:, 0], 2), 0.0) and err[3, 1] == pytest.approx(0.005)
    assert res.max_following_error() == pytest.approx([0.0, 0.005])
    assert res.summary()["max_following_error"] == pytest.approx([0.0, 0.005])
    # without freshness (older results) every cycle counts, the stale one included
    old = StreamResult(COMPLETED, None, t, commanded, measured, np.zeros(6), 0, np.full(6, np.nan), True, lag=1)
    assert old.max_following_error() == pytest.approx([0.01, 0.005])
    # a joint whose feedback never came has no figure, rather than a made-up one
    silent = StreamResult(COMPLETED, None, t, commanded, measured, np.zeros(6), 0, np.full(6, np.nan), True,
                          lag=1, fresh=np.c_[np.ones(6, bool), np.zeros(6, bool)])
    assert np.isnan(silent.max_following_error()[1])


def test_frame_clock_puts_bus_timestamps_on_the_monotonic_clock(caplog, monkeypatch):
    """The conversion is arithmetic on two clocks, so both are frozen here (a busy host cannot
    move them between two reads): the system clock that stamps frames and the monotonic one."""
    from drivers.frame_clock import FrameClock

    now = {"system": 1.7e9, "monotonic": 500.0}  # [s]
    monkeypatch.setattr(time, "time", lambda: now["system"])
    monkeypatch.setattr(time, "monotonic", lambda: now["monotonic"])
    clock = FrameClock("test bus")
    assert clock.monotonic(now["system"] - 0.010) == pytest.approx(499.990, abs=1e-6)  # on the bus 10 ms ago
    assert clock.monotonic(now["system"] + 0.0005) == 500.0  # a hair early: now, never later
    assert clock.monotonic(None) == 500.0  # no timestamp: now
    assert not caplog.records and clock.foreign == 0
    # the system clock stepped an hour ahead between two frames: the next frame's delay is
    # still its own (each frame is converted with the clocks of its moment)
    stamp = now["system"] - 0.010
    now["system"] += 3600.0
    assert clock.monotonic(now["system"] - 0.010) == pytest.approx(499.990, abs=1e-6)
    # a frame stamped before the step now looks an hour old: not a bus time, timed when handled
    assert clock.monotonic(stamp) == 500.0 and clock.foreign == 1
    # an adapter counting from its own start: every frame timed when handled, said once
    other = FrameClock("usb adapter")
    with caplog.at_level("WARNING"):
        assert other.monotonic(12.5) == 500.0 and other.monotonic(12.6) == 500.0
    assert other.foreign == 2
    assert sum("usb adapter" in r.getMessage() for r in caplog.records) == 1


def test_joint_sampled_at_a_time_reads_where_the_hand_had_put_it_then():
    from drivers.virtual_drive import JointDynamics

    dyn = JointDynamics(0.5)
    t0 = dyn.t
    for i in range(1, 11):
        dyn.moved_to(0.5 + i, t0 + i * 0.01)
    assert dyn.position_at(t0 + 0.005) == 0.5  # before the first move
    assert dyn.position_at(t0 + 0.0355) == 3.5 and dyn.position_at(t0 + 1.0) == 10.5 == dyn.position
    for i in range(11, 101):
        dyn.moved_to(0.5 + i, t0 + i * 0.01)
    assert dyn.position_at(t0 + 0.455) == 45.5 and dyn.position_at(t0 + 1.0) == 100.5 == dyn.position
    assert dyn.position_at(t0 + 0.05) == 36.5  # older than the 64 kept: the one just before them
    dyn.target = 0.0
    dyn.step("follow", t0 + 1.1)  # the motor moves it now: the hand's moves are history
    assert dyn.position_at(t0 + 0.5) == dyn.position < 100.5
    dyn.step("hold", t0 + 1.0)  # a time before the last step is no step
    assert dyn.t == pytest.approx(t0 + 1.1)


def test_read_state_gives_each_position_with_the_time_of_its_own_reply():
    """Replies come in on another thread; a state read meanwhile must not pair one reply's
    position with the next one's time (the following error would count a cycle of motion)."""
    import sys

    from drivers.mit.master import MITProtocol

    cfg = config("mit")
    proto = MITProtocol(None, cfg)
    arm = ArmDriver(cfg, None)
    arm.protocol = proto
    written, seen, stop = {}, [], threading.Event()
    node, fb, ranges = cfg.joints[0].node_id, proto.feedback[0], cfg.protocol.mit

    def replies():
        i = 0
        while not stop.is_set():
            i += 1
            p = ((i % 20000) - 10000) * 1e-3
            data = codec.pack_reply(node, codec.STATE_ENABLED, p, 0.0, 0.0, 30.0, 30.0, ranges)
            proto._on_reply(can.Message(arbitration_id=codec.REPLY_BASE + node, data=data, timestamp=time.time()))
            written[fb.stamp] = fb.position  # this thread alone writes: what it just wrote

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can
    writer = threading.Thread(target=replies, daemon=True)
    writer.start()
    try:
        t_end, stamps = time.monotonic() + 10.0, set()
        while time.monotonic() < t_end and len(stamps) < 300:  # a starved writer: more time
            st = arm.read_state()
            seen.append((st.stamps[0], cfg.joints[0].to_motor(st.positions[0])))
            stamps.add(st.stamps[0])
    finally:
        stop.set()
        writer.join(1.0)
        sys.setswitchinterval(interval)
    pairs = [(s, p) for s, p in seen if s in written]
    assert len({s for s, _ in pairs}) > 100
    bad = [(s, p, written[s]) for s, p in pairs if abs(p - written[s]) > 1e-9]
    assert not bad, f"{len(bad)} of {len(pairs)} reads paired a position with another reply's time"


def test_an_answer_is_paired_only_when_its_time_tells_which_frames_it_answers():
    """A drive answers within reply_window: feedback on the bus after cycle k-1's frames began,
    and later than reply_window after cycle k-2's had gone out, answers cycle k-1. Feedback from
    before is stale; feedback from that window, when cycle k-1 followed k-2 closely, may be a
    late answer to k-2, and is not paired either."""
    from drivers.streaming import StreamResult

    n, period, w = 8, 0.004, 0.003
    start = np.arange(n) * period
    start[5] = start[4] + 0.0005  # cycle 4 was late, cycle 5 kept the schedule
    end = start + 0.0002
    stamps = np.zeros((n, 2))
    stamps[1:] = end[:-1, None] + 0.0003  # read at cycle k: the answer to k-1, 0.3 ms after its frames
    commanded = np.c_[np.arange(n) * 0.01, np.arange(n) * 0.01]
    measured = np.r_[commanded[:1], commanded[:-1]]  # an answer shows the setpoint it answers
    stamps[3, 0], measured[3, 0] = stamps[2, 0], measured[2, 0]  # joint 0's answer to cycle 2 never came
    # read at cycle 6: joint 0 answered cycle 5 3.3 ms after cycle 4's frames; joint 1's
    # answer is a late one to cycle 4, 0.8 ms after them (0.3 ms after cycle 5 began)
    stamps[6, 0] = end[4] + 0.0033
    stamps[6, 1], measured[6, 1] = end[4] + 0.0008, commanded[4, 1]
    res = StreamResult(COMPLETED, None, start, commanded, measured, np.zeros(n), 0, np.full(n, np.nan), True,
                       lag=1, stamps=stamps, send_start=start, send_end=end, reply_window=w)
    ok = res.answered()
    want = np.ones((n, 2), dtype=bool)
    want[0] = False  # no frames before the first cycle's, nothing to answer
    want[3, 0] = False  # stale
    want[6, 1] = False  # within the window of cycle 4's frames: cannot be told from an answer to them
    assert np.array_equal(ok, want), ok
    err = res.following_error()
    assert np.nanmax(err) == pytest.approx(0.0) and np.isnan(err[5, 1])
    # pairing it anyway would have counted its delay as a following error of one cycle
    assert abs(commanded[5, 1] - measured[6, 1]) == pytest.approx(0.01)
    # cycle 6 began a full period after cycle 5: the answers read at cycle 7 are paired again
    assert ok[7].all()
    one = StreamResult(Stop(StopReason.INTERRUPT), 0, start[:1], commanded[:1], measured[:1], np.zeros(1), 0, np.full(1, np.nan),
                       True, lag=1, stamps=stamps[:1], send_start=start[:1], send_end=end[:1], reply_window=w)
    assert one.answered().shape == (1, 2) and not one.answered().any()  # a run stopped at its first cycle
    assert res.summary()["following_error_cycles"] == pytest.approx([6 / 7, 6 / 7])
    # a cycle whose frames did not go out has no answer, and no late answer to confuse
    start2, end2 = start.copy(), end.copy()
    start2[4] = end2[4] = np.nan
    ok2 = replace(res, send_start=start2, send_end=end2).answered()
    assert not ok2[5].any() and ok2[6].all()


# A setpoint step [motor units]: well above the resolution, and small enough that following it
# stays within the following-error window (0.02 rad) of joint 1.
MOTOR_STEP = {"cia402": 2000.0, "mit": 0.015}


def _drive_ok(drive, family: str) -> bool:
    return drive.state == (sm.OPERATION_ENABLED if family == "cia402" else codec.STATE_ENABLED)


def _setpoint_frames(cfg, family: str, node: int, target: float, stamp: float) -> list[can.Message]:
    """The frames that command drive `node` to `target` [motor units], stamped `stamp` [s, system clock]."""
    if family == "cia402":
        rpdo = (0x0F).to_bytes(2, "little") + int(round(target)).to_bytes(4, "little", signed=True)
        return [can.Message(arbitration_id=0x200 + node, data=rpdo, is_extended_id=False, timestamp=stamp),
                can.Message(arbitration_id=0x80, data=b"", is_extended_id=False, timestamp=stamp)]
    p = cfg.protocol
    data = codec.pack_command(target, 0.0, p.kp, p.kd, 0.0, p.mit)
    return [can.Message(arbitration_id=node, data=data, is_extended_id=False, timestamp=stamp)]


def _answers(family: str, bus, node: int, within: float) -> list[can.Message]:
    """The answers of drive `node` [TPDO1 or MIT reply] that `bus` receives within `within` [s]."""
    want = 0x180 + node if family == "cia402" else codec.REPLY_BASE + node
    out, t_end = [], time.monotonic() + within
    while (left := t_end - time.monotonic()) > 0:
        m = bus.recv(left)
        if m is not None and m.arbitration_id == want:
            out.append(m)
    return out


def _answered_position(cfg, family: str, msg: can.Message) -> float:
    if family == "cia402":
        return int.from_bytes(bytes(msg.data[2:6]), "little", signed=True)
    return codec.unpack_reply(bytes(msg.data), cfg.protocol.mit)["position"]


@contextmanager
def _enabled_arm_and_probe(family: str):
    """An enabled arm on virtual drives, and a probe bus on the same channel that keeps the
    timestamps it is given (so a frame can be sent as an old one): (cfg, drive 0, its node id, probe).
    On the wall clock, which these tests are about, with the watchdogs widened for drives in
    this process (in_process_watchdogs)."""
    cfg = in_process_watchdogs(config(family))
    with VirtualDrives(cfg, Q0) as vd:
        master, probe = open_bus(cfg.bus), open_bus(cfg.bus, preserve_timestamps=True)
        try:
            with ArmDriver(cfg, master) as arm:
                arm.enable()
                yield cfg, vd.drives[0], cfg.joints[0].node_id, probe
        finally:
            master.shutdown()
            probe.shutdown()


@pytest.mark.parametrize("family", FAMILIES)
def test_virtual_drive_answers_within_the_reply_window_or_not_at_all(family):
    """A frame the drive gets to later than reply_window after it was on the bus (its bus
    timestamp) is applied but not answered: its answer would come after newer frames."""
    with _enabled_arm_and_probe(family) as (cfg, drive, node, probe):
        window = cfg.protocol.reply_window / cfg.protocol.rate_hz
        assert drive.reply_deadline == pytest.approx(window)
        _answers(family, probe, node, 0.02)  # what enabling left on the bus
        p0, step = drive.dyn.position, 0.2 * MOTOR_STEP[family]
        before = drive.late_frames
        for i in range(5):  # 10 windows old: never answered, however busy the machine
            for m in _setpoint_frames(cfg, family, node, p0 + step * (i + 1), time.time() - 10 * window):
                probe.send(m)
        assert _answers(family, probe, node, 0.05) == []
        assert drive.late_frames - before >= 5  # (a frame of enabling's that a busy machine made late adds one)
        assert drive.dyn.target == pytest.approx(p0 + 5 * step, abs=0.1 * step)  # applied
        # frames sent now are answered: a drive thread held up past the window on one (a busy
        # machine) does not answer that one, so fresh frames are sent until one is answered,
        # 40 at most
        answered = []
        for _ in range(40):
            for m in _setpoint_frames(cfg, family, node, drive.dyn.target, time.time()):
                probe.send(m)
            answered = _answers(family, probe, node, 0.01)
            if answered:
                break
        assert len(answered) >= 1
        assert _drive_ok(drive, family)


@pytest.mark.parametrize("family", FAMILIES)
def test_virtual_drive_moves_on_the_bus_times_of_its_setpoints(family):
    """Setpoints a held-up drive thread handles in one burst were a cycle apart on the bus, and
    the joint moves as if it had had those cycles: the answer to the last of six shows the joint
    where four cycles of first-order tracking put it (CiA 402: at the last target, MIT: at the
    one before, within the lag first-order tracking of a ramp settles to), not where a burst of
    microseconds would (several steps behind)."""
    with _enabled_arm_and_probe(family) as (cfg, drive, node, probe):
        period = 1.0 / cfg.protocol.rate_hz
        p0, step = drive.dyn.position, MOTOR_STEP[family]
        for m in _setpoint_frames(cfg, family, node, p0, time.time()):
            probe.send(m)  # following from here on (MIT: the stiffness of free motion)
        time.sleep(0.03)
        _answers(family, probe, node, 0.02)
        tau = drive.dyn.tau
        targets = p0 + step * np.arange(1, 7)
        for attempt in range(5):  # the last frame is answered unless the drive thread is held up
            now = time.time()
            for i, x in enumerate(targets):
                for m in _setpoint_frames(cfg, family, node, x, now - (len(targets) - 1 - i) * period):
                    probe.send(m)
            got = _answers(family, probe, node, 0.05)
            if got:
                break
            targets = targets + 6 * step
        assert len(got) == 1, f"{len(got)} answers"  # the older five were late: unanswered
        shown = targets[-1] if family == "cia402" else targets[-2]
        resid = abs(_answered_position(cfg, family, got[0]) - shown)
        q = np.exp(-period / tau)  # what is left of a step after a cycle; steps add up to q / (1 - q)
        assert resid <= (q / (1 - q) + 0.05) * step, (resid / step, tau)
        assert _drive_ok(drive, family)


def _bare_streamer(cfg):
    """A Streamer whose watchdogs can be called one by one (no arm behind it)."""
    from types import SimpleNamespace

    from drivers.frame_clock import FrameClock
    from drivers.streaming import Streamer

    return Streamer(SimpleNamespace(bus=None, protocol=None, is_connected=False, clock=FrameClock()), cfg)


def _state(cfg, age=None, positions=None):
    from types import SimpleNamespace

    n = len(cfg.joints)
    return SimpleNamespace(faults=[], age=np.zeros(n) if age is None else age,
                           positions=np.zeros(n) if positions is None else positions)


def test_feedback_lost_needs_the_cycles_and_their_time():
    """Cycles that follow a late one closely (the schedule is kept below late_factor periods)
    give a drive no time to answer: three of them without new feedback are not three missed
    cycles. Three cycles and three periods are."""
    from types import SimpleNamespace

    cfg = config("mit")
    streamer = _bare_streamer(cfg)
    period, n = streamer.period, cfg.stream.feedback_timeout_cycles

    def age(age_j0: float):
        a = np.full(len(cfg.joints), 0.2 * period)
        a[0] = age_j0
        return a

    m = SimpleNamespace(silent=np.zeros(len(cfg.joints), dtype=int))
    m.silent[0] = n  # joint 0's feedback unchanged for n bunched cycles, 1.2 periods old: not lost
    assert streamer._feedback_lost(m, 10, _state(cfg, age(1.2 * period))) is None
    # n cycles, and n periods old: lost
    why = streamer._feedback_lost(m, 10, _state(cfg, age(n * period + 1e-4)))
    assert why.reason is StopReason.FEEDBACK_LOST and why.joint == cfg.names[0]
    assert str(why).startswith(f"feedback lost: {cfg.names[0]} silent for {n} cycles")
    # and old feedback alone, with the cycles not yet counted, is not lost either
    m.silent[0] = n - 1
    assert streamer._feedback_lost(m, 20, _state(cfg, age(10 * period))) is None


def test_path_tolerance_judges_only_feedback_that_answers_its_setpoint():
    """Feedback that does not answer its setpoint (stale: the drive's answer did not come, or
    came too late to be told from an answer to older frames) is the feedback watchdog's: it may
    be a cycle's motion or more behind, and must not pass for a path error."""
    from types import SimpleNamespace

    cfg = config("cia402")
    streamer = _bare_streamer(cfg)
    tol = cfg.stream.path_tolerance
    setpoint = np.zeros(len(cfg.joints))
    m = SimpleNamespace(history=[setpoint] * 4)
    off = setpoint.copy()
    off[6] = 1.5 * tol  # panda_joint7 1.5 tolerances from its setpoint
    stale = np.ones(len(cfg.joints), dtype=bool)
    stale[6] = False
    assert streamer._path_tolerance(m, 10, _state(cfg, positions=off), stale) is None
    why = streamer._path_tolerance(m, 10, _state(cfg, positions=off), np.ones(len(cfg.joints), dtype=bool))
    assert why.reason is StopReason.PATH_TOLERANCE and why.joint == "panda_joint7"
    # the setpoint judged is the one the following error pairs with it (lag cycles back)
    m.history = [setpoint, setpoint, setpoint, off]
    assert streamer._path_tolerance(m, 10, _state(cfg, positions=off), np.ones(len(cfg.joints), dtype=bool)) is None


# --- full trajectories ----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_default_trajectory_executes_and_the_log_decodes(family, default_trajectory_file, tmp_path):
    from pbd.io.trajectory import read_trajectory

    cfg = config(family)
    traj = read_trajectory(default_trajectory_file)
    ex, cap, rest, final = run(cfg, _at(traj, cfg), log_dir=tmp_path / "log")
    res = ex.result
    assert res.stop == COMPLETED and res.at_rest and res.clock == "lockstep"
    ferr = res.max_following_error()
    assert np.all(ferr < 0.25 * cfg.limits("following_error_window")), ferr
    # In lockstep every cycle's feedback answers its setpoint (StreamResult.answered): the
    # following error is judged on all of them, and no cycle was late.
    assert res.answered()[1:].all() and res.late_replies() == 0 and res.deadline_misses == 0
    # The candump log, read back with python-can, carries the commanded trajectory.
    log_cap = Capture(cfg)
    for msg in can.LogReader(str(tmp_path / "log" / "bus.log")):
        msg.is_rx = False
        log_cap(msg)
    decoded = log_cap.setpoints()
    res_j = resolution(cfg)
    for i in range(len(cfg.joints)):
        seq = np.array(decoded[i])
        want = res.commanded[res.sent][:, i]
        n = min(len(seq), len(want))
        assert n >= len(ex.planned)
        assert np.all(np.abs(seq[-n:] - want[-n:]) <= 0.5 * res_j[i] + 1e-12)
    assert (tmp_path / "log" / "joints.csv").exists() and (tmp_path / "log" / "summary.json").exists()
    assert np.abs(final - traj.positions[-1][[traj.joints.index(n) for n in cfg.names]]).max() < 2 * res_j.max() + 1e-3


@pytest.mark.parametrize("family", FAMILIES)
def test_bus_log_and_joints_csv_of_a_lockstep_run_are_on_one_time_base(family, tmp_path):
    """In lockstep bus.log and joints.csv are on one time base, virtual time from the first
    frame: no time is negative (can-utils' canplayer refuses those), the set-up frames come
    first, in time order; decoded from the log, each cycle's setpoint frames are at that
    cycle's t in joints.csv (within a microsecond) and carry its commanded positions."""
    cfg = config(family)
    ex, *_ = run(cfg, motion(cfg, seconds=0.8), log_dir=tmp_path)
    res = ex.result
    rows = np.genfromtxt(tmp_path / "joints.csv", delimiter=",", names=True)
    t = rows["t"][res.sent]
    log_cap = Capture(cfg)
    stamps = []
    for msg in can.LogReader(str(tmp_path / "bus.log")):
        stamps.append(msg.timestamp)
        log_cap(msg)  # the frames the master sent (T)
    assert np.all(np.diff(stamps) >= 0) and stamps[0] == 0.0 and t[0] > 0  # the set-up before the first cycle
    res_j = resolution(cfg)
    for i, frames in log_cap.timed_setpoints().items():
        times, values = np.array(frames).T
        streamed = times >= t[0] - 1e-6  # from the first cycle on: one frame a cycle, at its t
        assert np.abs(times[streamed] - t).max() < 1e-6, (cfg.names[i], times[streamed][:3], t[:3])
        assert np.all(np.abs(values[streamed] - res.commanded[res.sent][:, i]) <= 0.5 * res_j[i] + 1e-12)


@pytest.mark.parametrize("family", FAMILIES)
def test_a_lockstep_summary_records_its_clock_and_no_timing_figures(family, tmp_path):
    """summary.json of a lockstep run: clock "lockstep", the timing figures null with the
    reason (not zeros), joints.csv's lateness empty; the bus load measured over the streaming
    cycles only, without the set-up frames that take no virtual time: MIT's is its planned
    worst case, CiA 402's that plus the heartbeats (one 1-byte frame per drive and the master
    per heartbeat period), which the plan leaves out."""
    import json

    cfg = config(family)
    run(cfg, motion(cfg, seconds=0.8), log_dir=tmp_path)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["clock"] == "lockstep"
    assert s["not_measured"] == {"reason": "lockstep (virtual time): no timing measured",
                                 "figures": ["jitter_us", "deadline_misses", "latency_ms"]}
    assert s["jitter_us"] == {"p50": None, "p99": None, "max": None} and s["deadline_misses"] is None
    assert s["latency_ms"] == {"p50": None, "p99": None}
    lateness = np.genfromtxt(tmp_path / "joints.csv", delimiter=",", names=True)["lateness_us"]
    assert np.isnan(lateness).all()
    load = s["bus_load"]
    assert load["measured_over"] == "the streaming cycles (virtual time)"
    heartbeats = 0.0
    if family == "cia402":
        heartbeats = (len(cfg.joints) + 1) * frame_time(1, cfg.bus) / cfg.protocol.heartbeat_period
    assert load["measured"] == pytest.approx(load["planned"] + heartbeats, abs=2e-3)
    if family == "mit":
        assert load["measured"] == pytest.approx(load["planned"], rel=1e-9)


def test_a_wall_clock_summary_keeps_its_timing_figures():
    """On the wall clock the timing figures are measurements: given, and no not_measured."""
    from drivers.streaming import StreamResult

    n = 5
    lateness = np.array([0.0, 1e-5, 2e-5, 3e-5, 4e-4])
    res = StreamResult(COMPLETED, None, np.arange(n) * 0.004, np.zeros((n, 2)), np.zeros((n, 2)), lateness, 1,
                       np.full(n, 1e-3), True, measured_load=0.3, clock="wall")
    s = res.summary()
    assert s["clock"] == "wall" and s["not_measured"] is None
    assert s["jitter_us"]["max"] == pytest.approx(400.0) and s["deadline_misses"] == 1
    assert s["latency_ms"]["p50"] == pytest.approx(1.0)
    assert s["bus_load"]["measured"] == 0.3 and s["bus_load"]["measured_over"] == "the run since the bus opened (wall clock)"


@pytest.mark.parametrize("family", FAMILIES)
def test_pbd_execute_on_virtual_drives_says_no_timing_was_measured(family, tmp_path, capsys):
    """pbd execute --bus virtual prints that lockstep measured no timing in place of jitter,
    deadline misses and latency, and the bus load over the streaming cycles."""
    cfg = config(family)
    write_trajectory(motion(cfg, seconds=0.8), tmp_path / "t.csv")
    drives = str(ROOT / "config" / "drives" / f"panda_{family}.toml")
    assert main(["execute", str(tmp_path / "t.csv"), "--drives", drives, "--channel", cfg.bus.channel]) == 0
    out = capsys.readouterr().out.splitlines()
    line = next(x for x in out if x.startswith("max following error"))
    assert line.endswith("; lockstep (virtual time): no timing measured"), line
    assert not any("jitter p" in x or "deadline misses" in x or "command-to-feedback" in x for x in out)
    assert any(x.startswith("bus load: planned") and "over the streaming cycles (virtual time)" in x for x in out), out


def _at(traj, cfg):
    """The trajectory at the drives' rate (the executor resamples too; done here to build the start)."""
    from drivers.preflight import joint_columns, resample

    P, V = joint_columns(traj.joints, traj.positions, traj.velocities, cfg)
    P, V = resample(traj.t, P, V, cfg.protocol.rate_hz)
    t = np.arange(len(P)) / cfg.protocol.rate_hz
    return JointTrajectory(cfg.names, cfg.protocol.rate_hz, t, P, V)


@pytest.mark.parametrize("family", FAMILIES)
def test_a_lockstep_dry_run_is_the_same_run_after_run(family):
    """Lockstep judges the drives, not the host: two runs of one motion measure the same
    positions at the same virtual times, to the last bit, and every cycle's feedback answers
    its setpoint with the following error well inside the drives' window."""
    cfg = config(family)
    traj = motion(cfg)
    a, b = (run(replace(cfg, bus=replace(cfg.bus, channel=f"test-{uuid.uuid4().hex[:8]}")), traj)[0].result
            for _ in range(2))
    assert a.stop == b.stop == COMPLETED
    assert np.array_equal(a.measured, b.measured) and np.array_equal(a.t - a.t[0], b.t - b.t[0])
    assert np.array_equal(a.max_following_error(), b.max_following_error())
    assert a.answered()[1:].all()
    assert np.all(a.max_following_error() < 0.25 * cfg.limits("following_error_window"))


# [s, wall] a stall of the master's process longer than every watchdog about time: the drives'
# command timeout (0.05 s), the heartbeat timeout (0.1 s), three cycles of feedback (12 ms)
HOST_STALL = 0.3


@pytest.mark.parametrize("family", FAMILIES)
def test_a_stalled_host_trips_no_watchdog_in_lockstep(family):
    """The streaming thread held up for HOST_STALL of wall time, twice: in lockstep no virtual
    time passes meanwhile, so no drive misses a setpoint or a heartbeat, no feedback is late
    and no cycle either (on the wall clock this is a drive fault or lost feedback)."""
    cfg = config(family)

    def stall(k, s):
        if k in (100, 101):
            time.sleep(HOST_STALL)

    ex, cap, rest, _ = run(cfg, motion(cfg), hook=stall)
    res = ex.result
    assert res.stop == COMPLETED and res.at_rest, res.stop_reason
    assert res.deadline_misses == 0 and res.late_replies() == 0


STUCK_TIMEOUT = 0.3  # [s, wall] the lockstep's timeout once a drive's thread is stuck


def test_a_stuck_lockstep_is_a_clear_error_within_its_timeout():
    """A drive whose thread is stuck (its lock held elsewhere) answers no cycle: the cycle's
    wait ends after the lockstep's timeout with a LockstepTimeout naming the bus behind. The
    set-up and the cycles before run under the default timeout (TIMEOUT, 5 s: a loaded host
    may take longer than STUCK_TIMEOUT over a set-up step); the short one is set only when the
    drive is made stuck."""
    from drivers.lockstep import TIMEOUT

    cfg = config("cia402")
    traj = motion(cfg, seconds=0.6)
    release = threading.Event()
    stuck_at = []
    with VirtualDrives(cfg, traj.positions[0], lockstep=True) as vd:
        assert vd.lockstep.timeout == TIMEOUT

        def hold():
            with vd.drives[0].lock:
                release.wait(10.0 + TIMEOUT)

        def stick(k, s):
            if k == 50:
                threading.Thread(target=hold, daemon=True).start()
                while not release.is_set() and vd.drives[0].lock.acquire(blocking=False):
                    vd.drives[0].lock.release()  # until the holder has it
                vd.lockstep.timeout = STUCK_TIMEOUT
                stuck_at.append(time.monotonic())

        bus = open_bus(cfg.bus)
        try:
            with pytest.raises(LockstepTimeout, match="virtual drives handled") as info:
                execute(traj, cfg, bus=bus, hook=stick, signals=False, lockstep=vd.lockstep)
        finally:
            ended = time.monotonic()
            release.set()
            bus.shutdown()
    assert info.value.timeout == STUCK_TIMEOUT
    assert ended - stuck_at[0] < TIMEOUT  # the short timeout ended it, not the default one
    done, want = info.value.buses["virtual drives"]
    assert done < want


def _lockstep_pair(timeout: float = 2.0):
    """A Lockstep and two of its buses ("a", "b") on a fresh virtual channel, and the channel."""
    from drivers.lockstep import Lockstep

    channel = f"test-{uuid.uuid4().hex[:8]}"
    lock = Lockstep(0.004, 0.0015, timeout=timeout)
    a, b = (lock.wrap(can.Bus(interface="virtual", channel=channel), name) for name in "ab")
    return lock, a, b, channel


def test_a_frame_from_outside_the_lockstep_is_an_error_naming_the_bus_not_an_early_settle():
    """A frame on the channel from a bus outside the lockstep is handled by the lockstep's
    buses without being expected: counting on, every later cycle would settle one frame early
    with no error. The next settle is a LockstepOverrun naming the bus that handled it."""
    from drivers.errors import LockstepOverrun

    lock, a, b, channel = _lockstep_pair()
    stranger = can.Bus(interface="virtual", channel=channel)
    try:
        stranger.send(can.Message(arbitration_id=0x123, data=b"x", is_extended_id=False))
        assert b.recv(1.0) is not None and b.recv(0.01) is None  # read, then handled
        with pytest.raises(LockstepOverrun, match=r"\(b handled 1 of 0\)") as info:
            lock.settle()
        assert info.value.buses == {"b": (1, 0)}
    finally:
        for bus in (stranger, a, a.inner, b, b.inner):
            bus.shutdown()


def test_a_send_that_fails_with_any_exception_is_expected_of_no_bus():
    """A send that raises (not only a CanError) delivered no frame: no bus waits for it, and
    the error is the sender's own, not a LockstepTimeout seconds later."""
    lock, a, b, channel = _lockstep_pair(timeout=0.5)

    def broken(msg, timeout=None):
        raise ValueError("no such field")

    a.inner.send = broken
    try:
        with pytest.raises(ValueError, match="no such field"):
            a.send(can.Message(arbitration_id=0x123, data=b"x", is_extended_id=False))
        assert (b.handled, b.expected) == (0, 0)
        t0 = time.monotonic()
        lock.settle()  # at once
        assert time.monotonic() - t0 < 0.4
    finally:
        for bus in (a, a.inner, b, b.inner):
            bus.shutdown()


def test_an_emcy_is_taken_under_the_feedback_lock():
    """The EMCY callback, like the TPDO one, changes a drive's feedback only under
    feedback_lock: read_state() never sees a fault without its code."""
    from types import SimpleNamespace

    from drivers.cia402.master import CiA402Protocol

    cfg = config("cia402")
    proto = CiA402Protocol(None, cfg)
    on_emcy = proto._emcy_callback(2)
    with proto.feedback_lock:
        t = threading.Thread(target=on_emcy, args=(SimpleNamespace(code=0x5000),), daemon=True)
        t.start()
        t.join(0.2)
        assert t.is_alive() and proto.feedback[2].fault is None  # waiting for the lock
    t.join(5.0)
    assert proto.feedback[2].fault == (0x5000, "device hardware") and proto._last_emcy[2] == 0x5000


# --- pre-flight rejections --------------------------------------------------------------------------


def _bang_bang(P, j, rate=250.0):
    """Joint j accelerates at +1 then at once -1 (units/s^2): within the gripper's acceleration
    limit (2), beyond its jerk limit (400: the switch is 2 / (1/250) = 500)."""
    a = np.zeros(len(P))
    a[60:70], a[70:80] = 1.0, -1.0
    v = np.cumsum(a) / rate
    P[:, j] += np.cumsum(v) / rate


def _bad(cfg, edit):
    tr = motion(cfg)
    P = tr.positions.copy()
    edit(P)
    return JointTrajectory(tr.joints, tr.rate_hz, tr.t, P, tr.velocities)


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("case, edit, match", [
    ("non-finite", lambda P: P.__setitem__((40, 2), np.nan), "sample 40 .*panda_joint3 position is nan"),
    ("position", lambda P: P.__setitem__((50, 3), 0.2), "sample 50 .*panda_joint4 position 0.2 above its upper limit"),
    ("velocity", lambda P: P.__setitem__((slice(60, None), 0), P[60:, 0] + 0.05), "panda_joint1 velocity .* beyond its limit"),
    ("acceleration", lambda P: P.__setitem__((slice(60, None), 1), P[60:, 1] + 0.0035 * np.arange(len(P) - 60)),
     "panda_joint2 acceleration .* beyond its limit"),
    ("jerk", lambda P: _bang_bang(P, 7), "panda_finger_joint1 jerk .* beyond its limit"),
])
def test_preflight_rejects_before_any_frame(family, case, edit, match):
    cfg = config(family)
    cap = Capture(cfg)
    with VirtualDrives(cfg, Q0) as vd:
        bus = open_bus(cfg.bus)
        with pytest.raises(PreflightError, match=match):
            execute(_bad(cfg, edit), cfg, bus=bus, signals=False, listeners=[cap])
        bus.shutdown()
        assert cap.frames == []
        assert all(abs(d.dyn.velocity) == 0 for d in vd.drives)


def test_preflight_rejects_non_increasing_time():
    cfg = config("cia402")
    tr = motion(cfg)
    t = tr.t.copy()
    t[30] = t[29]
    with pytest.raises(PreflightError, match="sample 30 .*time .* is not after the previous sample"):
        check_trajectory(t, tr.positions, cfg)


@pytest.mark.parametrize("family", FAMILIES)
def test_far_start_is_refused_then_approached(family):
    cfg = config(family)
    traj = motion(cfg, seconds=0.5)
    start = traj.positions[0] + np.r_[0.05, np.zeros(7)]
    with pytest.raises(PreflightError, match="first point is far.*panda_joint1.*--approach"):
        run(cfg, traj, start=start)
    ex, cap, rest, final = run(cfg, traj, start=start, allow_approach=True)
    assert ex.result.stop == COMPLETED and ex.approach_cycles > 0
    # The approach stays within approach_speed x the limits.
    v = np.abs(np.diff(ex.planned[:ex.approach_cycles], axis=0)) * cfg.protocol.rate_hz
    assert np.all(v <= cfg.stream.approach_speed * cfg.limits("velocity") * (1 + 1e-6))


# --- faults while streaming ---------------------------------------------------------------------------


def at(cycle, action):
    def hook(k, streamer):
        if k == cycle:
            action(streamer)
    return hook


@pytest.mark.parametrize("family", FAMILIES)
def test_drive_stops_replying(family):
    cfg = config(family)
    vd_holder = {}
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: vd["panda_joint3"].inject(silent=True), vd_holder)
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.FEEDBACK_LOST, "panda_joint3")
    # the shipped 3 cycles: stopped 3 cycles after the last answer (read at cycle 100)
    assert ex.result.fault_cycle == 100 + cfg.stream.feedback_timeout_cycles


def _run_injected(cfg, action, holder, cycle=100, bus_wrap=None, **kw):
    """Run the test motion in lockstep; at `cycle` call action(virtual_drives, streamer)."""
    traj = motion(cfg)
    cap = Capture(cfg)
    with VirtualDrives(cfg, traj.positions[0], lockstep=True) as vd:
        inner = open_bus(cfg.bus)
        master = bus_wrap(inner) if bus_wrap else inner
        holder["bus"] = master
        try:
            ex = execute(traj, cfg, bus=master, hook=at(cycle, lambda s: action(vd, s)), signals=kw.pop("signals", False),
                         listeners=[cap], lockstep=vd.lockstep, **kw)
        finally:
            master.shutdown()
        # A silent or disconnected drive is stopped by its own watchdog; give it that time.
        vd.wait(2 * cfg.protocol.command_timeout + SETTLE)
        rest = max(abs(d.dyn.velocity) / d.spec.scale for d in vd.drives)
    return ex, cap, rest, vd


def test_heartbeat_loss():
    cfg = config("cia402")
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: vd["panda_joint2"].inject(no_heartbeat=True), {})
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.HEARTBEAT_LOST, "panda_joint2")
    # the last heartbeat before the loss is at most a heartbeat period old at cycle 100
    p = cfg.protocol
    lost = (ex.result.fault_cycle - 100) / p.rate_hz
    assert p.heartbeat_timeout - p.heartbeat_period <= lost <= p.heartbeat_timeout + 2 / p.rate_hz


@pytest.mark.parametrize("family", FAMILIES)
def test_drive_fault_with_emcy(family):
    cfg = config(family)
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: vd["panda_joint5"].raise_fault(), {})
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.DRIVE_FAULT, "panda_joint5")
    assert ex.result.fault_cycle == 100  # the fault is read in the cycle it came (lockstep)
    if family == "cia402":
        assert any("EMCY panda_joint5: 0x5000" in e for e in ex.result.events)


@pytest.mark.parametrize("family", FAMILIES)
def test_following_error_detected_by_the_drive(family):
    cfg = config(family)
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: vd["panda_joint1"].inject(jammed=True), {})
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.DRIVE_FAULT, "panda_joint1")
    assert "following error" in ex.result.stop.detail


def test_path_tolerance_watchdog():
    cfg = config("cia402")
    # Drives with a wide window do not fault; the master's path-tolerance watchdog must stop.
    cfg = replace(cfg, joints=tuple(replace(j, following_error_window=1.0) for j in cfg.joints))
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: vd["panda_joint4"].inject(jammed=True), {})
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.PATH_TOLERANCE, "panda_joint4")
    # stopped at the first cycle whose answered feedback was beyond the tolerance
    err = np.abs(ex.result.commanded[:-1, 3] - ex.result.measured[1:, 3])
    assert err[ex.result.fault_cycle - 1] > cfg.stream.path_tolerance >= err[:ex.result.fault_cycle - 1].max()


@pytest.mark.parametrize("family", FAMILIES)
def test_delayed_replies(family):
    cfg = config(family)
    # replies late by six cycles
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: vd["panda_joint6"].inject(delay=6 / cfg.protocol.rate_hz), {})
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.FEEDBACK_LOST, "panda_joint6")


@pytest.mark.parametrize("family", FAMILIES)
def test_dropped_frames(family):
    """One lost reply is tolerated; losing them for more than three cycles is not."""
    cfg = config(family)

    def brief(k, s, vd):
        if k == 100:
            vd["panda_joint7"].inject(drop=1.0)
        if k == 101:
            vd["panda_joint7"].inject(drop=0.0)

    traj = motion(cfg)
    with VirtualDrives(cfg, traj.positions[0], lockstep=True) as vd:
        bus = open_bus(cfg.bus)
        ex = execute(traj, cfg, bus=bus, hook=lambda k, s: brief(k, s, vd), signals=False, lockstep=vd.lockstep)
        bus.shutdown()
    assert ex.result.stop == COMPLETED
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: vd["panda_joint7"].inject(drop=1.0), {})
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.FEEDBACK_LOST, "panda_joint7")


@pytest.mark.parametrize("family", FAMILIES)
def test_a_benchmark_counts_lost_feedback_where_the_product_stops(family):
    """measure_timing (tools/bench_streaming.py): the timing watchdogs count the cycles they
    would have stopped, and the motion goes on to its end; every cycle without an answer is a
    late reply."""
    cfg = config(family)
    traj = motion(cfg)
    with VirtualDrives(cfg, traj.positions[0], lockstep=True) as vd:
        bus = open_bus(cfg.bus)
        ex = execute(traj, cfg, bus=bus, hook=at(100, lambda s: vd["panda_joint7"].inject(drop=1.0)), signals=False,
                     lockstep=vd.lockstep, measure_timing=True)
        bus.shutdown()
    res, n = ex.result, cfg.stream.feedback_timeout_cycles
    assert res.stop == COMPLETED  # (not at rest: joint 7's last velocity is never renewed)
    dropped = len(res.t) - 101  # the answers to cycles 100 on
    assert res.counted == {StopReason.FEEDBACK_LOST: dropped - n + 1}
    assert res.late_replies() == dropped
    assert res.summary()["counted"] == {"feedback lost": dropped - n + 1}


def test_the_benchmarks_timing_mode_is_refused_on_a_bus_that_drives_an_arm(monkeypatch):
    """measure_timing turns lost feedback and the protective stop into counters: only on
    python-can's virtual bus or python-can-remote's (tools/bench_streaming.py); on SocketCAN,
    or given a bus of another kind under the virtual name, it is a TimingModeRefused before
    any bus is opened or any frame sent."""
    import drivers.execute as ex_mod
    from drivers.errors import TimingModeRefused

    cfg = config("cia402")
    traj = motion(cfg, seconds=0.2)
    monkeypatch.setattr(ex_mod, "open_bus", lambda *a, **k: pytest.fail("a bus was opened"))
    hw = replace(cfg, bus=replace(cfg.bus, interface="socketcan", channel="can0"))
    with pytest.raises(TimingModeRefused, match=r"for benchmarks on virtual or remote buses only, not on the "
                                                r"socketcan bus 'can0'"):
        execute(traj, hw, signals=False, measure_timing=True)

    class OtherBus(can.BusABC):
        def __init__(self, channel):
            super().__init__(channel=channel)

        def send(self, msg, timeout=None):
            pytest.fail("a frame was sent")

        def _recv_internal(self, timeout):
            return None, False

    with pytest.raises(TimingModeRefused, match=r"OtherBus"):
        execute(traj, cfg, bus=OtherBus(channel="x"), signals=False, measure_timing=True)


@pytest.mark.parametrize("family", FAMILIES)
def test_bus_errors(family):
    cfg = config(family)
    holder = {}
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: holder["bus"].error_frames(2), holder, bus_wrap=FaultyBus)
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.BUS_ERRORS)


@pytest.mark.parametrize("family", FAMILIES)
def test_bus_off(family):
    cfg = config(family)
    holder = {}
    ex, cap, rest, vd = _run_injected(cfg, lambda vd, s: holder["bus"].bus_off(), holder, bus_wrap=FaultyBus)
    res = ex.result
    assert res.stop.reason is StopReason.BUS_OFF, res.stop_reason
    # No frame can go out: the drives stop on their own command timeout, and nothing was resent.
    assert not res.sent[res.fault_cycle:].any()
    assert rest < 1e-3


@pytest.mark.parametrize("family", FAMILIES)
def test_send_failure_enobufs(family):
    cfg = config(family)
    holder = {}
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: holder["bus"].fail_sends(1), holder, bus_wrap=FaultyBus)
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.SEND_FAILURE)
    assert "No buffer space" in ex.result.stop.detail
    f = ex.result.fault_cycle
    assert not ex.result.sent[f] and ex.result.sent[f + 1]  # the failed setpoint is not resent


@pytest.mark.parametrize("family", FAMILIES)
def test_interrupt_is_a_controlled_stop(family):
    cfg = config(family)
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: s.request_stop(), {})
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.INTERRUPT)
    assert ex.result.at_rest


def test_second_interrupt_is_a_quick_stop():
    cfg = config("cia402")

    def twice(vd, s):
        s.request_stop()
        s.request_stop()

    ex, cap, rest, vd = _run_injected(cfg, twice, {})
    assert ex.result.stop.reason is StopReason.INTERRUPT and ex.result.stop.quick
    assert "quick stop" in ex.result.stop_reason
    assert rest < 1e-3


def test_sigterm_in_the_main_thread():
    assert threading.current_thread() is threading.main_thread()
    cfg = config("cia402")
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: os.kill(os.getpid(), signal.SIGTERM), {}, signals=True)
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.INTERRUPT)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is removed afterwards


_SIGNAL_WHILE_READING = """
import signal, sys
from types import SimpleNamespace
sys.path[:0] = [{root!r}, {root!r} + '/tests']
import drivers.streaming as streaming
from drivers.frame_clock import FrameClock
from test_drivers import config

s = streaming.Streamer(SimpleNamespace(bus=None, protocol=None, is_connected=False,
                                       clock=FrameClock()), config('cia402'))
plain = streaming.Stop

def stop_with_a_signal_inside(*args, **kw):  # SIGINT arrives while the requests are read
    signal.raise_signal(signal.SIGINT)
    return plain(*args, **kw)

with s.signal_handlers():
    s.request_stop()
    streaming.Stop = stop_with_a_signal_inside
    stop = s._interrupt()
    streaming.Stop = plain
print(stop.reason.name, stop.signal, s._requests())
"""


def test_a_signal_arriving_while_the_streamer_reads_its_stop_requests_is_counted_not_a_deadlock():
    """The handler runs in the main thread in the middle of whatever it interrupts, here the
    streamer's own reading of its requests: it must not wait on anything that reading holds.
    In a child process, so that a deadlock fails the test after 30 s instead of hanging it."""
    import subprocess
    import sys

    code = _SIGNAL_WHILE_READING.format(root=str(ROOT))
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail("the signal handler deadlocked on the streamer's stop requests")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["INTERRUPT", "None", "2"]  # the first request's signal, two requests


def test_deadline_misses_are_a_protective_stop():
    """The master held up 2.5 periods (of virtual time) in four cycles in a row: three late
    cycles in a row stop it, at the third."""
    cfg = config("cia402", deadline_miss_limit=3)
    period = 1.0 / cfg.protocol.rate_hz
    ex, cap, rest, _ = _run_injected(cfg, lambda vd, s: None, {})  # the same motion, undisturbed
    assert ex.result.deadline_misses == 0 and ex.result.stop == COMPLETED

    def slow(vd):
        def hook(k, s):
            if 100 <= k < 104:
                vd.lockstep.stall(2.5 * period)
        return hook

    ex, cap, rest, _ = _run_stalled(cfg, slow)
    assert_ramp_stop(ex, cap, rest, cfg, StopReason.PROTECTIVE_STOP)
    assert ex.result.stop.detail == "3 deadline misses in a row" and ex.result.fault_cycle == 103
    assert np.all(ex.result.lateness[101:104] == pytest.approx(1.5 * period))


def _run_stalled(cfg, make_hook):
    """The test motion in lockstep with hook make_hook(virtual_drives) at every cycle."""
    traj = motion(cfg)
    cap = Capture(cfg)
    with VirtualDrives(cfg, traj.positions[0], lockstep=True) as vd:
        bus = open_bus(cfg.bus)
        ex = execute(traj, cfg, bus=bus, hook=make_hook(vd), signals=False, listeners=[cap], lockstep=vd.lockstep)
        bus.shutdown()
        vd.wait(SETTLE)
        rest = max(abs(d.dyn.velocity) / d.spec.scale for d in vd.drives)
    return ex, cap, rest, vd


@pytest.mark.parametrize("family", FAMILIES)
def test_after_a_stop_motion_needs_an_explicit_enable(family):
    cfg = config(family)
    traj = motion(cfg, seconds=0.6)
    with lockstep_arm(cfg, traj.positions[0]) as (vd, arm):
        arm.enable()
        from drivers.streaming import Streamer

        res = Streamer(arm, cfg, hook=at(40, lambda s: s.request_stop())).run(traj.positions)
        assert res.stop == Stop(StopReason.INTERRUPT)
        with pytest.raises(NotEnabledError):
            arm.command(arm.read_state().positions)
        arm.enable()
        arm.command(arm.read_state().positions)


def test_mit_contact_segments_use_the_lower_stiffness():
    cfg = config("mit")
    traj = motion(cfg, seconds=0.6)
    contact = np.zeros(len(traj.t), dtype=bool)
    contact[50:100] = True
    ex, cap, rest, _ = run(cfg, traj, contact=contact)
    kps = [codec.unpack_command(bytes(m.data), cfg.protocol.mit)[2] for m in cap.frames
           if m.arbitration_id == 1 and bytes(m.data) not in codec.SPECIAL]
    step = cfg.protocol.mit.kp_max / 4095
    assert any(abs(k - cfg.protocol.contact_kp) <= step for k in kps)
    assert any(abs(k - cfg.protocol.kp) <= step for k in kps)


def test_drives_status_command(capsys):
    assert main(["drives", "status", "--drives", str(ROOT / "config" / "drives" / "panda_mit.toml")]) == 0
    out = capsys.readouterr().out
    assert "panda_joint7" in out and "disabled" in out


def test_embedded_drive_configs_are_the_repository_ones():
    from drivers.config import default_drives_path

    for family in FAMILIES:
        assert default_drives_path(family).read_text() == (ROOT / "config" / "drives" / f"panda_{family}.toml").read_text()


def test_a_bus_that_cannot_open_is_one_line(capsys):
    """socketcan on a channel that does not exist (here the kernel has no SocketCAN at all)."""
    rc = main(["drives", "status", "--bus", "socketcan", "--channel", "pbd-none0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1
    assert "cannot open the socketcan bus 'pbd-none0'" in err[0]
